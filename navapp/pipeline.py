"""The one navigation pipeline: a frame set in, one ``NavState`` out.

``NavigationPipeline.step`` runs every stage of a frame set, in this order, with the same
code wherever the frames come from:

    decode        navapp.frames (FrameSet.decode / decode_gray: truncated, corrupt, wrong size)
    track         navapp.tracking.Tracker: the pose of every tagged body (body-agnostic)
    coil in head  navapp.navigation.coil_in_head
    filter        navapp.navigation.Navigator: the stillness filter
    stimulation   the same Navigator: the point on the cortex and its uncertainty
    guidance      navapp.targeting.guidance_errors, OnTargetMonitor, navapp.guidance

``navapp track`` (``navapp.offline``), the live app (``NavApp``, on its tracking thread), the
terminal demo and the benchmarks all call it, and the streams, pages, recorder and
``poses.jsonl`` (``navapp.poses_jsonl``) read its ``NavState``, so a recording re-tracked
offline gives exactly what was shown live. Pure of IO and asyncio: it runs in a worker
thread, and a test can call it on frames of its own.
"""

from __future__ import annotations

import time
from concurrent.futures import Executor
from dataclasses import dataclass, field

import numpy as np

from navapp.anatomy import Anatomy
from navapp.clock import SESSION_CLOCK, SessionClock
from navapp.config import Rig
from navapp.frames import DecodedFrames, FrameSet
from navapp.guidance import GuidanceView, LostClock, guidance_view, missing
from navapp.navigation import Navigator, coil_in_head
from navapp.targeting import (
    GuidanceErrors,
    OnTargetMonitor,
    OnTargetThresholds,
    StimulationPoint,
    StimulationUncertainty,
    Target,
    guidance_errors,
)
from navapp.tracking.detect import TagDetector
from navapp.tracking.tracker import FrameResult, Tracker


@dataclass(frozen=True)
class CameraStatus:
    name: str
    state: str  # "tracking" (sees tags), "no tags", "no frame"
    error: str | None
    tags: tuple[int, ...]
    search: str

    def to_json(self) -> dict:
        return {
            "name": self.name,
            "state": self.state,
            "error": self.error,
            "tags": list(self.tags),
            "search": self.search,
        }


@dataclass(frozen=True)
class BodyStatus:
    name: str
    tracked: bool
    tags: tuple[int, ...] = ()
    cameras: tuple[str, ...] = ()
    residual_px: float | None = None
    sigma_mm: float | None = None
    sigma_deg: float | None = None

    def to_json(self) -> dict:
        return {
            "name": self.name,
            "tracked": self.tracked,
            "tags": list(self.tags),
            "cameras": list(self.cameras),
            "residual_px": self.residual_px,
            "sigma_mm": self.sigma_mm,
            "sigma_deg": self.sigma_deg,
        }


@dataclass(frozen=True, eq=False)
class NavState:
    """Everything known after one frame set (world and head frames, metres).

    Times are on the session clock (``navapp.clock``) live; offline, ``timestamp_s`` is
    the recording's own (``frames.csv``)."""

    index: int
    timestamp_s: float  # capture time of the frame set
    time_unix: float  # the same instant as Unix time
    tracked_s: float  # when this state was ready
    frameset: FrameSet
    result: FrameResult  # the tracker's raw body poses and per-camera detections
    T_world_head: np.ndarray | None
    T_world_coil: np.ndarray | None  # T_world_head @ T_head_coil, else the coil's own pose
    T_head_coil: np.ndarray | None  # filtered (stillness filter)
    cov_head_coil: np.ndarray | None
    T_head_coil_raw: np.ndarray | None  # this frame's own estimate
    cov_head_coil_raw: np.ndarray | None
    frames_averaged: int  # measurements in the filter's fit (0: coil not in the head)
    T_head_mri: np.ndarray
    stim: StimulationPoint | None
    uncertainty: StimulationUncertainty | None
    target: Target | None
    target_id: str | None
    errors: GuidanceErrors | None
    on_target: bool
    cameras: dict[str, CameraStatus]
    bodies: dict[str, BodyStatus]
    track_ms: float
    guidance: GuidanceView  # what every screen shows of this frame (navapp/guidance.py)
    # ms of each part of ``track_ms``: "decode" (0 when given decoded), "track" (the
    # tracker: detection, per-tag poses, fusion), "navigate" (coil in head, filter,
    # stimulation point, guidance); navapp bench paper reports them
    stage_ms: dict[str, float] = field(default_factory=dict)

    @property
    def latency_ms(self) -> float:
        return 1000.0 * (self.tracked_s - self.timestamp_s)

    def status_json(self) -> dict:
        return {
            "frame": self.index,
            "timestamp_s": self.timestamp_s,
            "cameras": {k: v.to_json() for k, v in self.cameras.items()},
            "bodies": {k: v.to_json() for k, v in self.bodies.items()},
            "stimulation_point_head": None if self.stim is None else self.stim.point_head.tolist(),
            "stimulation_sigma_mm": None if self.uncertainty is None else self.uncertainty.sigma_mm,
            "target": self.target_id,
            "guidance": None if self.errors is None else self.errors.to_json(),
            "on_target": self.on_target,
            "guide": self.guidance.to_json(),
            "track_ms": self.track_ms,
        }


