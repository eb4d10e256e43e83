"""A handheld's pose from two sources: the head tags in its own image, and the fixed rig
seeing both the head and the tag body on the device (rig.json's ``device`` body).

Why two: the device's own view gives ``T_cam_head`` directly and registers best to its
image, but it stops whenever the head tags leave the device's view (a hand turns the
tablet, the coil covers the forehead tag). The rig keeps seeing the device's tag and the
head, so ``T_cam_head = inv(T_devicebody_cam) @ T_devicebody_head`` continues the overlay,
once ``T_devicebody_cam`` (where the camera sits behind its tag) is known. That offset is
learned while both exist (``OffsetLearner``: a robust average over frames) or given in
rig.json (``device_offsets``).

Fusion is inverse-covariance in the right perturbation of ``T_cam_head`` (head frame,
``tracking/body_pose.py``'s convention): both sources are strongly anisotropic (one
camera's pose is poor along its view ray, the rig path carries the offset's rotation
error as a lever arm), so a scalar weight per source would spoil the good directions of
one with the bad of the other; the covariances say which directions each knows.
Sources that disagree beyond chance (the offset wrong, an IPPE flip) are not averaged:
the device's own view wins, since it is what the overlay is drawn on.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.spatial.transform import Rotation

from navapp.geometry import inv_T, skew, so3_exp, so3_log
from navapp.pose_history import around, fraction, interpolate_T
from navapp.tracking.body_pose import BodyPose, relative_pose, right_log, right_perturb

MIN_OFFSET_FRAMES = 10  # frames with both sources before the learned offset is used
OFFSET_FRAMES_KEPT = 300  # the newest pairs the offset is averaged over
# Once the offset has settled it is refitted every this many pairs, from its last value (a
# fit over 300 pairs takes ~10 ms on the devices' one thread; every frame needs none).
REFIT_EVERY = 10
# Consecutive frames' errors are correlated (the same hand pose, the same lighting), so the
# offset is taken as known no better than this many independent frames would make it.
OFFSET_INDEPENDENT_FRAMES = 30
OUTLIER_SIGMAS = 3.0  # a pair farther than this (robust sigmas) from the average is dropped
MIN_SPREAD_M = 0.5e-3  # robust scale floors: a perfect synthetic stream has no spread
MIN_SPREAD_RAD = np.radians(0.1)
# Squared Mahalanobis distance between the two sources beyond which they are not fused:
# chi-square with 6 degrees of freedom at 99.9 %.
AGREE_CHI2 = 22.46


@dataclass(frozen=True, eq=False)
class PoseEstimate:
    """``T_cam_head`` (device camera, metres) with its 6x6 covariance (right perturbation
    [w (rad), v (m)], head frame)."""

    T: np.ndarray
    cov: np.ndarray


@dataclass(frozen=True, eq=False)
class RigSample:
    """The rig's device body and head at one frame set: ``T_devicebody_head`` and its
    covariance (right perturbation, head frame), at the frame set's capture time."""

    time_s: float
    T_body_head: np.ndarray
    cov: np.ndarray


@dataclass(frozen=True, eq=False)
class RigOffset:
    """``T_devicebody_cam``: the device camera in its tag body, with its covariance (right
    perturbation, camera frame) and how it was made."""

    T_body_cam: np.ndarray
    cov: np.ndarray
    frames: int  # pairs averaged (0: given in rig.json)
    spread_mm: float | None  # RMS distance of the kept pairs' camera positions to the average
    spread_deg: float | None
    rejected: int = 0  # pairs dropped as outliers

    def to_json(self) -> dict:
        return {
            "frames": self.frames,
            "spread_mm": self.spread_mm,
            "spread_deg": self.spread_deg,
            "rejected": self.rejected,
            "source": "learned" if self.frames else "rig.json",
            "T_devicebody_cam": self.T_body_cam.tolist(),
        }


@dataclass(frozen=True)
class RigGap:
    """A rig frame set that did not see the device body or the head: no pose across it."""

    time_s: float


