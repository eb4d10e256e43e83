"""The simulated operator's digitization: the pointer's pose as a function of time.

Why a script: the end-to-end check of registration needs a pointer that does what an
operator does (pivot in a divot, touch the fiducials, sweep the scalp), with poses that
are pure functions of time like the rest of the sim (random access), and the step
boundaries an operator's button presses would log (``session.json``).

The stylus is held the way an operator holds it: tip on the point, shaft within 60 deg
of the skin normal, turned so its tags face the cameras. Candidate poses are scored on
the resting head against the true rig (tags in view, facing a camera, not hidden by the
head) and must keep the stylus outside the head; along the sweep the choice is a smooth
path (dynamic programming over the keyframes), so the stylus does not flip between
frames. The choice uses the cameras' field of view, not their pixel count, so a
recording at ``image_scale`` 0.5 follows the same script as the full-size one.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from navapp.anatomy import Anatomy, IcpResult, refine_icp, register_fiducials
from navapp.anatomy.digitize import DigitizationStep
from navapp.geometry import inv_T, make_T, so3_exp, so3_log, transform_points
from navapp.sim.bodies import HeadModel
from navapp.sim.motion import Sinusoids, slerp_unit, smootherstep, unit
from navapp.sim.presets import DigitizationSpec

Array = np.ndarray

MOVE_LIFT_M = 0.04  # the tip clears the skin by this much between two points
FACING_COS = 0.5  # a tag counts for a camera within 60 deg of facing it
VIEW_MARGIN = 0.9  # tag centre within this fraction of the half field of view
TRANSITION_WEIGHT = 10.0  # DP cost per rad^2 of rotation between sweep keyframes
PARK_OFFSET_WORLD = np.array([0.0, 0.0, 2.5])  # above the head: no camera looks there


@dataclass(frozen=True)
class ViewCamera:
    """What the pose choice knows of a camera: its pose and its field of view."""

    T_world_cam: Array
    tan_half_x: float
    tan_half_y: float


def slerp_R(Ra: Array, Rb: Array, s: float) -> Array:
    return Ra @ so3_exp(s * so3_log(Ra.T @ Rb))


def parked_pose(T_world_head_rest: Array) -> Array:
    """A tool put down out of every camera's view."""
    return make_T(np.eye(3), T_world_head_rest[:3, 3] + PARK_OFFSET_WORLD)