class NavigationPipeline:
    """Stateful per-frame pipeline: decode -> Tracker -> coil in head -> Navigator (filter,
    stimulation point) -> guidance and the on-target state."""

    def __init__(
        self,
        rig: Rig,
        anatomy: Anatomy | None = None,
        T_head_mri: np.ndarray | None = None,
        *,
        detector: str | TagDetector = "apriltag",
        fusion: str = "joint",
        use_roi: bool = True,
        filter_still: bool = True,
        executor: Executor | None = None,
        thresholds: OnTargetThresholds | None = None,
        clock: SessionClock = SESSION_CLOCK,
    ) -> None:
        self.tracker = Tracker(rig, detector, fusion, use_roi, executor)
        self.nav = Navigator(anatomy, T_head_mri, filter_still)
        self.clock = clock
        # The limits of a target without its own (the demo widens the gap band).
        self.default_thresholds = thresholds or OnTargetThresholds()
        self.monitor = OnTargetMonitor(self.default_thresholds)
        self.lost = LostClock()
        self._target_id: str | None = None

    @property
    def rig(self) -> Rig:
        return self.tracker.rig

    @property
    def anatomy(self) -> Anatomy | None:
        return self.nav.anatomy

    @property
    def T_head_mri(self) -> np.ndarray:
        return self.nav.T_head_mri

    @T_head_mri.setter
    def T_head_mri(self, T: np.ndarray) -> None:
        self.nav.T_head_mri = np.asarray(T, float)

    def thresholds_for(self, target: Target | None) -> OnTargetThresholds:
        """The on-target limits of ``target``: its own, else the defaults."""
        if target is not None and target.thresholds is not None:
            return target.thresholds
        return self.default_thresholds

    def follow(self, target: Target | None, target_id: str | None) -> None:
        """The monitor follows the active target, the one place its limits are set: a new
        target starts off target; an edit of the limits applies from this frame on."""
        if target_id != self._target_id:
            self.monitor.reset()
            self._target_id = target_id
        self.monitor.thresholds = self.thresholds_for(target)

    def use_rig(self, rig: Rig) -> None:
        """Track with a recalibrated rig (call between steps, on the stepping thread): a new
        tracker with the same detector; the coil filter and on-target state carry on."""
        old = self.tracker
        self.tracker = Tracker(rig, old.detector, old.fusion, old.use_roi, old.executor, old.refine)

    def step(
        self,
        fs: FrameSet,
        target: Target | None = None,
        target_id: str | None = None,
        *,
        decoded: DecodedFrames | None = None,
    ) -> NavState:
        """Run every stage on one frame set. ``decoded``: its images already decoded by
        ``FrameSet.decode`` or ``navapp.frames.decode_gray`` (``navapp track`` decodes a
        few frames ahead on its workers); otherwise they are decoded here."""
        t0 = time.perf_counter()
        if decoded is None:
            decoded = fs.decode(self.rig.cameras)
        t_decoded = time.perf_counter()
        res = self.tracker.process(
            decoded.images, fs.index, fs.timestamp_s, decoded.errors, fs.capture_times()
        )
        t_tracked = time.perf_counter()
        T_hc_raw, cov_raw = coil_in_head(res)
        nf = self.nav.update(T_hc_raw, cov_raw, fs.timestamp_s)
        T_hc, cov, stim, unc = nf.T_head_coil, nf.cov_head_coil, nf.stim, nf.stim_uncertainty
        self.follow(target, target_id)
        err = None if target is None else guidance_errors(target, T_hc, stim, self.T_head_mri)
        on = self.monitor.update(err, fs.timestamp_s) if target is not None else False
        T_wh = res.T_world("head")
        T_wc = res.T_world("coil")
        if T_wh is not None and T_hc is not None:
            T_wc = T_wh @ T_hc  # show the filtered coil, consistent with the stimulation point
        cams = _camera_status(res)
        bodies = _body_status(self.rig, res)
        time_unix = self.clock.unix(fs.timestamp_s)
        view = guidance_view(
            frame=fs.index,
            timestamp_s=fs.timestamp_s,
            time_unix=time_unix,
            tracked_unix=self.clock.now_unix(),
            target=target,
            target_id=target_id,
            errors=err,
            monitor=self.monitor,
            lost=self.lost.update(
                missing(
                    T_wh is not None,
                    res.T_world("coil") is not None,
                    any(c.state != "no frame" for c in cams.values()),
                ),
                fs.timestamp_s,
            ),
            T_head_coil=T_hc,
            stim=stim,
            T_head_mri=self.T_head_mri,
            sigma_mm=None if unc is None else unc.sigma_mm,
            cameras={k: c.state for k, c in cams.items()},
            bodies={k: b.tracked for k, b in bodies.items()},
        )
        t_end = time.perf_counter()
        return NavState(  # in field order
            fs.index,
            fs.timestamp_s,
            time_unix,
            self.clock.now_s(),
            fs,
            res,
            T_wh,
            T_wc,
            T_hc,
            cov,
            T_hc_raw,
            cov_raw,
            nf.frames_averaged,
            self.T_head_mri,
            stim,
            unc,
            target,
            target_id,
            err,
            on,
            cams,
            bodies,
            1000 * (t_end - t0),
            view,
            {
                "decode": 1000 * (t_decoded - t0),
                "track": 1000 * (t_tracked - t_decoded),
                "navigate": 1000 * (t_end - t_tracked),
            },
        )


