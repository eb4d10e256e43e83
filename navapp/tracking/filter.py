"""Temporal filtering of a relative pose (the coil in the head) without lag in motion.

A coil held on a target is still relative to the head for seconds at a time;
while it moves, any low-pass filter would make it lag. ``StillnessFilter``
therefore averages only what is statistically consistent with standing still
and passes motion through untouched:

- every new measurement is compared (Mahalanobis, with its own covariance plus
  that of the running estimate) with the running still estimate; so is the
  mean of the last few measurements, which catches slow drifts that single
  frames hide in their noise;
- consistent: it joins an information-weighted fit of the measurements since
  stillness began (at most ``window`` frames): a constant, or a constant plus
  a velocity when the velocity is significant, so a slow creep is followed
  without the lag a plain average would build up;
- inconsistent: the fit restarts from this measurement, which is output as it is.

Covariances use the right perturbation of ``body_pose`` ([w (rad), v (m)]).
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from navapp.tracking.body_pose import right_log, right_perturb

# chi-square quantiles for 6 degrees of freedom (99.9 %, 99 %): a pose or twist beyond
# them against its covariance is not noise (the filters here, motion.py, window.py)
CHI2_6DOF_999 = 22.46
CHI2_6DOF_99 = 16.81


@dataclass(frozen=True)
class FilteredPose:
    T: np.ndarray  # (4, 4) filtered pose
    cov: np.ndarray  # (6, 6) its covariance
    frames_averaged: int  # 1 = the raw measurement


class StillnessFilter:
    def __init__(self, window: int = 45, recent: int = 6, gate: float = CHI2_6DOF_999):
        self.window = window
        self.recent = recent
        self.gate = gate
        self.reset()

    def reset(self) -> None:
        self._anchor: np.ndarray | None = None  # pose the tangent vectors are taken at
        self._meas: deque[tuple[float, np.ndarray, np.ndarray]] = deque()  # (t, delta, info)

    def _estimate(self, t_now: float) -> tuple[np.ndarray, np.ndarray]:
        """Fitted tangent vector at ``t_now`` and its covariance."""
        info = sum(i for _, _, i in self._meas)
        vec = sum(i @ d for _, d, i in self._meas)
        cov_c = np.linalg.inv(info)
        mean_c = cov_c @ vec
        if len(self._meas) < 4:
            return mean_c, cov_c
        # Constant + velocity, times relative to now: the fit's constant is the estimate now.
        A = np.zeros((12, 12))
        b = np.zeros(12)
        for t, d, i in self._meas:
            dt = t - t_now
            A[:6, :6] += i
            A[:6, 6:] += dt * i
            A[6:, 6:] += dt * dt * i
            b[:6] += i @ d
            b[6:] += dt * (i @ d)
        A[6:, :6] = A[:6, 6:].T
        try:
            C = np.linalg.inv(A)
        except np.linalg.LinAlgError:
            return mean_c, cov_c
        x = C @ b
        vel, cov_v = x[6:], C[6:, 6:]
        if float(vel @ np.linalg.solve(cov_v, vel)) > CHI2_6DOF_99:
            return x[:6], C[:6, :6]
        return mean_c, cov_c

    def update(self, T: np.ndarray | None, cov: np.ndarray | None, t: float) -> FilteredPose | None:
        """Feed one measurement taken at time ``t`` (s); None: not tracked, ends stillness."""
        if T is None or cov is None or not np.all(np.isfinite(cov)):
            self.reset()
            return None
        cov = 0.5 * (cov + cov.T) + np.eye(6) * 1e-14
        if self._anchor is None:
            return self._restart(T, cov, t)
        mean, mean_cov = self._estimate(t)
        d = right_log(self._anchor, T)
        if self._inconsistent(d - mean, cov + mean_cov) or self._drifting(d, cov, mean, mean_cov):
            return self._restart(T, cov, t)
        self._meas.append((t, d, np.linalg.inv(cov)))
        while len(self._meas) > self.window:
            self._meas.popleft()
        mean, mean_cov = self._estimate(t)
        return FilteredPose(right_perturb(self._anchor, mean), mean_cov, len(self._meas))

    def _inconsistent(self, diff: np.ndarray, cov: np.ndarray) -> bool:
        return float(diff @ np.linalg.solve(cov, diff)) > self.gate

    def _drifting(self, d: np.ndarray, cov: np.ndarray, mean: np.ndarray, mean_cov) -> bool:
        """Is the mean of the most recent measurements (and this one) off the still estimate?"""
        if len(self._meas) < self.recent:
            return False
        recent = [x for _, x, _ in list(self._meas)[-(self.recent - 1) :]] + [d]
        k = len(recent)
        diff = np.mean(recent, axis=0) - mean
        return self._inconsistent(diff, cov / k + mean_cov)

    def _restart(self, T: np.ndarray, cov: np.ndarray, t: float) -> FilteredPose:
        self._anchor = T
        self._meas = deque([(t, np.zeros(6), np.linalg.inv(cov))])
        return FilteredPose(T, cov, 1)
