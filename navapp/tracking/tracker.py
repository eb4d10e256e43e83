"""The tracking stage: grey images of one frame set in, the pose of every body out.

Body-agnostic: it knows tagged rigid bodies, not heads or coils (the coil in the head,
and everything after it, is ``navapp.pipeline``). Per camera, in worker threads (OpenCV
and the AprilTag library release the GIL): detect, per-tag IPPE pose; tags smeared by a
fast or lost body's motion are fitted by their printed pattern (``blur_track``). Then, for
every body, one joint estimate from all its tags in all cameras. Detection is searched only in
windows around where each tag of a tracked body is predicted to be; full frames are
searched only for a camera while some body is lost.
"""

from __future__ import annotations

import time
from concurrent.futures import Executor
from dataclasses import dataclass, field, replace

import numpy as np

from navapp.config import CameraModel, Rig
from navapp.geometry import inv_T, project_points, tag_corners_tag
from navapp.tracking.blur_track import (
    CameraExposure,
    drop_weak_views,
    predicted_pose,
    recover_views,
    refit_blurred,
)
from navapp.tracking.body_pose import BodyPose, Placement, fuse_joint, fuse_paper
from navapp.tracking.detect import Roi, TagDetection, TagDetector, make_detector
from navapp.tracking.motion import BodyMotion, placements, view_offsets_s
from navapp.tracking.refine import refine_view
from navapp.tracking.tag_pose import TagView, estimate_tag_pose
from navapp.tracking.window import BodyWindow

FACING_LIMIT_DEG = 85.0  # tags seen more edge-on than this are not searched for
# ...except around a lost body: a coil lost edge-on to a camera turns while it is lost and
# comes back in view of it (on `hard`, 86 deg when lost, found again at 78 deg 12 frames on).
COAST_FACING_LIMIT_DEG = 89.0
ROI_MARGIN_FRAC = 0.6  # window margin around a predicted tag, as a fraction of its size
ROI_MARGIN_MIN_PX = 24
FINE_SEARCH_BELOW_PX = 60  # windows around tags smaller than this are searched undecimated
# A body lost for up to this many frames is also searched for, undecimated, in windows
# around where it was last seen, widened every frame it stays lost. A full frame is
# searched decimated (9 ms at 1080p), which misses a tag blurred by a quick move of the
# coil or darkened by dim light that the undecimated search still reads (on `hard`, 16
# of the 17 coil frames lost to moderate blur, 3-6 px, were read so).
COAST_FRAMES = 15
COAST_GROWTH_PER_FRAME = 0.5  # extra window margin, in tag sizes, per frame lost
# A body lost for longer than this is searched for in one camera per frame, in turn,
# rather than in every camera every frame (a pointer put down must not cost 30 ms a frame).
PATIENT_SEARCH_AFTER_FRAMES = 30
# Bodies seen in at most this many (camera, tag) views get their views edge-refined:
# there a single view's depth and tilt decide the pose (about 3 ms a view).
REFINE_MAX_VIEWS = 3
# A pose this uncertain (1-sigma, mm) is not output: a tag seen as a blurred sliver can
# yield a pose metres off, and a clinician must see "not tracked" rather than that.
MAX_SIGMA_MM = 10.0


@dataclass(frozen=True)
class SearchPlan:
    """Where one camera looks in one frame: ``rois`` None for the full frame, else those
    windows; ``coast``: undecimated windows around recently lost bodies, searched too."""

    rois: tuple[Roi, ...] | None
    coast: tuple[Roi, ...] = ()


@dataclass(frozen=True)
class CameraResult:
    """What one camera contributed to one frame set."""

    camera: str
    detections: tuple[TagDetection, ...]
    views: tuple[TagView, ...]
    search: str  # "full", "roi", "none" (no image)
    error: str | None = None  # why the image could not be used
    decode_ms: float = 0.0
    detect_ms: float = 0.0


@dataclass(frozen=True)
class FrameResult:
    """Tracking output for one frame set. A body nobody sees is None, never a stale pose."""

    frame: int
    timestamp_s: float
    bodies: dict[str, BodyPose | None]
    cameras: dict[str, CameraResult]
    timings_ms: dict[str, float] = field(default_factory=dict)

    def T_world(self, body: str) -> np.ndarray | None:
        p = self.bodies.get(body)
        return None if p is None else p.T_world_body