def _camera_status(res: FrameResult) -> dict[str, CameraStatus]:
    cams = {}
    for name, cr in res.cameras.items():
        if cr.error is not None or cr.search == "none":
            state = "no frame"
        else:
            state = "tracking" if cr.detections else "no tags"
        tags = tuple(sorted(d.tag_id for d in cr.detections))
        cams[name] = CameraStatus(name, state, cr.error, tags, cr.search)
    return cams


def _body_status(rig: Rig, res: FrameResult) -> dict[str, BodyStatus]:
    bodies = {}
    for name in rig.bodies:
        p = res.bodies.get(name)
        if p is None:
            bodies[name] = BodyStatus(name, False)
        else:
            bodies[name] = BodyStatus(
                name,
                True,
                tuple(p.tags),
                tuple(p.cameras),
                float(p.residual_px),
                p.sigma_translation_mm,
                p.sigma_rotation_deg,
            )
    return bodies


def world_from_mri(state: NavState) -> np.ndarray | None:
    """``T_world_mri`` of this state (may carry the registration's scale), or None."""
    if state.T_world_head is None:
        return None
    return state.T_world_head @ state.T_head_mri


def mri_ray(state: NavState, origin_world: np.ndarray, dir_world: np.ndarray):
    """A world ray in the MRI frame (unit direction), or None while the head is lost."""
    T = world_from_mri(state)
    if T is None:
        return None
    A = np.linalg.inv(T)
    o = A[:3, :3] @ origin_world + A[:3, 3]
    d = A[:3, :3] @ dir_world
    return o, d / np.linalg.norm(d)