def _frame_with_z(z: Array, roll: float) -> Array:
    """Rotation whose third column is ``z``, turned by ``roll`` about it."""
    ref = np.array([1.0, 0.0, 0.0]) if abs(z[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = unit(ref - np.dot(ref, z) * z)
    y = np.cross(z, x)
    c, s = math.cos(roll), math.sin(roll)
    return np.column_stack([c * x + s * y, -s * x + c * y, z])


class PoseChooser:
    """Scores stylus poses on the resting head: how well the rig sees its tags."""

    def __init__(
        self,
        head: HeadModel,
        T_world_head_rest: Array,
        cameras: Sequence[ViewCamera],
        tags_T_pointer_tag: Sequence[Array],
        tip_pointer: Array,
        probe_pointer: Array,
    ):
        self.head = head
        self.T_wh = T_world_head_rest
        self.cams = list(cameras)
        self.tags = np.array(tags_T_pointer_tag)
        self.tip = np.asarray(tip_pointer, float)
        self.probe = np.asarray(probe_pointer, float)  # points that must stay outside

    def candidates(
        self, point: Array, normal: Array, tilts_deg: Sequence[float] = (15, 35, 55)
    ) -> Array:
        """``T_head_pointer`` (n, 4, 4) with the tip on ``point``, the shaft tilted from
        ``normal`` by ``tilts_deg`` in 8 directions, and 8 turns about the shaft."""
        n = unit(normal)
        out = []
        for tilt in np.radians(tilts_deg):
            for az in np.radians(np.arange(0, 360, 45)):
                u = _frame_with_z(n, az) @ np.array([math.sin(tilt), 0.0, math.cos(tilt)])
                for roll in np.radians(np.arange(0, 360, 45)):
                    R = _frame_with_z(-u, roll)  # pointer +z: along the shaft, into the skin
                    out.append(make_T(R, point - R @ self.tip))
        return np.array(out)

    def collides(self, T_head_pointer: Array) -> Array:
        """(n,) True where part of the stylus would be inside the head."""
        pts = np.einsum("nij,kj->nki", T_head_pointer[:, :3, :3], self.probe)
        pts += T_head_pointer[:, None, :3, 3]
        inside = self.head.mesh.contains(pts.reshape(-1, 3)).reshape(len(T_head_pointer), -1)
        return inside.any(axis=1)

    def score(self, T_head_pointer: Array) -> Array:
        """(n,) cameras that see a tag (facing, in view, unhidden) plus half their best cos."""
        n = len(T_head_pointer)
        T_wt = self.T_wh @ T_head_pointer[:, None] @ self.tags[None]  # (n, m, 4, 4)
        c_w = T_wt[..., :3, 3].reshape(-1, 3)
        z_w = T_wt[..., :3, 2].reshape(-1, 3)
        T_hw = inv_T(self.T_wh)
        total = np.zeros(n)
        for cam in self.cams:
            o = cam.T_world_cam[:3, 3]
            v = o - c_w
            dist = np.linalg.norm(v, axis=1)
            cos_f = np.einsum("ij,ij->i", z_w, v) / dist
            p_cam = (c_w - o) @ cam.T_world_cam[:3, :3]
            with np.errstate(divide="ignore", invalid="ignore"):
                in_view = (
                    (p_cam[:, 2] > 0.05)
                    & (np.abs(p_cam[:, 0] / p_cam[:, 2]) < VIEW_MARGIN * cam.tan_half_x)
                    & (np.abs(p_cam[:, 1] / p_cam[:, 2]) < VIEW_MARGIN * cam.tan_half_y)
                )
            ok = in_view & (cos_f > FACING_COS)
            idx = np.nonzero(ok)[0]
            if len(idx):
                o_h = transform_points(T_hw, c_w[idx])
                d_h = v[idx] @ T_hw[:3, :3].T / dist[idx, None]
                locs, ray, _ = self.head.mesh.ray.intersects_location(o_h, d_h, multiple_hits=False)
                if len(ray):
                    hit_d = np.linalg.norm(locs - o_h[ray], axis=1)
                    ok[idx[ray[hit_d < dist[idx[ray]]]]] = False
            best = np.where(ok, cos_f, -np.inf).reshape(n, -1).max(axis=1)
            total += np.where(np.isfinite(best), 1.0 + 0.5 * best, 0.0)
        return total

    def rank(self, T_head_pointer: Array) -> Array:
        """``score`` with the poses that put part of the stylus inside the head at -inf."""
        s = self.score(T_head_pointer)
        s[self.collides(T_head_pointer)] = -np.inf
        return s

    def best(self, point: Array, normal: Array) -> Array:
        cands = self.candidates(point, normal)
        s = self.rank(cands)
        if not np.isfinite(s).any():
            raise ValueError(f"no stylus pose reaches {np.round(point, 3).tolist()}")
        return cands[int(np.argmax(s))]

    def smooth_path(self, points: Array, normals: Array) -> list[Array]:
        """One pose per keyframe maximising the score minus the rotation between keyframes."""
        cands = [self.candidates(p, n) for p, n in zip(points, normals, strict=True)]
        scores = [self.rank(c) for c in cands]
        cost = -scores[0]
        back = []
        for k in range(1, len(cands)):
            A = cands[k - 1][:, :3, :3].reshape(len(cands[k - 1]), 9)
            B = cands[k][:, :3, :3].reshape(len(cands[k]), 9)
            ang = np.arccos(np.clip((A @ B.T - 1.0) / 2.0, -1.0, 1.0))
            total = cost[:, None] + TRANSITION_WEIGHT * ang**2
            back.append(np.argmin(total, axis=0))
            cost = total.min(axis=0) - scores[k]
        if not np.isfinite(cost).any():
            raise ValueError("no collision-free stylus path along the sweep")
        j = int(np.argmin(cost))
        path = [j]
        for b in reversed(back):
            j = int(b[j])
            path.append(j)
        path.reverse()
        return [c[j] for c, j in zip(cands, path, strict=True)]


def spiral_directions(turns: float, max_polar_deg: float, n: int, phase: float) -> Array:
    """(n, 3) unit directions evenly spaced along a spiral from the vertex down the head."""
    u = np.linspace(0.0, 1.0, 4001)
    theta = np.radians(max_polar_deg) * u
    phi = phase + 2 * np.pi * turns * u
    ds = np.hypot(np.gradient(theta), np.sin(theta) * np.gradient(phi))
    s = np.concatenate([[0.0], np.cumsum(0.5 * (ds[1:] + ds[:-1]))])
    ui = np.interp(np.linspace(0.0, s[-1], n), s, u)
    th = np.radians(max_polar_deg) * ui
    ph = phase + 2 * np.pi * turns * ui
    return np.column_stack([np.sin(th) * np.cos(ph), np.sin(th) * np.sin(ph), np.cos(th)])


@dataclass(frozen=True)
class _Seg:
    kind: str  # "pivot" | "move" | "hold" | "sweep"
    start: int  # frames [start, stop)
    stop: int
    index: int = 0  # which hold


class DigitizationScript:
    """Pointer poses over the digitization, and its logged steps.

    ``T_world_pointer(t)`` is the pose at time ``t`` (s); ``steps`` the operator's log
    (the coil step is added by the scene, which knows the recording's length);
    ``touched_head`` where the tip really touched each fiducial (head frame).
    """

    def __init__(
        self,
        spec: DigitizationSpec,
        head: HeadModel,
        chooser: PoseChooser,
        T_world_head: Callable[[float], Array],
        fps: float,
        rng: np.random.Generator,
    ):
        if spec.divot not in ("world", "head"):
            raise ValueError(f"divot: expected 'world' or 'head', got {spec.divot!r}")
        missing = [k for k in spec.fiducials if k not in head.fiducials_head]
        if missing:
            raise ValueError(f"head has no fiducial {missing[0]!r}: give HeadSpec.landmarks_path")
        self.spec = spec
        self.head = head
        self.chooser = chooser
        self.T_world_head = T_world_head
        self.fps = fps
        self.tip = chooser.tip
        self.T_park = parked_pose(chooser.T_wh)

        # Pivot: the divot, and a rest orientation that stays visible while it swings.
        divot_h = np.asarray(spec.divot_head, float)
        self.divot = transform_points(chooser.T_wh, divot_h) if spec.divot == "world" else divot_h
        self.amp = math.radians(spec.pivot_amplitude_deg)
        cands = chooser.candidates(divot_h, np.array([0.0, 0.3, 1.0]), (20, 40))
        worst = np.full(len(cands), np.inf)
        for sx, sy in ((0, 0), (1, 0), (-1, 0), (0, 1), (0, -1)):
            R_s = so3_exp([sx * self.amp, sy * self.amp, 0.0])
            swung = cands @ make_T(R_s, self.tip - R_s @ self.tip)  # about the tip
            worst = np.minimum(worst, chooser.rank(swung))
        R0_head = cands[int(np.argmax(worst))][:3, :3]
        self.R0 = chooser.T_wh[:3, :3] @ R0_head if spec.divot == "world" else R0_head

        # Fiducials: where the operator really puts the tip (on the skin, a little off).
        self.touched_head: dict[str, Array] = {}
        self.holds: list[Array] = []
        tremor = [0.7, 1.9]
        self.tremor = Sinusoids.random(rng, math.radians(spec.hold_tremor_deg), tremor)
        for name in spec.fiducials:
            p, n = head.closest(head.fiducials_head[name])
            p, n = p[0], n[0]
            e = rng.normal(scale=spec.fiducial_error_m, size=3)
            p, n = head.closest(p + e - np.dot(e, n) * n)
            self.touched_head[name] = p[0]
            self.holds.append(chooser.best(p[0], n[0]))

        # Sweep: keyframes along a spiral over the upper head, a smooth stylus path.
        dirs = spiral_directions(
            spec.sweep_turns, spec.sweep_max_polar_deg, spec.sweep_keyframes, rng.uniform(0, 6.3)
        )
        surf = [head.surface(d) for d in dirs]
        self.sweep_dirs = dirs
        self.sweep_poses = chooser.smooth_path(
            np.array([s[0] for s in surf]), np.array([s[1] for s in surf])
        )
        w = 3.0 / max(spec.sweep_frames, 1)  # a lift lasts about 6 frames
        self.lifts = [
            (float(rng.uniform(0.1, 0.9)), w, float(rng.uniform(0.5, 1.0)) * spec.sweep_lift_m)
            for _ in range(spec.sweep_lifts)
        ]

        # Timeline and the operator's log.
        segs, steps = [], []
        f = spec.pivot_frames
        segs.append(_Seg("pivot", 0, f))
        steps.append(DigitizationStep("pivot", "pivot", 0, f - 1, divot=spec.divot))
        for i, name in enumerate(spec.fiducials):
            segs.append(_Seg("move", f, f + spec.move_frames))
            f += spec.move_frames
            segs.append(_Seg("hold", f, f + spec.hold_frames, i))
            steps.append(
                DigitizationStep(
                    "fiducial", name, f - spec.early_press_frames, f + spec.hold_frames - 1
                )
            )
            f += spec.hold_frames
        segs.append(_Seg("move", f, f + spec.move_frames))
        f += spec.move_frames
        segs.append(_Seg("sweep", f, f + spec.sweep_frames))
        steps.append(DigitizationStep("scalp", "scalp", f, f + spec.sweep_frames - 1))
        f += spec.sweep_frames
        self.segments = segs
        self.steps = steps
        self.end_frame = f  # the pointer is put down here
        self.coil_start_frame = f + spec.gap_frames

    # ---- poses --------------------------------------------------------------------
    def _about_tip(self, R: Array, point: Array) -> Array:
        return make_T(R, point - R @ self.tip)

    def _pivot(self, frame: float) -> Array:
        """Pose in the divot's frame (world or head), tip fixed, swinging about two axes."""
        seg = self.segments[0]
        tau = (frame - seg.start) / max(seg.stop - seg.start, 1)
        cx, cy = self.spec.pivot_cycles
        ax = self.amp * math.sin(2 * math.pi * cx * tau)
        ay = self.amp * math.sin(2 * math.pi * cy * tau)
        return self._about_tip(self.R0 @ so3_exp([ax, ay, 0.0]), self.divot)

    def _hold(self, i: int, t: float) -> Array:
        T = self.holds[i]
        R = T[:3, :3] @ so3_exp(self.tremor(t) * [1.0, 1.0, 0.0])
        return self._about_tip(R, transform_points(T, self.tip))

    def _sweep(self, frame: float) -> Array:
        seg = next(s for s in self.segments if s.kind == "sweep")
        u = min(max((frame - seg.start) / max(seg.stop - seg.start - 1, 1), 0.0), 1.0)
        x = u * (len(self.sweep_poses) - 1)
        k = min(int(x), len(self.sweep_poses) - 2)
        s = x - k
        d = slerp_unit(self.sweep_dirs[k], self.sweep_dirs[k + 1], s)
        p, n = self.head.surface(d)
        lift = sum(
            h * math.cos(0.5 * math.pi * (u - c) / w) ** 2
            for c, w, h in self.lifts
            if abs(u - c) < w
        )
        R = slerp_R(self.sweep_poses[k][:3, :3], self.sweep_poses[k + 1][:3, :3], s)
        return self._about_tip(R, p + lift * n)

    def _pose_head(self, seg: _Seg, frame: float, t_now: float) -> Array:
        """``T_head_pointer`` of a non-move segment at ``frame``, with the head as at ``t_now``."""
        if seg.kind == "pivot":
            T = self._pivot(frame)
            return inv_T(self.T_world_head(t_now)) @ T if self.spec.divot == "world" else T
        if seg.kind == "hold":
            return self._hold(seg.index, frame / self.fps)
        return self._sweep(frame)

    def _move(self, i: int, frame: float, t: float) -> Array:
        """From the end of segment i - 1 to the start of i + 1, the tip lifted off the skin."""
        seg, prev, nxt = self.segments[i], self.segments[i - 1], self.segments[i + 1]
        A = self._pose_head(prev, prev.stop - 1, t)
        B = self._pose_head(nxt, nxt.start, t)
        s = smootherstep((frame - seg.start + 1) / (seg.stop - seg.start + 1))
        ta, tb = transform_points(A, self.tip), transform_points(B, self.tip)
        da, db = unit(ta), unit(tb)
        if np.dot(da, db) < 0.0:  # far apart (ear to ear): over the top, not under the chin
            via = unit(da + db + np.array([0.0, 0.0, 1.5]))
            d = slerp_unit(da, via, 2 * s) if s < 0.5 else slerp_unit(via, db, 2 * s - 1)
        else:
            d = slerp_unit(da, db, s)
        pa, pb = self.head.surface(da)[0], self.head.surface(db)[0]
        p, n = self.head.surface(d)
        tip = p + (1 - s) * (ta - pa) + s * (tb - pb) + MOVE_LIFT_M * math.sin(math.pi * s) * n
        return self._about_tip(slerp_R(A[:3, :3], B[:3, :3], s), tip)

    def T_world_pointer(self, t: float) -> Array:
        frame = t * self.fps
        if frame >= self.end_frame:
            return self.T_park.copy()
        i = next(
            (k for k, s in enumerate(self.segments) if s.start <= frame < s.stop),
            0,  # before frame 0 (motion blur at the first frame): in the divot
        )
        seg = self.segments[i]
        if seg.kind == "pivot" and self.spec.divot == "world":
            return self._pivot(frame)
        T_h = self._move(i, frame, t) if seg.kind == "move" else self._pose_head(seg, frame, t)
        return self.T_world_head(t) @ T_h


def simulated_registration(
    head: HeadModel, anatomy: Anatomy, n_points: int = 80, seed: int = 0
) -> tuple[IcpResult, dict[str, Array]]:
    """What the pointer workflow would give on the simulated ``head``: ``T_head_mri``.

    Fiducials are digitized where the template's fiducial directions leave the simulated
    head; scalp points are collected over its upper half; then the usual fiducial fit and
    scaled ICP. Returns the ICP result (``T_head_mri``, ``rms_mm``) and the fiducials.
    """
    fids_head = {k: head.surface(v)[0] for k, v in anatomy.fiducials_mri.items()}
    reg = register_fiducials(anatomy.fiducials_mri, fids_head, scaling="isotropic")
    rng = np.random.default_rng(seed)
    dirs = rng.normal(size=(n_points * 3, 3))
    dirs = dirs[dirs[:, 2] > 0.1][:n_points]
    pts = np.array([head.surface(d)[0] for d in dirs])
    icp = refine_icp(
        anatomy.scalp_index,
        pts,
        reg,
        scaling="anisotropic",
        landmarks=(anatomy.fiducials_mri, fids_head),
    )
    return icp, fids_head
