"""Has a camera moved since calibration? ``check_extrinsics`` gives one verdict per camera.

Two views of the same evidence, one frame set's detections at a time (``FrameDetections``):
the reprojection residual with the rig's camera poses held fixed against the residual with
them re-estimated (``extrinsics.solve_extrinsics``), and the re-estimated poses aligned to
the rig's through the cameras that agree.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from navapp.calibration import bundle
from navapp.calibration.bundle import HUBER_PX, ExtrinsicsError, FrameDetections
from navapp.calibration.extrinsics import ExtrinsicsResult, solve_extrinsics
from navapp.config import Rig
from navapp.geometry import inv_T, rotation_angle_rad

MOVED_MM = 2.0  # a camera whose pose differs more than this from the rig's has moved...
MOVED_DEG = 0.2  # ...or more than this
MOVED_SIGMAS = 3.0  # ...and than this many standard deviations of its re-estimated pose
MOVED_RESIDUAL_FACTOR = 3.0  # a residual with the rig's poses this many times
MOVED_RESIDUAL_FLOOR_PX = 0.3  # ...(and this many px) worse than re-estimated is "elevated"
SMALL_TAG_PX = 20.0  # median tag side (px) below which a camera's pose may be biased


@dataclass(frozen=True)
class CameraCheck:
    """One camera's verdict: does the rig's ``T_world_cam`` still explain what it sees?"""

    name: str
    moved: bool
    residual_rig_px: float  # RMS with every camera at the rig's pose
    residual_now_px: float  # RMS with every camera re-estimated from this recording
    shift_mm: float  # re-estimated pose against the rig's, after the best common alignment
    turn_deg: float
    n_views: int
    calibrated_px: float | None  # the residual recorded at calibration, if rig.json has it
    sigma_mm: float = 0.0  # 1-sigma uncertainty of the re-estimated position
    sigma_deg: float = 0.0
    tag_px: float | None = None  # median side of the tags this camera sees (px)

    def line(self) -> str:
        verdict = "MOVED" if self.moved else "ok"
        cal = "" if self.calibrated_px is None else f" (at calibration {self.calibrated_px:.3f})"
        small = (
            f"; its tags are small ({self.tag_px:.0f} px), so its pose is less certain "
            "than its figures say"
            if self.tag_px is not None and self.tag_px < SMALL_TAG_PX
            else ""
        )
        return (
            f"{self.name}: {verdict}: residual {self.residual_rig_px:.3f} px with the rig's pose"
            f"{cal}, {self.residual_now_px:.3f} px re-estimated; pose differs by "
            f"{self.shift_mm:.1f} ± {self.sigma_mm:.1f} mm, {self.turn_deg:.2f} ± "
            f"{self.sigma_deg:.2f} deg ({self.n_views} tag views){small}"
        )

    def to_json(self) -> dict:
        return {k: getattr(self, k) for k in self.__dataclass_fields__}


def _anchor_alignment(
    T_rig: np.ndarray, T_now: np.ndarray, limit_mm: np.ndarray, limit_deg: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per camera (shift m, turn rad) after aligning the new poses to the rig's through the
    camera that best agrees with the others (the cameras that stayed agree with each other),
    and that alignment ``A`` (rig world from re-estimated world)."""
    best = None
    for a in range(len(T_rig)):
        A = T_rig[a] @ inv_T(T_now[a])
        D = [inv_T(T_rig[k]) @ A @ T_now[k] for k in range(len(T_rig))]
        shift = np.array([np.linalg.norm(d[:3, 3]) for d in D])
        turn = np.array([rotation_angle_rad(d[:3, :3]) for d in D])
        stayed = (1000 * shift <= limit_mm) & (np.degrees(turn) <= limit_deg)
        score = (int(np.sum(stayed)), -float(np.sum(shift)))
        if best is None or score > best[0]:
            best = (score, shift, turn, A)
    if best[0][0] < 2 <= len(T_rig):  # no two cameras agree: none can be trusted as anchor
        shift = np.maximum(best[1], np.max(best[1]))
        turn = np.maximum(best[2], np.max(best[2]))
        return shift, turn, T_rig[0] @ inv_T(T_now[0])
    return best[1], best[2], best[3]


def _median_tag_px(detections: Sequence[FrameDetections], name: str) -> float | None:
    sides = [
        float(
            np.mean(np.linalg.norm(np.diff(d.corners_px, axis=0, append=d.corners_px[:1]), axis=1))
        )
        for fd in detections
        for d in fd.cameras.get(name, ())
    ]
    return float(np.median(sides)) if sides else None


