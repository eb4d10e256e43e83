"""Camera extrinsics from the tagged bodies themselves, for rigs whose rig.json has no T_world_cam.

The head (and the coil, and any other tagged body) is a calibration object of
known geometry: every frame in which two cameras see the same body ties their
poses together. The work is split so that a live app can feed its own
detections instead of a recording:

1. ``collect_detections`` (a recording) or ``detect_frame_set`` (a live frame
   set): full-frame detection, each tag's corners then taken from its
   edge-refined pose; over a recording, frames spread over
   it, in threads (OpenCV and the AprilTag library release the GIL).
2. ``solve_extrinsics``, on the solver of ``calibration.bundle``: per frame and camera,
   each body's pose in that camera (IPPE of its largest tags, then Levenberg-Marquardt on
   all its corners: a small solver, several times faster here than ``fuse_joint`` with
   the camera at the origin); per camera pair, a robust mean of the relative poses that
   shared bodies imply; camera poses chained from cam0 along a maximum spanning tree of
   the co-visibility graph; then a bundle adjustment of every camera pose (cam0 fixed)
   and one pose per (frame, body) seen by two cameras, over the reprojection error of
   every corner of every tag; tag views that the adjusted model cannot explain are
   dropped and the adjustment repeated.

Whether a calibrated camera has moved since is ``calibration.camera_check``.

World = the rig's first camera ("cam0"): ``T_world_cam0`` is the identity, so
``T_world_camk`` is ``T_cam0_camk``. The tag sizes fix the scale.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, replace

import numpy as np

from navapp.calibration.bundle import (
    FEW_VIEWS,
    HUBER_PX,
    FrameDetections,
    adjust_bundle,
    build_bundle,
    orthonormal,
    per_camera_body_poses,
    spanning_tree,
)
from navapp.config import CameraModel, Rig, TagSpec
from navapp.geometry import pose_sigma_mm_deg, rotation_angle_rad
from navapp.recording import FrameError, FrameInfo, Recording
from navapp.tracking.detect import TagDetection, TagDetector, make_detector
from navapp.tracking.refine import refine_tag, refined_view
from navapp.tracking.tag_pose import estimate_tag_pose
from navapp.workers import shared_pool

HIGH_RESIDUAL_PX = 1.0  # a BA residual above this is reported: a model error, not noise


@dataclass(frozen=True)
class ExtrinsicsResult:
    """Estimated camera poses (world = cam0) and how well they explain the detections."""

    rig: Rig  # every T_world_cam set; the first camera's is the identity
    residual_px: dict[str, float]  # per camera: RMS corner reprojection error after BA
    rms_px: float  # over all corners of all cameras after BA
    initial_rms_px: float  # the same before BA (chained pairwise estimates)
    frames_used: tuple[int, ...]  # frames with a body seen by two cameras
    n_observations: dict[str, int]  # per camera: tag views (4 corners each) in the BA
    sigma_mm: dict[str, float]  # per camera: 1-sigma 3D position uncertainty (cam0: 0)
    sigma_deg: dict[str, float]  # per camera: 1-sigma rotation uncertainty (norm of 3 axes)
    n_rejected: int  # tag views dropped as outliers
    tree: tuple[tuple[str, str], ...]  # (parent, child) camera links used to initialise
    timings_s: dict[str, float]
    warnings: tuple[str, ...] = ()

    @property
    def world_camera(self) -> str:
        return self.rig.cameras[0].name

    def T_cam0_cam(self, name: str) -> np.ndarray:
        return self.rig.camera(name).T_world_cam

    def summary_lines(self) -> list[str]:
        """A short human-readable report (mm and degrees)."""
        out = [
            f"extrinsics from tags: world = {self.world_camera}, "
            f"{len(self.frames_used)} frames, BA residual {self.rms_px:.3f} px RMS "
            f"(before BA {self.initial_rms_px:.2f} px), {self.n_rejected} tag views rejected"
        ]
        for c in self.rig.cameras:
            T = c.T_world_cam
            t_mm = 1000.0 * T[:3, 3]
            angle = np.degrees(rotation_angle_rad(T[:3, :3]))
            out.append(
                f"  {c.name}: {self.n_observations[c.name]} tag views, "
                f"{self.residual_px[c.name]:.3f} px RMS; position "
                f"[{t_mm[0]:.1f}, {t_mm[1]:.1f}, {t_mm[2]:.1f}] mm ± {self.sigma_mm[c.name]:.2f}, "
                f"rotation {angle:.2f} ± {self.sigma_deg[c.name]:.3f} deg"
            )
        out.append("  time: " + ", ".join(f"{k} {v:.2f} s" for k, v in self.timings_s.items()))
        return out


def spread_frames(frames: Sequence[FrameInfo], max_frames: int) -> list[FrameInfo]:
    """At most ``max_frames`` frames evenly spread over the recording (poses vary most so)."""
    if max_frames <= 0:
        raise ValueError(f"max_frames must be positive, got {max_frames}")
    if len(frames) <= max_frames:
        return list(frames)
    idx = np.unique(np.round(np.linspace(0, len(frames) - 1, max_frames)).astype(int))
    return [frames[i] for i in idx]


def detect_refined(
    detector: TagDetector,
    gray: np.ndarray,
    cam: CameraModel,
    tags: Mapping[int, TagSpec],
    refine: bool = True,
) -> tuple[TagDetection, ...]:
    """Full-frame detections, each tag's corners taken from its edge-refined pose.

    Unlike the tracker (which keeps the detector's corners unless the edges show a
    shift), calibration always takes the edge fit: the layout and camera-check tests
    were measured on it, and with the shift-gated corners a learned layout came out
    2 mm off on one tag (tests/test_layout.py); which corners calibration should take
    is open (issue 14).
    """
    out = []
    for d in detector.detect(gray):
        t = tags.get(d.tag_id)
        if refine and t is not None:
            v = estimate_tag_pose(cam.name, d.tag_id, d.corners_px, t.size_m, cam.K, cam.dist)
            r = None if v is None else refine_tag(gray, v, t.size_m, cam.K, cam.dist)
            if r is not None:
                corners = refined_view(v, r, t.size_m, cam.K, cam.dist).corners_px
                d = TagDetection(d.tag_id, corners, d.hamming, d.decision_margin)
        out.append(d)
    return tuple(out)


def detect_frame_set(
    detector: TagDetector,
    rig: Rig,
    frame: int,
    images: Mapping[str, np.ndarray | None],
    refine: bool = True,
) -> FrameDetections:
    """One frame set's detections (``detect_refined``): what a live app collects to calibrate."""
    tags = {tid: t for tid, (_, t) in rig.tag_index().items()}
    cams = {
        n: detect_refined(detector, img, rig.camera(n), tags, refine)
        for n, img in images.items()
        if img is not None
    }
    errors = {n: "no image" for n, img in images.items() if img is None}
    return FrameDetections(frame, cams, errors)


