"""The synthetic rig: true rig, body motion, and per-frame images with their truth.

``SimScene`` is deterministic for (preset, seed, frame) and random access by frame:
``state(f)``, ``truth(f)`` and ``render(f)`` depend on nothing but those three, which a
live demo (any frame, any order) and the tests (a handful of frames) both need.
Bodies are generic (a name, mesh parts, tags, a pose as a function of time), so a
pointer is one ``add_body`` call. A preset with a ``pointer`` gets a stylus body; with a
``digitization`` as well, a scripted digitization (``navapp.sim.digitization``)
runs before the coil is picked up, and ``digitization_steps`` is the operator's log of it. A
preset with a ``coil_pivot`` rocks the coil on a divot instead, and declares the coil
frame wrongly in ``rig_for_recording`` (``T_coil_declared``) for a calibration to correct.
"""

from __future__ import annotations

import math
import os
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, replace

import numpy as np

from navapp.anatomy.digitize import DigitizationStep
from navapp.coilmesh import MeshPart, figure8_coil
from navapp.config import BodySpec, CameraModel, Rig, TagSpec
from navapp.geometry import (
    inv_T,
    look_at_T_world_cam,
    make_T,
    project_points,
    so3_exp,
    transform_points,
)
from navapp.sim.bodies import HeadModel, place_head_tag, stylus
from navapp.sim.digitization import DigitizationScript, PoseChooser, ViewCamera, parked_pose
from navapp.sim.events import CameraEvent, EventSchedule
from navapp.sim.motion import (
    CoilPivot,
    CoilTarget,
    CoilTrajectory,
    HeadSway,
    T_head_coil_on_surface,
    unit,
)
from navapp.sim.presets import CameraSpec, SimParams, get_params
from navapp.sim.render import (
    LIGHT_TINT_BGR,
    CameraLayout,
    CameraRenderer,
    CameraTruth,
    FrameScene,
    PartInstance,
    RollingShutter,
    TagInstance,
    tag_texture,
)

Array = np.ndarray


@dataclass(frozen=True)
class SceneState:
    """True poses of every body at one frame (world frame, metres)."""

    frame: int
    timestamp_s: float
    T_world_body: dict[str, Array]  # "head", "coil", ...

    def T(self, a: str, b: str) -> Array:
        """``T_a_b`` between two bodies, e.g. ``T("head", "coil")``; "world" is allowed."""
        Ta = np.eye(4) if a == "world" else self.T_world_body[a]
        Tb = np.eye(4) if b == "world" else self.T_world_body[b]
        return inv_T(Ta) @ Tb

    @property
    def T_head_coil(self) -> Array:
        return self.T("head", "coil")


@dataclass(frozen=True)
class _TagPose:
    """``T_world_tag`` of one tag as a function of time (s), for the rolling shutter."""

    T_world_body: Callable[[float], Array]
    T_body_tag: Array

    def __call__(self, t_s: float) -> Array:
        return self.T_world_body(t_s) @ self.T_body_tag


@dataclass(frozen=True)
class _Body:
    name: str
    parts: list[MeshPart]
    tags: list[TagSpec]
    T_world_body: Callable[[float], Array]  # of time, seconds


@dataclass(frozen=True)
class CameraClockModel:
    """Each camera's capture times (``CameraClocks``): a phase within the frame period, a
    bound on its jitter and its rolling shutter's row time; all zero when synchronized."""

    fps: float
    seed: int
    phase_s: tuple[float, ...]
    jitter_s: tuple[float, ...]
    row_time_s: tuple[float, ...]

    @classmethod
    def random(cls, p: SimParams, seed: int) -> CameraClockModel:
        rng = np.random.default_rng([seed, 15])
        n = len(p.cameras)
        c = p.clocks
        phase = rng.uniform(0.0, 1.0 / p.fps, n) if c.free_running else np.zeros(n)
        jitter = rng.uniform(*c.jitter_ms, n) / 1000.0
        readout = rng.uniform(*c.readout_ms, n) / 1000.0
        rows = [readout[i] / cam.height for i, cam in enumerate(p.cameras)]
        return cls(p.fps, seed, tuple(map(float, phase)), tuple(map(float, jitter)), tuple(rows))

    @property
    def synchronized(self) -> bool:
        """Every camera captures every row at the frame's nominal time."""
        return not any(self.phase_s) and not any(self.jitter_s) and not any(self.row_time_s)

    def camera_time_s(self, frame: int, camera_index: int) -> float:
        """When ``camera_index`` exposed the first row of its image of ``frame``."""
        t = frame / self.fps + self.phase_s[camera_index]
        j = self.jitter_s[camera_index]
        if j:
            ss = np.random.SeedSequence([self.seed, frame, camera_index, 15])
            t += float(np.random.default_rng(ss).uniform(-j, j))
        return t

    def frame_time_s(self, frame: int) -> float:
        """The frame set's time: the earliest camera's, as a live source stamps its sets."""
        if self.synchronized:
            return frame / self.fps
        return min(self.camera_time_s(frame, i) for i in range(len(self.phase_s)))


