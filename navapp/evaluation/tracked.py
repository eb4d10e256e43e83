"""A recording tracked as ``navapp track`` tracks it, kept as the samples the metrics need.

Both ``navapp bench paper`` (simulated, truth known) and ``navapp qa`` (a clinic's own
recording) measure from this one record, so a figure means the same in both. Per tag
seen: the detector's corners, the tag's own IPPE pose from them (what the paper's
eq. 6 and its per-camera measurements use) and the fused body pose reprojected onto
them; per frame: the fused poses, the navigated coil and its stimulation point, and
the time per frame set. ``staged_timing`` times each stage of one frame set on its own.
Both go through the one navigation pipeline (``NavigationPipeline.step``), as ``navapp
track`` and the live app do.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from navapp.anatomy import Anatomy
from navapp.config import Rig
from navapp.evaluation.metrics import corner_residual_px
from navapp.frames import CameraFrame, FrameError, FrameSet
from navapp.geometry import inv_T, project_points, tag_corners_tag
from navapp.offline import iter_track, offline_pipeline
from navapp.pipeline import NavigationPipeline
from navapp.progress import progress
from navapp.recording import Recording
from navapp.targeting import StimulationPoint
from navapp.tracking.tag_pose import estimate_tag_pose
from navapp.tracking.tracker import FrameResult


@dataclass(frozen=True, eq=False)
class TagSample:
    """One tag seen by one camera in one frame."""

    frame: int
    camera: str
    tag_id: int
    body: str
    corners_px: np.ndarray  # (4, 2) the detector's, OpenCV order and pixel convention
    T_cam_tag_view: np.ndarray  # (4, 4) this view's own IPPE pose from those corners
    view_px: float  # eq. 6 with the view's own pose
    fused_px: float | None  # eq. 6 with the fused body pose (None: body not tracked)

    @property
    def distance_mm(self) -> float:
        """Camera centre to tag centre, from the view's own pose."""
        return 1000.0 * float(np.linalg.norm(self.T_cam_tag_view[:3, 3]))


@dataclass(eq=False)
class TrackedRun:
    """Everything one tracking run of a recording leaves for the metrics."""

    fusion: str
    rig: Rig
    frames: list[int] = field(default_factory=list)
    timestamps_s: list[float] = field(default_factory=list)
    T_world: dict[str, list[np.ndarray | None]] = field(default_factory=dict)
    T_head_coil: list[np.ndarray | None] = field(default_factory=list)  # navigated
    stim: list[StimulationPoint | None] = field(default_factory=list)  # on the cortex
    samples: list[TagSample] = field(default_factory=list)
    frame_ms: list[float] = field(default_factory=list)  # per frame set, navapp track's loop

    def pose_table(self) -> dict[int, dict[str, np.ndarray | None]]:
        """frame -> body -> ``T_world_body``: what a digitization's registration reads."""
        return {f: {b: Ts[i] for b, Ts in self.T_world.items()} for i, f in enumerate(self.frames)}

    def T_cam_tag_fused(self, i: int, camera: str, tag_id: int) -> np.ndarray | None:
        """Frame ``i``'s fused pose of a tag in a camera (None: its body not tracked)."""
        body, tag = self.rig.tag_index()[tag_id]
        T_world_body = self.T_world[body][i]
        if T_world_body is None:
            return None
        return inv_T(self.rig.camera(camera).T_world_cam) @ T_world_body @ tag.T_body_tag


def concat(runs: list[TrackedRun]) -> tuple[TrackedRun, list[int]]:
    """Runs of recordings of one rig as one run, frames renumbered to stay apart; also the
    index of each run's first frame in the result. The first run's rig is kept, so only
    runs whose cameras and bodies agree may be joined for fused poses."""
    out = TrackedRun(runs[0].fusion, runs[0].rig, T_world={b: [] for b in runs[0].rig.bodies})
    starts = []
    offset = 0
    for run in runs:
        starts.append(len(out.frames))
        out.frames += [f + offset for f in run.frames]
        out.timestamps_s += run.timestamps_s
        for b in out.T_world:
            out.T_world[b] += run.T_world.get(b, [None] * len(run.frames))
        out.T_head_coil += run.T_head_coil
        out.stim += run.stim
        out.samples += [replace(s, frame=s.frame + offset) for s in run.samples]
        out.frame_ms += run.frame_ms
        offset += FRAME_OFFSET
    return out, starts


FRAME_OFFSET = 1_000_000  # between joined runs: far beyond any recording's frame numbers


def tag_samples(rig: Rig, result: FrameResult) -> list[TagSample]:
    """Per detection of a frame: its own IPPE pose and eq. 6 against it and the fused pose."""
    index = rig.tag_index()
    out = []
    for name, cam_result in result.cameras.items():
        cam = rig.camera(name)
        for det in cam_result.detections:
            body, tag = index[det.tag_id]
            obj = tag_corners_tag(tag.size_m)
            view = estimate_tag_pose(name, det.tag_id, det.corners_px, tag.size_m, cam.K, cam.dist)
            if view is None:
                continue
            view_px = corner_residual_px(
                det.corners_px, project_points(cam.K, cam.dist, view.T_cam_tag, obj)
            )
            fused_px = None
            T_world_body = result.T_world(body)
            if T_world_body is not None:
                T_cam_tag = inv_T(cam.T_world_cam) @ T_world_body @ tag.T_body_tag
                fused_px = corner_residual_px(
                    det.corners_px, project_points(cam.K, cam.dist, T_cam_tag, obj)
                )
            out.append(
                TagSample(
                    result.frame,
                    name,
                    det.tag_id,
                    body,
                    det.corners_px,
                    view.T_cam_tag,
                    view_px,
                    fused_px,
                )
            )
    return out


def _subset(rec: Recording, frames: list[int] | None) -> Recording:
    if frames is None:
        return rec
    wanted = set(frames)
    return replace(rec, frames=[f for f in rec.frames if f.index in wanted])


def _pipeline(rig: Rig, fusion: str, anatomy, T_head_mri, detector: str, **kw):
    """The pipeline ``navapp track --fusion FUSION`` runs: the stillness filter with joint
    fusion, none with the paper's."""
    return offline_pipeline(
        rig,
        anatomy,
        T_head_mri,
        detector=detector,
        fusion=fusion,
        filter_still=fusion == "joint",
        **kw,
    )


def track_run(
    rec_path: str | Path,
    rig: Rig,
    fusion: str,
    *,
    anatomy: Anatomy | None = None,
    T_head_mri: np.ndarray | None = None,
    frames: list[int] | None = None,
    detector: str = "apriltag",
    desc: str = "track",
) -> TrackedRun:
    """Track (a subset of) a recording through the navigation pipeline, as ``navapp track``
    does, keeping the samples of every frame."""
    rec = _subset(Recording.open(rec_path), frames)
    pipeline = _pipeline(rig, fusion, anatomy, T_head_mri, detector)
    run = TrackedRun(fusion, rig, T_world={b: [] for b in rig.bodies})
    t_prev = time.perf_counter()
    for st in progress(iter_track(rec, pipeline), len(rec.frames), desc):
        now = time.perf_counter()
        run.frame_ms.append(1000.0 * (now - t_prev))
        run.frames.append(st.index)
        run.timestamps_s.append(st.timestamp_s)
        for b in rig.bodies:
            run.T_world[b].append(st.result.T_world(b))
        run.T_head_coil.append(st.T_head_coil)
        run.stim.append(st.stim)
        run.samples.extend(tag_samples(rig, st.result))
        t_prev = time.perf_counter()  # the samples' own cost is not navapp's
    return run


STAGES = ("decode", "detect", "pose", "fuse", "stimulation")


def staged_timing(
    rec_path: str | Path,
    rig: Rig,
    fusion: str,
    frames: list[int],
    *,
    anatomy: Anatomy | None = None,
    T_head_mri: np.ndarray | None = None,
    detector: str = "apriltag",
) -> list[dict[str, float]]:
    """Milliseconds of each stage of each frame set through ``NavigationPipeline.step`` on
    one thread (no worker pool, no decoding ahead).

    Sequential on purpose: ``navapp track`` overlaps decoding with detection and spreads
    cameras over threads, so its per-frame time hides where the time goes. From the
    step's own timings: ``decode`` the cameras' JPEGs, ``detect`` the detector (the sum of
    the cameras'), ``pose`` the rest of the tracker (per-tag IPPE and edge refinement),
    ``fuse`` the body poses, ``stimulation`` the rest (coil in head, filter, the cast onto
    the cortex, guidance); ``total`` their sum, the latency of one frame set on one
    thread; ``cpu`` that thread's CPU time for the step (the latency on an idle core).
    """
    rec = _subset(Recording.open(rec_path), frames)
    pipeline = NavigationPipeline(
        rig, anatomy, T_head_mri, detector=detector, fusion=fusion, filter_still=fusion == "joint"
    )
    out = []
    for info in rec.frames:
        cams = {}
        for cam in rig.cameras:
            try:
                jpeg, error = rec.read_bytes(info.index, cam.name)[1], None
            except FrameError as e:
                jpeg, error = None, str(e)
            cams[cam.name] = CameraFrame(cam.name, info.timestamp_s, jpeg, error=error)
        cpu0 = time.thread_time()
        st = pipeline.step(FrameSet(info.index, info.timestamp_s, cams))
        cpu_ms = 1000.0 * (time.thread_time() - cpu0)
        detect_ms = sum(c.detect_ms for c in st.result.cameras.values())
        fuse_ms = st.result.timings_ms.get("fuse_ms", 0.0)
        stages = {
            "decode": st.stage_ms["decode"],
            "detect": detect_ms,
            "pose": max(st.stage_ms["track"] - detect_ms - fuse_ms, 0.0),
            "fuse": fuse_ms,
            "stimulation": st.stage_ms["navigate"],
        }
        stages["total"] = sum(stages[s] for s in STAGES)
        stages["cpu"] = cpu_ms
        out.append(stages)
    return out
