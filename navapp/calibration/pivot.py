"""Pivot calibration of a tracked pointer, and digitizing points with a tool.

Why: a stylus carries its tag far from its tip; pivoting the tip in a divot while the
tag is tracked gives the tip in the pointer's frame (``tip_pointer``) and the divot in the
tracker's frame (``pivot_tracker``) by linear least squares:
``R_i @ tip_pointer + t_i = pivot_tracker`` for every pose ``T_tracker_pointer_i``.
The RMS of the residuals is the calibration quality (good pointers: below 0.5 mm).
Rotation about a single axis leaves the tip along that axis unobservable, so the poses
must tilt the pointer in two directions.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import NamedTuple

import numpy as np

from navapp.errors import UserError
from navapp.geometry import average_rotations, so3_log, transform_points


class PivotError(UserError):
    """Pivot poses that cannot determine the tip (too few, too little rotation)."""


class PivotResult(NamedTuple):
    """``tip_pointer`` (3,) m in the pointer frame, ``pivot_tracker`` (3,) m, ``rms_mm``."""

    tip_pointer: np.ndarray
    pivot_tracker: np.ndarray
    rms_mm: float


def pivot_calibration(
    T_tracker_pointer: Sequence[np.ndarray] | np.ndarray,
    *,
    min_poses: int = 8,
    min_tilt_deg: float = 10.0,
) -> PivotResult:
    """Tip offset and pivot point from poses of a pointer pivoting about its tip.

    ``min_tilt_deg``: the poses' rotations about the mean must spread at least this much
    (standard deviation) about two axes, or the problem is ill-posed.
    """
    T = np.asarray(T_tracker_pointer, dtype=float)
    if T.ndim != 3 or T.shape[1:] != (4, 4):
        raise PivotError(f"pivot: expected a list of 4x4 poses, got shape {T.shape}")
    if len(T) < min_poses:
        raise PivotError(f"pivot: need at least {min_poses} poses, got {len(T)}")
    if not np.all(np.isfinite(T)):
        raise PivotError("pivot: non-finite poses")
    R = T[:, :3, :3]
    t = T[:, :3, 3]
    R_mean = average_rotations(R)
    w = np.array([so3_log(R_mean.T @ Ri) for Ri in R])
    spread = np.sqrt(np.sort(np.linalg.eigvalsh(np.cov(w.T)))[::-1])
    if np.degrees(spread[1]) < min_tilt_deg:
        raise PivotError(
            f"pivot: too little rotation (spread {np.degrees(spread[0]):.1f} and "
            f"{np.degrees(spread[1]):.1f} deg; need {min_tilt_deg:.0f} deg about two axes)"
        )
    A = np.concatenate([R, -np.broadcast_to(np.eye(3), R.shape)], axis=2).reshape(-1, 6)
    x, *_ = np.linalg.lstsq(A, -t.reshape(-1), rcond=None)
    tip, pivot = x[:3], x[3:]
    res = np.einsum("nij,j->ni", R, tip) + t - pivot
    rms = float(np.sqrt(np.mean(np.sum(res**2, axis=1)))) * 1000.0
    return PivotResult(tip, pivot, rms)


def digitize_point(T_head_tool: np.ndarray, tip_tool: np.ndarray | None = None) -> np.ndarray:
    """The tool's tip in the head frame; ``tip_tool=None`` uses the tool's origin, so the
    coil's centre (origin of the coil frame) digitizes a point where it touches the scalp."""
    tip = np.zeros(3) if tip_tool is None else np.asarray(tip_tool, dtype=float)
    return transform_points(np.asarray(T_head_tool, dtype=float), tip)