def rig_sample(time_s: float, device: BodyPose | None, head: BodyPose | None) -> RigSample | RigGap:
    """The rig's ``T_devicebody_head`` at a frame set, a gap unless it saw both."""
    if device is None or head is None:
        return RigGap(time_s)
    T, cov = relative_pose(device, head)
    return RigSample(time_s, T, cov)


def rig_sample_at(
    samples: Sequence[RigSample | RigGap], t_s: float, max_gap_s: float
) -> RigSample | None:
    """``T_devicebody_head`` at ``t_s`` between the two rig frame sets around it (position
    linear, rotation geodesic, covariance of the nearer), never extrapolated; None outside
    them, across a gap over ``max_gap_s`` or next to a frame set that lost either body."""
    ij = around([s.time_s for s in samples], t_s, max_gap_s)
    if ij is None:
        return None
    a, b = samples[ij[0]], samples[ij[1]]
    if isinstance(a, RigGap) or isinstance(b, RigGap):
        return None
    if a is b:
        return a
    s = fraction(a.time_s, b.time_s, t_s)
    T = interpolate_T(a.T_body_head, b.T_body_head, s)
    return RigSample(t_s, T, (a if s <= 0.5 else b).cov)


def adjoint(T: np.ndarray) -> np.ndarray:
    """6x6 adjoint of a rigid ``T`` for [w, v] perturbations: ``T Exp(d) = Exp(Ad d) T``."""
    R, t = T[:3, :3], T[:3, 3]
    A = np.zeros((6, 6))
    A[:3, :3] = R
    A[3:, 3:] = R
    A[3:, :3] = skew(t) @ R
    return A


def rig_T_cam_head(sample: RigSample, offset: RigOffset) -> PoseEstimate:
    """``T_cam_head = inv(T_devicebody_cam) @ T_devicebody_head``; the offset's error
    enters on the left, moved to the head frame by the adjoint."""
    T = inv_T(offset.T_body_cam) @ sample.T_body_head
    A = adjoint(inv_T(T))
    return PoseEstimate(T, sample.cov + A @ offset.cov @ A.T)


def fuse(own: PoseEstimate | None, rig: PoseEstimate | None) -> tuple[PoseEstimate | None, str]:
    """The device pose and its source: ``own``, ``rig``, ``fused`` (inverse-covariance,
    see the module doc), or ``none``. Sources that disagree beyond ``AGREE_CHI2`` give
    the device's own view."""
    if own is None or rig is None:
        return (own, "own") if own is not None else (rig, "rig" if rig is not None else "none")
    d = right_log(own.T, rig.T)
    S = own.cov + rig.cov
    try:
        gain = own.cov @ np.linalg.inv(S)
        if float(d @ np.linalg.solve(S, d)) > AGREE_CHI2:
            return own, "own"
    except np.linalg.LinAlgError:
        return own, "own"
    cov = own.cov - gain @ own.cov
    return PoseEstimate(right_perturb(own.T, gain @ d), 0.5 * (cov + cov.T)), "fused"


class OffsetLearner:
    """``T_devicebody_cam`` averaged over the frames where the device saw the head and the
    rig saw both: each pair gives ``T_devicebody_head @ inv(T_cam_head)``. The average is
    robust (iterated Huber weights on each pair's distance to it, scaled by the median
    distance; pairs beyond ``OUTLIER_SIGMAS`` dropped): a frame with a flipped tag pose or
    a badly timed rig pose must not bend it."""

    def __init__(self, kept: int = OFFSET_FRAMES_KEPT) -> None:
        self._pairs: deque[np.ndarray] = deque(maxlen=kept)
        self.estimate: RigOffset | None = None
        self._added = 0

    def __len__(self) -> int:
        return len(self._pairs)

    def add(self, T_body_head: np.ndarray, T_cam_head: np.ndarray) -> RigOffset | None:
        """Take one frame's pair; the current estimate (None below ``MIN_OFFSET_FRAMES``)."""
        self._pairs.append(T_body_head @ inv_T(T_cam_head))
        self._added += 1
        settled = self._added >= 2 * MIN_OFFSET_FRAMES and self.estimate is not None
        if len(self._pairs) < MIN_OFFSET_FRAMES:
            return self.estimate
        if not settled or self._added % REFIT_EVERY == 0:
            start = self.estimate.T_body_cam if settled else None
            self.estimate = robust_mean_pose(np.array(self._pairs), start=start)
        return self.estimate