def collect_detections(
    rec: Recording,
    rig: Rig | None = None,
    detector: str | TagDetector = "apriltag",
    max_frames: int = 200,
    workers: int | None = None,
    refine: bool = True,
    on_image: Callable[[], None] | None = None,
) -> list[FrameDetections]:
    """Decode, detect and refine (full frame) every camera's image of frames spread over ``rec``;
    ``on_image()`` after each image (a progress bar)."""
    rig = rig or rec.rig
    tags = {tid: t for tid, (_, t) in rig.tag_index().items()}
    det = detector if isinstance(detector, TagDetector) else make_detector(detector, tags.keys())
    frames = spread_frames(rec.frames, max_frames)
    names = rig.camera_names
    tasks = [(info.index, cam) for info in frames for cam in names]

    def work(task: tuple[int, str]) -> tuple[tuple[TagDetection, ...] | None, str | None]:
        frame, cam = task
        try:
            gray = rec.read_gray(frame, cam)
        except FrameError as e:
            return None, str(e)
        return detect_refined(det, gray, rig.camera(cam), tags, refine), None

    results = []
    for r in shared_pool(workers or os.cpu_count() or 1).map(work, tasks):
        results.append(r)
        if on_image is not None:
            on_image()
    out = []
    for k, info in enumerate(frames):
        chunk = results[k * len(names) : (k + 1) * len(names)]
        cams = {n: d for n, (d, _) in zip(names, chunk, strict=True) if d is not None}
        errors = {n: e for n, (_, e) in zip(names, chunk, strict=True) if e is not None}
        out.append(FrameDetections(info.index, cams, errors))
    return out