@dataclass(frozen=True)
class ExtrinsicsCheck:
    """``check_extrinsics``'s verdicts, and the rig with the moved cameras re-estimated."""

    cameras: list[CameraCheck]
    estimate: ExtrinsicsResult  # every camera re-estimated (world = the first camera)
    updated_rig: Rig  # the rig's poses, with each moved camera's replaced (rig's world kept)

    @property
    def moved(self) -> list[str]:
        return [c.name for c in self.cameras if c.moved]


def check_extrinsics(
    rig: Rig, detections: Sequence[FrameDetections], huber_px: float = HUBER_PX
) -> ExtrinsicsCheck:
    """Has a camera moved since calibration? One verdict per camera (see ``CameraCheck``).

    Two views of the same evidence: the reprojection residual of each camera with the
    rig's poses held fixed (only the bodies' poses adjusted) against the residual with
    the poses re-estimated; and the re-estimated pose itself, aligned to the rig's
    through the cameras that agree, since the world frame of either may be any. A camera
    is moved when its aligned pose differs beyond ``MOVED_MM`` or ``MOVED_DEG`` and
    beyond ``MOVED_SIGMAS`` of its own uncertainty (a camera that sees one small tag is
    placed to millimetres only); if none does but the rig's poses leave a residual well
    above the re-estimated one, the camera that differs most. With two cameras that
    disagree, both are flagged. The updated rig keeps the cameras that stayed, so the
    world frame (and everything registered in it) does not change.
    """
    if not rig.has_extrinsics:
        raise ExtrinsicsError("the rig has no camera poses to check (calibrate extrinsics first)")
    names = rig.camera_names
    now = solve_extrinsics(rig, detections, huber_px)
    views, _ = bundle.per_camera_body_poses(rig, detections)
    T_rig = np.array([c.T_world_cam for c in rig.cameras])
    T_wb, obs, keys = bundle.build_bundle(rig, views, list(T_rig), min_cams=min(2, len(names)))
    adj = bundle.adjust_bundle(rig.cameras, T_rig, T_wb, obs, keys, huber_px, fix_cameras=True)
    e2 = np.sum(adj.residuals**2, axis=-1)
    T_now = np.array([now.rig.camera(n).T_world_cam for n in names])
    sig_mm = np.array([now.sigma_mm[n] for n in names])
    sig_deg = np.array([now.sigma_deg[n] for n in names])
    limit_mm = np.maximum(MOVED_MM, MOVED_SIGMAS * sig_mm)  # sigmas are relative to cam0
    limit_deg = np.maximum(MOVED_DEG, MOVED_SIGMAS * sig_deg)
    shift, turn, A = _anchor_alignment(T_rig, T_now, limit_mm, limit_deg)
    recorded = rig.extra.get("calibration", {}).get("extrinsics", {}).get("residual_px", {})
    sel = [adj.obs.cam == i for i in range(len(names))]
    r_rig = [float(np.sqrt(np.mean(e2[m]))) if np.any(m) else float("inf") for m in sel]
    r_now = [now.residual_px[n] for n in names]
    elevated = any(
        a > max(MOVED_RESIDUAL_FACTOR * b, b + MOVED_RESIDUAL_FLOOR_PX)
        for a, b in zip(r_rig, r_now, strict=True)
    )
    badness = 1000 * shift / limit_mm + np.degrees(turn) / limit_deg
    moved = (1000 * shift > limit_mm) | (np.degrees(turn) > limit_deg)
    if elevated and not np.any(moved):  # a residual the poses cannot explain: the likeliest
        moved[int(np.argmax(badness))] = True
    out = []
    for i, n in enumerate(names):
        cal = recorded.get(n) if isinstance(recorded, dict) else None
        out.append(
            CameraCheck(
                n,
                bool(moved[i]),
                r_rig[i],
                r_now[i],
                1000.0 * float(shift[i]),
                float(np.degrees(turn[i])),
                now.n_observations[n],
                float(cal) if isinstance(cal, (int, float)) else None,
                float(sig_mm[i]),
                float(sig_deg[i]),
                _median_tag_px(detections, n),
            )
        )
    updated = rig.with_camera_poses(
        {n: bundle.orthonormal(A @ T_now[i]) for i, n in enumerate(names) if moved[i]}
    )
    return ExtrinsicsCheck(out, now, updated)