def predict_rois(
    cam: CameraModel,
    rig: Rig,
    last: dict[str, np.ndarray],
    margin_frac: float = ROI_MARGIN_FRAC,
    fine_always: bool = False,
    facing_limit_deg: float = FACING_LIMIT_DEG,
) -> list[Roi]:
    """Windows around every tag of each tracked body that should face this camera (within
    ``facing_limit_deg``); ``margin_frac`` of the tag's size around it; ``fine_always``:
    search undecimated."""
    T_cam_world = inv_T(cam.T_world_cam)
    rois = []
    for name, T_world_body in last.items():
        for tag in rig.bodies[name].tags:
            T_cam_tag = T_cam_world @ T_world_body @ tag.T_body_tag
            centre = T_cam_tag[:3, 3]
            if centre[2] <= 0.02:
                continue
            to_cam = -centre / np.linalg.norm(centre)
            if np.degrees(np.arccos(np.clip(T_cam_tag[:3, 2] @ to_cam, -1, 1))) > facing_limit_deg:
                continue
            uv = project_points(cam.K, cam.dist, T_cam_tag, tag_corners_tag(tag.size_m))
            lo, hi = uv.min(axis=0), uv.max(axis=0)
            if hi[0] < 0 or hi[1] < 0 or lo[0] >= cam.width or lo[1] >= cam.height:
                continue
            size = float(np.max(hi - lo))
            m = max(ROI_MARGIN_MIN_PX, margin_frac * size)
            fine = fine_always or size < FINE_SEARCH_BELOW_PX
            box = (int(lo[0] - m), int(lo[1] - m), int(hi[0] + m) + 1, int(hi[1] + m) + 1)
            rois.append(Roi(*box, fine=fine))
    return rois