def estimate_extrinsics(
    rec: Recording,
    rig: Rig | None = None,
    detector: str | TagDetector = "apriltag",
    max_frames: int = 200,
    workers: int | None = None,
    refine: bool = True,
    huber_px: float = HUBER_PX,
    on_image: Callable[[], None] | None = None,
) -> ExtrinsicsResult:
    """Camera poses (world = cam0) of a recording whose rig lacks them; see the module doc.

    ``refine=False`` skips the edge refinement of the corners: about a third faster,
    and camera poses biased by the detector's corners (sub-millimetre here).
    """
    rig = rig or rec.rig
    t0 = time.perf_counter()
    dets = collect_detections(rec, rig, detector, max_frames, workers, refine, on_image)
    t_detect = time.perf_counter() - t0
    res = solve_extrinsics(rig, dets, huber_px=huber_px)
    warnings = tuple(rec.warnings) + tuple(e for d in dets for e in d.errors.values())
    return replace(
        res,
        timings_s={"detect": t_detect, **res.timings_s},
        warnings=warnings + res.warnings,
    )


def solve_extrinsics(
    rig: Rig, detections: Sequence[FrameDetections], huber_px: float = HUBER_PX
) -> ExtrinsicsResult:
    """Camera poses (world = the first camera) from per-frame detections; see the module doc.

    Raises ``ExtrinsicsError`` naming a camera that sees no tag, or never sees a
    body together with the cameras already placed.
    """
    names = rig.camera_names
    C = len(names)
    t0 = time.perf_counter()
    views, warnings = per_camera_body_poses(rig, detections)
    t1 = time.perf_counter()
    T_wc, tree = spanning_tree(rig, views)
    T_wb, obs, keys = build_bundle(rig, views, T_wc, min_cams=min(2, C))
    t2 = time.perf_counter()
    adj = adjust_bundle(rig.cameras, np.array(T_wc), T_wb, obs, keys, huber_px, covariance=True)
    T_wc_arr, obs, keys, r = adj.T_world_cam, adj.obs, adj.keys, adj.residuals
    t3 = time.perf_counter()
    T_wc_arr = np.array([orthonormal(T) for T in T_wc_arr])  # cam0 stays the identity
    e2 = np.sum(r**2, axis=-1)  # (M, 4) squared corner errors
    per_cam = {
        n: float(np.sqrt(np.mean(e2[obs.cam == i]))) if np.any(obs.cam == i) else float("inf")
        for i, n in enumerate(names)
    }
    counts = {n: int(np.sum(obs.cam == i)) for i, n in enumerate(names)}
    cov = adj.camera_cov
    sigmas = {n: pose_sigma_mm_deg(cov[i]) for i, n in enumerate(names)}
    sigma_mm = {n: s[0] for n, s in sigmas.items()}
    sigma_deg = {n: s[1] for n, s in sigmas.items()}
    rms = float(np.sqrt(np.mean(e2)))
    if rms > HIGH_RESIDUAL_PX:
        warnings.append(
            f"bundle adjustment residual {rms:.2f} px RMS is high: check the intrinsics "
            "and the tag layouts (T_body_tag, size_m) in rig.json"
        )
    warnings.extend(
        f"{n}: only {k} tag views; its pose is poorly constrained (show it the head longer)"
        for n, k in counts.items()
        if k < FEW_VIEWS
    )
    new_rig = rig.with_camera_poses({n: T_wc_arr[i] for i, n in enumerate(names)})
    return ExtrinsicsResult(
        rig=new_rig,
        residual_px=per_cam,
        rms_px=rms,
        initial_rms_px=adj.initial_rms_px,
        frames_used=tuple(sorted({f for f, _ in keys})),
        n_observations=counts,
        sigma_mm=sigma_mm,
        sigma_deg=sigma_deg,
        n_rejected=adj.n_rejected,
        tree=tuple((names[a], names[b]) for a, b in tree),
        timings_s={"body_poses": t1 - t0, "init": t2 - t1, "bundle_adjust": t3 - t2},
        warnings=tuple(warnings),
    )


def calibration_record(res: ExtrinsicsResult, source: str) -> dict:
    """What rig.json keeps of a calibration (under ``calibration.extrinsics``), for checks."""
    return {
        "source": source,
        "rms_px": round(res.rms_px, 4),
        "residual_px": {k: round(v, 4) for k, v in res.residual_px.items()},
        "frames": len(res.frames_used),
        "time": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }
