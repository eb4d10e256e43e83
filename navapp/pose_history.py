"""The coil pose at any instant of the last seconds: a pulse is logged with the pose at the
trigger's own time, not at the frame that happens to be newest when the trigger arrives.

A stimulator fires between camera frames, and its trigger reaches navapp some
milliseconds later, by which time the coil may have moved. So the tracked poses are kept
with their capture times, and the pose at the trigger's time is interpolated between the
two frames around it: translation linearly, rotation along the geodesic (SLERP), the
covariance that of the nearer frame. Nothing is extrapolated: a time outside the history,
between frames too far apart, or next to a frame where the coil was not tracked, has no
pose, and the pulse is logged without one.
"""

from __future__ import annotations

import bisect
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from navapp.geometry import make_T, so3_exp, so3_log

# A trigger lies between two frames at most this far apart (s): a few frame sets that
# tracking skipped (30 fps webcams, a loaded machine) still bracket it, a lost coil not.
MAX_GAP_S = 0.25
HISTORY_S = 3.0  # how long poses are kept: longer than any trigger's delivery latency


@dataclass(frozen=True, eq=False)
class PoseSample:
    """One frame's coil in the head (metres), at its capture time on the session clock."""

    time_s: float
    T_head_coil: np.ndarray | None  # 4x4; None: the coil was not tracked in the head
    cov_head_coil: np.ndarray | None  # 6x6 over [w (rad), v (m)], or None
    on_target: bool | None = None  # the frame's on-target state (None: no active target)


def interpolate_pose(a: PoseSample, b: PoseSample, t_s: float) -> PoseSample:
    """The pose at ``t_s`` between two tracked frames ``a`` (earlier) and ``b``: position
    linear, rotation SLERP (``R_a exp(s log(R_a^T R_b))``), covariance and on-target state
    of the nearer frame. ``t_s`` is clamped to ``[a.time_s, b.time_s]``."""
    if a.T_head_coil is None or b.T_head_coil is None:
        raise ValueError("interpolate_pose: both frames need a coil pose")
    s = fraction(a.time_s, b.time_s, t_s)
    near = a if s <= 0.5 else b
    T = interpolate_T(a.T_head_coil, b.T_head_coil, s)
    return PoseSample(a.time_s + s * (b.time_s - a.time_s), T, near.cov_head_coil, near.on_target)


def fraction(a_s: float, b_s: float, t_s: float) -> float:
    """Where ``t_s`` lies between ``a_s`` and ``b_s``, clamped to 0..1."""
    span = b_s - a_s
    return 0.0 if span <= 0 else float(np.clip((t_s - a_s) / span, 0.0, 1.0))


def interpolate_T(T_a: np.ndarray, T_b: np.ndarray, s: float) -> np.ndarray:
    """A rigid pose ``s`` (0..1) of the way from ``T_a`` to ``T_b``: position linear,
    rotation along the geodesic (``R_a exp(s log(R_a^T R_b))``)."""
    Ta, Tb = np.asarray(T_a, float), np.asarray(T_b, float)
    R = Ta[:3, :3] @ so3_exp(s * so3_log(Ta[:3, :3].T @ Tb[:3, :3]))
    return make_T(R, (1.0 - s) * Ta[:3, 3] + s * Tb[:3, 3])


def around(times: Sequence[float], t_s: float, max_gap_s: float) -> tuple[int, int] | None:
    """Indices of the two samples (time order) around ``t_s``, ``(i, i)`` for one at exactly
    ``t_s``, or None: outside the samples or between two more than ``max_gap_s`` apart."""
    i = bisect.bisect_left(times, t_s)
    if i < len(times) and times[i] == t_s:
        return i, i
    if i == 0 or i == len(times) or times[i] - times[i - 1] > max_gap_s:
        return None
    return i - 1, i


def pose_at(
    samples: Sequence[PoseSample], t_s: float, max_gap_s: float = MAX_GAP_S
) -> PoseSample | None:
    """The coil pose at ``t_s`` from frames in time order, or None: ``t_s`` before the
    first or after the last frame, the two frames around it more than ``max_gap_s`` apart,
    or either without a coil pose. A frame at exactly ``t_s`` is its own answer."""
    ij = around([x.time_s for x in samples], t_s, max_gap_s)
    if ij is None:
        return None
    a, b = samples[ij[0]], samples[ij[1]]
    if a.T_head_coil is None or b.T_head_coil is None:
        return None
    return a if a is b else interpolate_pose(a, b, t_s)


class PoseHistory:
    """The poses of the last ``span_s`` seconds of frames, in capture order (one thread:
    the app adds and asks on its loop). ``lookup`` answers ``at``: ``pose_at`` for the
    coil's ``PoseSample``s; any samples with a ``time_s`` and their own lookup work alike
    (the devices' rig poses, ``navapp/device_pose.py``)."""

    def __init__(
        self,
        span_s: float = HISTORY_S,
        max_gap_s: float = MAX_GAP_S,
        lookup: Callable[[Sequence[Any], float, float], Any] = pose_at,
    ) -> None:
        self.span_s = span_s
        self.max_gap_s = max_gap_s
        self.lookup = lookup
        self._samples: deque[Any] = deque()

    def add(self, sample: Any) -> None:
        """Append a frame's pose; a frame older than the newest (a restarted source) starts
        the history again, so the times stay in order."""
        if self._samples and sample.time_s < self._samples[-1].time_s:
            self._samples.clear()
        self._samples.append(sample)
        while self._samples[0].time_s < sample.time_s - self.span_s:
            self._samples.popleft()

    @property
    def latest_s(self) -> float | None:
        """Capture time of the newest frame, or None before the first."""
        return self._samples[-1].time_s if self._samples else None

    def at(self, t_s: float) -> Any:
        """``lookup`` (by default ``pose_at``) over the kept frames."""
        return self.lookup(list(self._samples), t_s, self.max_gap_s)