class Tracker:
    """Stateful tracker: keeps the last poses to predict windows and settle ambiguities."""

    def __init__(
        self,
        rig: Rig,
        detector: str | TagDetector = "apriltag",
        fusion: str = "joint",
        use_roi: bool = True,
        executor: Executor | None = None,
        refine: bool = True,
    ):
        if fusion not in ("joint", "paper"):
            raise ValueError(f"unknown fusion {fusion!r} (choose joint or paper)")
        if not rig.has_extrinsics:
            raise ValueError("every camera needs T_world_cam; estimate extrinsics first")
        self.rig = rig
        self.cameras = {c.name: c for c in rig.cameras}
        self.tag_index = rig.tag_index()
        self.detector = (
            detector
            if isinstance(detector, TagDetector)
            else make_detector(detector, self.tag_index.keys())
        )
        self.fusion = fusion
        self.use_roi = use_roi
        self.executor = executor
        self.last: dict[str, np.ndarray] = {}
        self.last_seen: dict[str, np.ndarray] = {}  # a lost body's last pose, while coasting
        self.last_seen_s: dict[str, float] = {}  # ...and its time
        self.lost_frames: dict[str, int] = dict.fromkeys(rig.bodies, 10**9)
        # Each body's recent motion: views of free-running cameras are propagated by it.
        self.motion = {b: BodyMotion() for b in rig.bodies}
        # ...and its last frame sets' corners, to fit its pose and twist together.
        self.windows = {b: BodyWindow() for b in rig.bodies}
        # Each camera's exposure as the pattern fits of smeared tags measure it.
        self.exposure = {c: CameraExposure() for c in self.cameras}
        self.refine = refine
        self._refine_bodies: set[str] = set(rig.bodies)
        self._frames_seen = 0

    def reset(self) -> None:
        self.last = {}
        self.last_seen = {}
        self.last_seen_s = {}
        self.lost_frames = dict.fromkeys(self.rig.bodies, 10**9)
        for m in self.motion.values():
            m.reset()
        for w in self.windows.values():
            w.reset()

    def _placements(
        self,
        body: str,
        views: list[TagView],
        timestamp_s: float,
        capture_times_s: dict[str, float] | None,
    ) -> tuple[list[Placement] | None, float, np.ndarray | None, np.ndarray | None]:
        """Where each view's tag was in the body at ``timestamp_s`` (``tracking.motion``;
        None when every view was taken then, or the body's motion is not known), the
        views' mean offset from it (s), the twist they were propagated by and each
        corner's offset (s, (n_views, 4); None when all are 0)."""
        offsets = view_offsets_s(views, self.cameras, timestamp_s, capture_times_s)
        if not np.any(offsets):
            return None, 0.0, None, None
        twist = self.motion[body].twist_at(timestamp_s)
        tags = [self.tag_index[v.tag_id][1] for v in views]
        return placements(tags, offsets, twist), float(np.mean(offsets)), twist, offsets

    def _search_plan(self) -> dict[str, SearchPlan]:
        """Per camera: the full frame or windows to search, and coasting windows.

        Tracked bodies are searched in windows around their predicted tags. While a
        body is lost, full frames are searched too: in every camera for the first
        ``PATIENT_SEARCH_AFTER_FRAMES`` frames, then in one camera per frame. A camera
        with no window predicted (the first frame, or no tracked body in its view)
        searches its full frame: windows around nothing would find nothing. A body
        lost for at most ``COAST_FRAMES`` is searched undecimated around its last pose too.
        """
        lost = [b for b in self.rig.bodies if b not in self.last]
        recently_lost = any(self.lost_frames[b] < PATIENT_SEARCH_AFTER_FRAMES for b in lost)
        names = list(self.cameras)
        turn = names[self._frames_seen % len(names)]
        coasting = {
            b: T
            for b, T in self.last_seen.items()
            if b in lost and self.lost_frames[b] <= COAST_FRAMES
        }
        plan: dict[str, SearchPlan] = {}
        for name, cam in self.cameras.items():
            coast: list[Roi] = []
            for b, T in coasting.items():
                grow = ROI_MARGIN_FRAC + COAST_GROWTH_PER_FRAME * self.lost_frames[b]
                coast += predict_rois(cam, self.rig, {b: T}, grow, True, COAST_FACING_LIMIT_DEG)
            if not self.use_roi or (lost and (recently_lost or name == turn)):
                plan[name] = SearchPlan(None, tuple(coast))
            else:
                rois = tuple(predict_rois(cam, self.rig, self.last)) or None
                plan[name] = SearchPlan(rois, tuple(coast))
        return plan

    def process_camera(
        self,
        camera: str,
        image: np.ndarray | None,
        plan: SearchPlan,
        error: str | None,
    ) -> CameraResult:
        """Detect and estimate tag poses in one image; safe to run in a worker thread."""
        if image is None:
            return CameraResult(camera, (), (), "none", error)
        cam = self.cameras[camera]
        t0 = time.perf_counter()
        dets = self.detector.detect(image, plan.rois)
        if plan.coast:
            found = {d.tag_id for d in dets}
            extra = self.detector.detect(image, plan.coast)
            dets = sorted(
                [*dets, *(d for d in extra if d.tag_id not in found)], key=lambda d: d.tag_id
            )
        t1 = time.perf_counter()
        views = []
        for d in dets:
            body, tag = self.tag_index[d.tag_id]
            v = estimate_tag_pose(camera, d.tag_id, d.corners_px, tag.size_m, cam.K, cam.dist)
            if v is None:
                continue
            if self.refine and body in self._refine_bodies:
                v = refine_view(image, v, tag.size_m, cam.K, cam.dist)
            views.append(v)
        return CameraResult(
            camera,
            tuple(dets),
            tuple(views),
            "full" if plan.rois is None else "roi",
            None,
            0.0,
            1000 * (t1 - t0),
        )

    def detect_all(
        self, images: dict[str, np.ndarray | None], errors: dict[str, str] | None = None
    ) -> dict[str, CameraResult]:
        errors = errors or {}
        plan = self._search_plan()
        names = list(self.cameras)
        args = [(n, images.get(n), plan[n], errors.get(n)) for n in names]
        if self.executor is None:
            results = [self.process_camera(*a) for a in args]
        else:
            results = list(self.executor.map(lambda a: self.process_camera(*a), args))
        return dict(zip(names, results, strict=True))

    def fuse(
        self,
        frame: int,
        timestamp_s: float,
        cams: dict[str, CameraResult],
        capture_times_s: dict[str, float] | None = None,
    ) -> FrameResult:
        t0 = time.perf_counter()
        by_body: dict[str, list[TagView]] = {b: [] for b in self.rig.bodies}
        for r in cams.values():
            for v in r.views:
                by_body[self.tag_index[v.tag_id][0]].append(v)
        bodies: dict[str, BodyPose | None] = {}
        propagated: dict[str, tuple[float, np.ndarray | None]] = {}
        for name, views in by_body.items():
            spec = self.rig.bodies[name]
            if not views:
                bodies[name] = None
                continue
            placed, mean_offset, twist, offsets = self._placements(
                name, views, timestamp_s, capture_times_s
            )
            propagated[name] = (mean_offset, twist)
            if self.fusion == "joint":
                bodies[name] = fuse_joint(spec, views, self.cameras, self.last.get(name), placed)
                if offsets is not None:  # free-running cameras: pose and twist together
                    prior = self.motion[name].twist_prior(timestamp_s)
                    bodies[name], _ = self.windows[name].update(
                        spec, views, self.cameras, timestamp_s, offsets, bodies[name], prior
                    )
            else:
                bodies[name] = fuse_paper(spec, views, self.cameras, placed)
            pose = bodies[name]
            if pose is not None and not pose.sigma_translation_mm <= MAX_SIGMA_MM:
                bodies[name] = None  # seen, but too poorly to navigate by (blur, a sliver)
        self.last = {n: p.T_world_body for n, p in bodies.items() if p is not None}
        self.last_seen.update(self.last)
        self.last_seen_s.update(dict.fromkeys(self.last, timestamp_s))
        for n, p in bodies.items():
            self.lost_frames[n] = 0 if p is not None else self.lost_frames[n] + 1
            self.motion[n].add(timestamp_s, p, *propagated.get(n, (0.0, None)))
        self._refine_bodies = {
            n for n, p in bodies.items() if p is None or p.n_views <= REFINE_MAX_VIEWS
        }
        self._frames_seen += 1
        timings = {"fuse_ms": 1000 * (time.perf_counter() - t0)}
        return FrameResult(frame, timestamp_s, bodies, cams, timings)

    def process(
        self,
        images: dict[str, np.ndarray | None],
        frame: int = 0,
        timestamp_s: float = 0.0,
        errors: dict[str, str] | None = None,
        capture_times_s: dict[str, float] | None = None,
    ) -> FrameResult:
        """Track one frame set. ``capture_times_s``: each camera's own capture time (its
        first image row; a camera not listed was captured at ``timestamp_s``); the poses
        are for ``timestamp_s``."""
        cams = self.detect_all(images, errors)
        t0 = time.perf_counter()
        cams, tried = self._fit_blurred(images, cams, timestamp_s)
        result = self.fuse(frame, timestamp_s, cams, capture_times_s)
        if tried:
            result.timings_ms["blur_fit_ms"] = 1000 * (time.perf_counter() - t0)
        return result

    def _fit_blurred(
        self,
        images: dict[str, np.ndarray | None],
        cams: dict[str, CameraResult],
        timestamp_s: float,
    ) -> tuple[dict[str, CameraResult], bool]:
        """Tags smeared by motion, fitted by their pattern (``blur_track``). A body no
        camera read, though seen within ``COAST_FRAMES``, is fitted at its predicted pose in
        every image; a view of a body moving fast enough to smear it is fitted again from
        the detector's corners. Returns the cameras' results with those views, and whether
        any fit was needed."""
        twists = {b: m.twist_at(timestamp_s) for b, m in self.motion.items()}
        twists = {b: t for b, t in twists.items() if t is not None}
        seen = {self.tag_index[v.tag_id][0] for r in cams.values() for v in r.views}
        predicted = {
            b: (
                predicted_pose(
                    T, twists.get(b), timestamp_s - self.last_seen_s.get(b, timestamp_s)
                ),
                twists.get(b),
            )
            for b, T in self.last_seen.items()
            if self.lost_frames[b] <= COAST_FRAMES and (b not in seen or b in twists)
        }
        if not predicted:
            return cams, False
        lost = set(predicted) - seen
        names = [n for n in self.cameras if images.get(n) is not None]

        def fit(name: str) -> tuple[TagView, ...]:
            gray, cam, views = images[name], self.cameras[name], cams[name].views
            found = {v.tag_id for v in views}
            views = refit_blurred(gray, cam, views, self.tag_index, twists, self.exposure[name])
            return views + tuple(recover_views(gray, cam, self.rig.bodies, predicted, lost, found))

        fits = map(fit, names) if self.executor is None else self.executor.map(fit, names)
        found = dict(zip(names, fits, strict=True))
        fitted = {
            (n, v.tag_id)
            for n, vs in found.items()
            for v in vs
            if not any(v is w for w in cams[n].views)
        }
        kept = drop_weak_views(found, fitted, self.tag_index)
        return {n: replace(r, views=kept.get(n, r.views)) for n, r in cams.items()}, True