def robust_mean_pose(Ts: np.ndarray, iters: int = 8, start: np.ndarray | None = None) -> RigOffset:
    """The robust average of rigid poses ``Ts`` (n, 4, 4) (see ``OffsetLearner``), from
    ``start`` (a previous average) or else from the medoid, which outliers cannot drag."""
    n = len(Ts)
    T = _medoid(Ts) if start is None else np.array(start, float)
    keep = np.ones(n, bool)
    for _ in range(iters):
        d = _right_logs(T, Ts)  # (n, 6) [w, v], pose frame
        r = _scaled_distance(d)
        w = np.where(r <= 1.0, 1.0, 1.0 / np.maximum(r, 1e-12))  # Huber at one robust sigma
        keep = r <= OUTLIER_SIGMAS
        w = w * keep
        step = (w[:, None] * d).sum(axis=0) / max(w.sum(), 1e-12)
        T = right_perturb(T, step)
        if np.linalg.norm(step) < 1e-10:
            break
    d = _right_logs(T, Ts)[keep]
    m = len(d)
    cov = d.T @ d / max(m - 1, 1) / min(m, OFFSET_INDEPENDENT_FRAMES)
    # Scale floors on the diagonal: a stream with no spread is not known to 0 mm.
    cov += np.diag([MIN_SPREAD_RAD**2] * 3 + [MIN_SPREAD_M**2] * 3) / OFFSET_INDEPENDENT_FRAMES
    # The camera's position spread, in the body frame (the pose's translation).
    p = Ts[keep][:, :3, 3]
    spread_mm = 1000.0 * float(np.sqrt(np.mean(np.sum((p - T[:3, 3]) ** 2, axis=1))))
    spread_deg = float(np.degrees(np.sqrt(np.mean(np.sum(d[:, :3] ** 2, axis=1)))))
    T[:3, :3] = so3_exp(so3_log(T[:3, :3]))  # exactly a rotation after the steps
    return RigOffset(T, cov, m, spread_mm, spread_deg, int(n - m))


def _right_logs(T: np.ndarray, Ts: np.ndarray) -> np.ndarray:
    """``right_log(T, Ts[i])`` of every pose at once, (n, 6)."""
    D = inv_T(T)[None] @ Ts
    return np.concatenate([Rotation.from_matrix(D[:, :3, :3]).as_rotvec(), D[:, :3, 3]], axis=1)


def _scaled_distance(d: np.ndarray) -> np.ndarray:
    """Each residual's distance in robust sigmas, rotation and translation each scaled by
    their median (1.4826 MAD about zero), the larger of the two."""
    rot = np.linalg.norm(d[:, :3], axis=1)
    tra = np.linalg.norm(d[:, 3:], axis=1)
    s_rot = max(1.4826 * float(np.median(rot)), MIN_SPREAD_RAD)
    s_tra = max(1.4826 * float(np.median(tra)), MIN_SPREAD_M)
    return np.maximum(rot / s_rot, tra / s_tra)


def _medoid(Ts: np.ndarray) -> np.ndarray:
    """The pose with the smallest median distance to the others: a start outliers cannot
    drag (positions in metres, rotations in radians at 0.1 m lever)."""
    p = Ts[:, :3, 3]
    dp = np.linalg.norm(p[:, None] - p[None], axis=2)
    R = Ts[:, :3, :3]
    cos = np.clip((np.einsum("aij,bij->ab", R, R) - 1.0) / 2.0, -1.0, 1.0)
    score = np.median(dp + 0.1 * np.arccos(cos), axis=1)
    return Ts[int(np.argmin(score))].copy()