def camera_model(spec: CameraSpec, T_world_head_rest: Array) -> CameraModel:
    """Intrinsics from the field of view; pose looking at the head, levelled to the room."""
    az, el = math.radians(spec.azimuth_deg), math.radians(spec.elevation_deg)
    d_head = np.array([math.sin(az) * math.cos(el), math.cos(az) * math.cos(el), math.sin(el)])
    R, c = T_world_head_rest[:3, :3], T_world_head_rest[:3, 3]
    eye = c + R @ (spec.distance_m * d_head)
    target = c + R @ np.asarray(spec.look_offset_head, float)
    T = look_at_T_world_cam(eye, target, np.array([0.0, 0.0, 1.0]))
    T = T @ make_T(so3_exp([0.0, 0.0, math.radians(spec.roll_deg)]), np.zeros(3))
    fx = spec.fx
    cx = (spec.width - 1) / 2.0 + spec.principal_offset_px[0]
    cy = (spec.height - 1) / 2.0 + spec.principal_offset_px[1]
    K = np.array([[fx, 0.0, cx], [0.0, fx, cy], [0.0, 0.0, 1.0]])
    return CameraModel(spec.name, spec.width, spec.height, K, np.array(spec.dist, float), T)


class SimScene:
    """A simulated scene: head and coil moving in front of calibrated webcams.

    ``image_scale`` shrinks every camera's image (same field of view) for quick tests.
    """

    def __init__(self, preset: str | SimParams, seed: int = 0, *, image_scale: float = 1.0):
        params = get_params(preset) if isinstance(preset, str) else preset
        self.params: SimParams = params.scaled(image_scale)
        self.preset = self.params.name
        self.seed = int(seed)
        self.fps = float(self.params.fps)
        p = self.params
        rx, ry, rz = np.radians(p.head_rest_rpy_deg)
        R_rest = so3_exp([0, 0, rz]) @ so3_exp([0, ry, 0]) @ so3_exp([rx, 0, 0])
        self.T_world_head_rest = make_T(R_rest, p.head_rest_position_world)

        self.head = HeadModel.from_spec(p.head, np.random.default_rng([self.seed, 11]))
        coil_parts, coil_tag_mounts = figure8_coil(p.coil)
        head_tags = [TagSpec(t.id, t.size_m, place_head_tag(self.head, t)) for t in p.head_tags]
        coil_tags = [TagSpec(t.id, t.size_m, t.T_coil_tag) for t in coil_tag_mounts]

        self.head_sway = HeadSway.random(
            np.random.default_rng([self.seed, 12]),
            p.motion.sway_rotation_deg,
            p.motion.sway_translation_m,
            p.motion.sway_freq_scale,
            p.motion.pivot_head,
        )
        targets = [
            CoilTarget(t.name, unit(t.direction_head), unit(t.handle_head)) for t in p.coil_targets
        ]
        m = p.motion
        self.coil_trajectory = CoilTrajectory(
            targets,
            self.head.surface,
            np.random.default_rng([self.seed, 13]),
            fps=self.fps,
            dwell_frames=m.dwell_frames,
            move_frames=m.move_frames,
            first_dwell_frames=m.first_dwell_frames,
            lift_m=m.lift_m,
            tremor_m=m.tremor_m,
            tremor_deg=m.tremor_deg,
            static=m.coil_static,
        )
        self.coil_pivot: CoilPivot | None = None
        self.T_coil_declared = np.eye(4)  # the coil frame rig.json declares, in the true one
        if p.coil_pivot is not None:
            self._make_coil_pivot()
        self._bodies = {
            "head": _Body("head", [self.head.part], head_tags, self._T_world_head),
            "coil": _Body("coil", coil_parts, coil_tags, self._T_world_coil),
        }
        self._cache: tuple[int, dict[str, FrameScene], dict[str, CameraLayout]] | None = None
        self.clocks = CameraClockModel.random(p, self.seed)
        self._cameras = tuple(
            replace(camera_model(c, self.T_world_head_rest), row_time_s=rt)
            for c, rt in zip(p.cameras, self.clocks.row_time_s, strict=True)
        )
        self._textures: dict[int, Array] = {}
        self._update_rig()
        self.script: DigitizationScript | None = None
        self.pointer_tip: Array | None = None  # tip_pointer, pointer frame
        self._T_coil_park = parked_pose(self.T_world_head_rest) @ make_T(np.eye(3), [0.5, 0, 0])
        if p.pointer is not None:
            self._add_pointer(params)
        cams = self._cameras
        self.light_world = unit(R_rest @ np.asarray(p.lighting.light_dir_head, float))
        self.events = EventSchedule(p.events, self.seed, len(cams))
        head_c = self.T_world_head_rest[:3, 3]
        self.renderers = [
            CameraRenderer(c, i, p, self.seed, head_c) for i, c in enumerate(self.rig.cameras)
        ]
        # Cameras render in parallel: numpy and OpenCV release the GIL in the heavy parts,
        # and a renderer is only ever used by one thread at a time.
        self._pool = ThreadPoolExecutor(max_workers=min(len(cams), os.cpu_count() or 1))

    def _update_rig(self) -> None:
        bodies = {b.name: BodySpec(b.name, tuple(b.tags)) for b in self._bodies.values()}
        self.rig = Rig("tag36h11", self._cameras, bodies)
        unposed = tuple(c.with_pose(None) for c in self._cameras)
        self.rig_for_recording = (
            self.rig if self.params.write_extrinsics else Rig("tag36h11", unposed, bodies)
        )
        if self.params.coil_pivot is not None:
            T_declared_coil = inv_T(self.T_coil_declared)
            tags = tuple(
                TagSpec(t.id, t.size_m, T_declared_coil @ t.T_body_tag) for t in bodies["coil"].tags
            )
            declared = {**bodies, "coil": BodySpec("coil", tags)}
            self.rig_for_recording = Rig("tag36h11", self.rig_for_recording.cameras, declared)
        self._textures = {t.id: tag_texture(t.id) for b in self._bodies.values() for t in b.tags}
        self._cache = None

    def add_body(
        self,
        name: str,
        parts: list[MeshPart],
        tags: list[TagSpec],
        T_world_body: Callable[[float], Array],
    ) -> None:
        """Add a tracked body (e.g. a pointer): meshes and tags in its frame, pose of time (s).

        The rig (``rig``, ``rig_for_recording``) gains the body; frames render it from then on.
        """
        if name in self._bodies or name == "world":
            raise ValueError(f"body {name!r} already exists")
        taken = {t.id for b in self._bodies.values() for t in b.tags}
        clash = taken & {t.id for t in tags}
        if clash:
            raise ValueError(f"body {name!r}: tag ids {sorted(clash)} are already used")
        self._bodies[name] = _Body(name, list(parts), list(tags), T_world_body)
        self._update_rig()

    def _make_coil_pivot(self) -> None:
        """The rocking coil and the coil frame rig.json will declare (CoilPivotSpec)."""
        cp = self.params.coil_pivot
        p, n = self.head.surface(unit(cp.direction_head))
        T_head_base = T_head_coil_on_surface(p, n, unit(cp.handle_head), cp.height_m)
        self.coil_pivot = CoilPivot(
            self.T_world_head_rest @ T_head_base,
            np.asarray(cp.point_coil, float),
            np.radians([*cp.tilt_deg, cp.spin_deg]),
            np.asarray(cp.cycles, float),
            cp.period_frames / self.fps,
        )
        rx, ry, rz = np.radians(cp.declared_rpy_deg)
        R = so3_exp([0, 0, rz]) @ so3_exp([0, ry, 0]) @ so3_exp([rx, 0, 0])
        self.T_coil_declared = make_T(R, cp.declared_offset_m)

    def _add_pointer(self, unscaled: SimParams) -> None:
        """The stylus body, scripted when the preset has a digitization, else lying out of view."""
        parts, tags, tip = stylus(self.params.pointer)
        self.pointer_tip = tip
        if self.params.digitization is None:
            park = parked_pose(self.T_world_head_rest)
            self.add_body("pointer", parts, tags, lambda t: park)
            return
        self.script = self._make_script(unscaled, parts, tags, tip)
        self.add_body("pointer", parts, tags, self.script.T_world_pointer)

    def _make_script(
        self, unscaled: SimParams, parts: list[MeshPart], tags: list[TagSpec], tip: Array
    ) -> DigitizationScript:
        """The operator's digitization. The pose choice sees the unscaled preset's fields of view,
        so a test at a smaller ``image_scale`` replays exactly the benchmark's digitization."""
        views = [
            ViewCamera(
                cam.T_world_cam,
                math.tan(math.radians(spec.hfov_deg) / 2),
                math.tan(math.radians(spec.hfov_deg) / 2) * spec.height / spec.width,
            )
            for cam, spec in zip(self._cameras, unscaled.cameras, strict=True)
        ]
        L = float(tip[2])
        axis = [[0.0, 0.0, z] for z in (0.0, 0.03, 0.06, L - 0.07, L - 0.04, L - 0.015)]
        plates = [pt.vertices for pt in parts if pt.name.startswith("plate")]
        probe = np.concatenate([np.array(axis), *plates])  # must stay outside the head
        chooser = PoseChooser(
            self.head, self.T_world_head_rest, views, [t.T_body_tag for t in tags], tip, probe
        )
        return DigitizationScript(
            self.params.digitization,
            self.head,
            chooser,
            self._T_world_head,
            self.fps,
            np.random.default_rng([self.seed, 14]),
        )

    @property
    def T_head_mri_true(self) -> Array:
        """Where the head mesh's source frame (the template's MRI frame) is in the head."""
        return self.head.T_head_mesh.copy()

    @property
    def digitization_frames(self) -> int:
        """Frames the scripted digitization takes; the coil's part starts there (0: none)."""
        return 0 if self.script is None else self.script.coil_start_frame

    def digitization_steps(self, frames: int) -> list[DigitizationStep]:
        """The operator's log of a recording of ``frames`` frames: steps clipped to it."""
        if self.script is None:
            return []
        steps = list(self.script.steps)
        c0 = self.script.coil_start_frame
        if frames > c0:
            steps.append(DigitizationStep("coil", "coil", c0, frames - 1))
        out = []
        for st in steps:
            if st.first < frames:
                out.append(
                    DigitizationStep(st.kind, st.name, st.first, min(st.last, frames - 1), st.divot)
                )
        return out

    def close(self) -> None:
        """Stop the render threads (they also stop at interpreter exit)."""
        self._pool.shutdown(wait=True)

    def __enter__(self) -> SimScene:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    # ---- motion -------------------------------------------------------------------
    def _T_world_head(self, t: float) -> Array:
        return self.T_world_head_rest @ self.head_sway.T_rest_head(t)

    def _T_world_coil(self, t: float) -> Array:
        if self.coil_pivot is not None:
            return self.coil_pivot.T_world_coil(t)
        if self.script is not None:  # the coil waits out of view until the pointer is done
            t0 = self.script.coil_start_frame / self.fps
            if t < t0:
                return self._T_coil_park.copy()
            return self._T_world_head(t) @ self.coil_trajectory.T_head_coil(t - t0)
        return self._T_world_head(t) @ self.coil_trajectory.T_head_coil(t)

    def poses_at(self, t: float) -> dict[str, Array]:
        """``T_world_body`` of every body at time ``t`` (seconds, continuous)."""
        return {name: b.T_world_body(t) for name, b in self._bodies.items()}

    def state(self, frame: int) -> SceneState:
        """True poses at the frame set's time (``CameraClockModel.frame_time_s``)."""
        t = self.clocks.frame_time_s(frame)
        return SceneState(frame, t, self.poses_at(t))

    def camera_times_s(self, frame: int) -> dict[str, float]:
        """Each camera's capture time of ``frame`` (its first image row), by camera name."""
        return {c.name: self.clocks.camera_time_s(frame, i) for i, c in enumerate(self._cameras)}

    def coil_targets_head(self) -> dict[str, Array]:
        """``T_head_coil`` exactly on each target: where a marked target would be."""
        traj = self.coil_trajectory
        return {tg.name: traj.T_head_target(i) for i, tg in enumerate(traj.targets)}

    # ---- frames -------------------------------------------------------------------
    def _frame_scenes(self, frame: int) -> dict[str, FrameScene]:
        """What each camera sees of ``frame``: one shared scene when the cameras are
        synchronized, else one per camera at its own time and with its row time."""
        if self.clocks.synchronized:
            fs = self._frame_scene(frame, self.state(frame).timestamp_s)
            return {c.name: fs for c in self._cameras}
        return {c.name: self._camera_scene(frame, i) for i, c in enumerate(self._cameras)}

    def _camera_scene(self, frame: int, i: int) -> FrameScene:
        """What camera ``i`` sees of ``frame``, at its own time and with its row time."""
        c = self._cameras[i]
        if self.clocks.synchronized:
            return self._frame_scene(frame, self.state(frame).timestamp_s)
        return self._frame_scene(frame, self.clocks.camera_time_s(frame, i), c.row_time_s, c)

    def _frame_scene(
        self,
        frame: int,
        t_row0_s: float,
        row_time_s: float = 0.0,
        cam: CameraModel | None = None,
        *,
        skip_bodies: tuple[str, ...] = (),
        hidden_tags: tuple[int, ...] = (),
    ) -> FrameScene:
        """The scene at ``t_row0_s``; under a rolling shutter (``cam``'s rows) the tags are
        posed row by row (``RollingShutter``) and each body's meshes at the time of the row
        its tags are seen on (``_body_row_times_s``): posed at the middle row's time, a
        moving coil's mount plate, 0.5 mm under its tag, moved up to a millimetre against
        the tag and hid it (on ``unsync``, 6 frames of a move the synchronized twin saw).
        ``skip_bodies`` are left out (a handheld in its own view), ``hidden_tags`` not
        drawn (covered)."""
        t_s = t_row0_s
        body_t_s: dict[str, float] = {}
        if cam is not None and row_time_s > 0:
            t_s = t_row0_s + row_time_s * cam.height / 2
        poses = self.poses_at(t_s)
        if cam is not None and row_time_s > 0:
            body_t_s = self._body_row_times_s(cam, t_row0_s, row_time_s, poses)
        poses.update({n: self._bodies[n].T_world_body(t) for n, t in body_t_s.items()})
        li = self.params.lighting
        exp_s = self.params.sensor.motion_blur_exposure_s
        shutter = None
        if exp_s > 0:  # poses at shutter open and close, for motion blur
            shutter = (self.poses_at(t_s - exp_s / 2), self.poses_at(t_s + exp_s / 2))
        parts, colours, tags = [], [], []
        base = 0
        for name, body in self._bodies.items():
            if name in skip_bodies:
                continue
            T = poses[name]
            for part in body.parts:
                parts.append(PartInstance(part, T, base))
                n_w = part.face_normals @ T[:3, :3].T
                shade = li.ambient + li.diffuse * np.clip(n_w @ self.light_world, 0.0, None)
                colours.append(255.0 * part.albedo_bgr * shade[:, None] * LIGHT_TINT_BGR)
                base += len(part.faces)
            for spec in body.tags:
                if spec.id in hidden_tags:
                    continue
                T_wt = T @ spec.T_body_tag
                cos_l = max(0.0, float(T_wt[:3, 2] @ self.light_world))
                extra = {}
                if shutter is not None:
                    extra = {
                        "T_world_tag_open": shutter[0][name] @ spec.T_body_tag,
                        "T_world_tag_close": shutter[1][name] @ spec.T_body_tag,
                    }
                if row_time_s > 0:
                    extra["rolling"] = RollingShutter(
                        t_row0_s, row_time_s, _TagPose(body.T_world_body, spec.T_body_tag)
                    )
                tags.append(
                    TagInstance(
                        spec.id,
                        name,
                        spec.size_m,
                        self._textures[spec.id],
                        T_wt,
                        255.0 * (li.ambient + li.diffuse * cos_l),
                        **extra,
                    )
                )
        face_dn = np.concatenate(colours).astype(np.float32)
        return FrameScene(frame, parts, face_dn, tags, poses["head"][:3, 3].copy())

    def _body_row_times_s(
        self, cam: CameraModel, t_row0_s: float, row_time_s: float, poses: dict[str, Array]
    ) -> dict[str, float]:
        """When ``cam``'s rolling shutter exposed the row of each body's tags' mean centre
        (posed at ``poses``), clipped to the image's rows."""
        T_cam_world = inv_T(cam.T_world_cam)
        out = {}
        for name, body in self._bodies.items():
            if not body.tags:
                continue
            centres = np.array([(poses[name] @ t.T_body_tag)[:3, 3] for t in body.tags])
            p_cam = transform_points(T_cam_world, centres.mean(axis=0)[None])[0]
            if p_cam[2] <= 0:
                continue
            v = float(project_points(cam.K, cam.dist, np.eye(4), p_cam[None])[0, 1])
            out[name] = t_row0_s + row_time_s * float(np.clip(v, 0.0, cam.height - 1))
        return out

    def _layouts(self, frame: int) -> tuple[dict[str, FrameScene], dict[str, CameraLayout]]:
        if self._cache is not None and self._cache[0] == frame:
            return self._cache[1], self._cache[2]
        fss = self._frame_scenes(frame)
        futures = [
            self._pool.submit(r.layout, fss[r.cam.name], self.events.active(frame, r.index))
            for r in self.renderers
        ]
        lays = {r.cam.name: f.result() for r, f in zip(self.renderers, futures, strict=True)}
        self._cache = (frame, fss, lays)
        return fss, lays

    def truth(self, frame: int) -> dict[str, CameraTruth]:
        """What each camera really sees at ``frame`` (cheaper than rendering)."""
        return {k: lay.truth for k, lay in self._layouts(frame)[1].items()}

    def noise_seed(self, frame: int, camera_index: int) -> int:
        ss = np.random.SeedSequence([self.seed, frame, camera_index, 5])
        return int(ss.generate_state(1)[0]) & 0x7FFFFFFF

    def render(self, frame: int) -> dict[str, Array]:
        """uint8 BGR image of every camera at ``frame``."""
        return self.render_with_truth(frame)[0]

    def render_view(
        self,
        frame: int,
        renderer: CameraRenderer,
        *,
        skip_bodies: tuple[str, ...] = (),
        hidden_tags: tuple[int, ...] = (),
    ) -> Array:
        """uint8 BGR image of ``frame`` seen by ``renderer`` (one of this scene's, possibly
        ``moved``: a handheld's pose of that frame), without ``skip_bodies`` and
        ``hidden_tags``, no events; the frame set's time (synchronized cameras)."""
        fs = self._frame_scene(
            frame,
            self.state(frame).timestamp_s,
            skip_bodies=skip_bodies,
            hidden_tags=hidden_tags,
        )
        return renderer.compose(renderer.layout(fs, []), fs, self.noise_seed(frame, renderer.index))

    def render_with_truth(self, frame: int) -> tuple[dict[str, Array], dict[str, CameraTruth]]:
        """Images and truth of every camera; cameras are rendered in parallel threads."""
        if self._cache is not None and self._cache[0] == frame:
            fss, lays = self._cache[1], self._cache[2]
        else:
            fss, lays = self._frame_scenes(frame), {}
        futures = [
            self._pool.submit(
                self._render_camera,
                r,
                fss[r.cam.name],
                lays.get(r.cam.name) or self.events.active(frame, r.index),
                self.noise_seed(frame, r.index),
            )
            for r in self.renderers
        ]
        done = {r.cam.name: f.result() for r, f in zip(self.renderers, futures, strict=True)}
        lays = {name: d[0] for name, d in done.items()}
        self._cache = (frame, fss, lays)
        return {name: d[1] for name, d in done.items()}, {k: v.truth for k, v in lays.items()}

    @staticmethod
    def _render_camera(
        r: CameraRenderer, fs: FrameScene, lay: CameraLayout | list[CameraEvent], seed: int
    ) -> tuple[CameraLayout, Array]:
        """Layout (unless given; else these are the camera's events) and image of one camera."""
        if not isinstance(lay, CameraLayout):
            lay = r.layout(fs, lay)
        return lay, r.compose(lay, fs, seed)
