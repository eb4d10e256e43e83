"""Views of free-running cameras brought to one instant by each body's own recent motion.

Webcams are not synchronized: the images of one frame set are up to a frame period apart
(and a rolling shutter exposes each row later than the one above), so while the coil moves
at 50-100 mm/s the views a joint fit treats as simultaneous disagree by a millimetre or
more. A view taken ``dt`` after the frame set's time saw the body at
``T(t + dt) = T(t) @ Exp(xi * dt)``, xi its twist in its own frame (``body_pose``'s right
perturbation, per second). Seen from the fit at time t, that view's tag sat at
``Exp(xi * dt) @ T_body_tag`` in the body: ``placements`` gives the fit those placements,
and the fit itself is unchanged.

The twist comes from the body's own fused poses through a constant-velocity Kalman filter
(``BodyMotion``). A body with no history yet (the first frame, or just found again) is
fitted exactly as before: no velocity is guessed.
"""

from __future__ import annotations

import numpy as np

from navapp.config import CameraModel, TagSpec
from navapp.geometry import make_T, so3_exp, tag_corners_tag, transform_points
from navapp.tracking.body_pose import BodyPose, Placement, right_log
from navapp.tracking.filter import CHI2_6DOF_99, CHI2_6DOF_999
from navapp.tracking.tag_pose import TagView

# The motion model's white-noise acceleration (spectral density as m/s^2 and rad/s^2 over
# a second). A hand starts and stops a coil move at up to ~0.7 m/s^2; smaller values
# smooth a single view's noisy depth more and follow a start more slowly. Chosen on the
# ``unsync`` simulation: 0.1-3 m/s^2 gave a +20 mm point in motion of 0.14-0.15 mm median
# (seed 1, 100 frames); a constant-acceleration model was worse on the rendered images.
ACCEL_M_S2 = 0.3
ACCEL_RAD_S2 = 3.0
# The twist of a body just found: nothing known, up to ~1 m/s and ~3 rad/s.
INITIAL_TWIST_SIGMA = np.array([3.0] * 3 + [1.0] * 3)
# A gap this long in a body's poses (lost, or frame sets dropped) forgets its motion; a
# shorter one (a coil lost for a few frames mid-move) keeps it (on ``unsync``, 0.2 s
# against 0.3 s: a +20 mm point p95 in motion of 6.7 against 2.0 mm).
MAX_GAP_S = 0.3
# Views further than this from the frame set's time are not propagated (a clock mistake,
# or a camera stalled and caught up): they are fitted as they are.
MAX_PROPAGATION_S = 0.1


class BodyMotion:
    """One body's pose and twist, filtered with a constant-velocity model (a Kalman filter
    on the right perturbation, the twist in the body's own frame).

    Why a filter and not a line through the last poses: a coil seen by one camera has its
    depth measured a few times worse than its lateral position, and differences of such
    poses give a velocity that swings by 100 mm/s along the depth. The filter weighs each
    direction by its covariance, so well-seen directions follow the motion within a frame
    or two while poorly seen ones lean on the motion model.

    Each pose is fed in at the mean time of the views it was fitted from (the fit moved
    to that time by the twist it was propagated with): there it depends on the views and
    hardly on the twist, which would otherwise feed back into the next twist (a coil seen
    by one camera would follow its own velocity error)."""

    def __init__(self, accel_m_s2: float = ACCEL_M_S2, accel_rad_s2: float = ACCEL_RAD_S2):
        self.q = np.array([accel_rad_s2**2] * 3 + [accel_m_s2**2] * 3)
        self.reset()

    def reset(self) -> None:
        self._t_s: float | None = None
        self._T = np.eye(4)
        self._x = np.zeros(6)  # the twist, body frame
        self._P = np.zeros((12, 12))
        # The part of the estimate's covariance that comes from the poses' noise alone
        # (no process noise): what a still body's filtered twist scatters by.
        self._N = np.zeros((12, 12))

    def _predict(self, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """State ``dt`` ahead: pose, twist, covariance (white-noise acceleration)."""
        T = self._T @ _moved(self._x, dt)
        F = np.eye(12)
        F[:6, 6:] = dt * np.eye(6)
        Q = np.zeros((12, 12))
        Q[:6, :6] = np.diag(self.q * dt**3 / 3)
        Q[:6, 6:] = Q[6:, :6] = np.diag(self.q * dt**2 / 2)
        Q[6:, 6:] = np.diag(self.q * dt)
        self._F = F
        return T, self._x.copy(), F @ self._P @ F.T + Q

    def add(
        self,
        t_s: float,
        pose: BodyPose | None,
        mean_offset_s: float = 0.0,
        twist: np.ndarray | None = None,
    ) -> None:
        """The body's fused pose at ``t_s``, fitted from views taken ``mean_offset_s``
        after it on average, propagated by ``twist`` (None: not propagated, so the fit
        is already of about that time). None (not tracked) keeps the motion: a coil lost
        for a few frames mid-move is found again still moving so (``MAX_GAP_S``)."""
        if pose is None or not np.all(np.isfinite(pose.cov)):
            return
        t_views = t_s + mean_offset_s
        T_meas = pose.T_world_body
        if twist is not None and mean_offset_s:
            T_meas = T_meas @ _moved(twist, mean_offset_s)
        R = 0.5 * (pose.cov + pose.cov.T) + np.eye(6) * 1e-14
        dt = None if self._t_s is None else t_views - self._t_s
        if dt is None or not 0.0 < dt <= MAX_GAP_S:
            self._start(t_views, T_meas, R)
            return
        T, x, P = self._predict(dt)
        z = right_log(T, T_meas)
        S = P[:6, :6] + R
        try:
            S_inv = np.linalg.inv(S)
        except np.linalg.LinAlgError:
            self._start(t_views, T_meas, R)
            return
        # beyond 99.9 %: not the motion filtered so far (an IPPE flip, a jolt): anew
        if float(z @ S_inv @ z) > CHI2_6DOF_999:
            self._start(t_views, T_meas, R)
            return
        K = P[:, :6] @ S_inv
        dx = K @ z
        self._T = T @ make_T(so3_exp(dx[:3]), dx[3:6])
        self._x = x + dx[6:]
        self._P = P - K @ P[:6, :]
        self._P = 0.5 * (self._P + self._P.T)
        A = np.eye(12)
        A[:, :6] -= K
        self._N = A @ self._F @ self._N @ self._F.T @ A.T + K @ R @ K.T
        self._t_s = t_views

    def _start(self, t_s: float, T: np.ndarray, R: np.ndarray) -> None:
        self.reset()
        self._t_s, self._T = t_s, T
        self._P[:6, :6] = self._N[:6, :6] = R
        self._P[6:, 6:] = np.diag(INITIAL_TWIST_SIGMA**2)

    def twist_prior(self, t_s: float) -> tuple[np.ndarray, np.ndarray] | None:
        """The filter's twist predicted to ``t_s`` and its 6x6 covariance, or None (nothing
        known, or older than ``MAX_GAP_S``): the prior of ``tracking.window``'s fit."""
        if self._t_s is None or t_s - self._t_s > MAX_GAP_S:
            return None
        dt = max(t_s - self._t_s, 0.0)
        P_xx = self._P[6:, 6:] + np.diag(self.q * dt)
        return self._x.copy(), 0.5 * (P_xx + P_xx.T)

    def twist_at(self, t_s: float) -> np.ndarray | None:
        """Body-frame twist [w (rad/s), v (m/s)] at ``t_s`` (constant velocity), or None:
        nothing known yet, or no more than a still body's filtered noise would show (99 %
        against the noise-only covariance): a still body is not moved by its noise, while
        a head swaying at 10 mm/s (0.3 mm between free-running cameras) is followed."""
        if self._t_s is None or t_s - self._t_s > MAX_GAP_S:
            return None
        N = self._N[6:, 6:] + np.eye(6) * 1e-18
        try:
            chi2 = float(self._x @ np.linalg.solve(N, self._x))
        except np.linalg.LinAlgError:
            return None
        return self._x.copy() if chi2 > CHI2_6DOF_99 else None


def view_offsets_s(
    views: list[TagView],
    cameras: dict[str, CameraModel],
    timestamp_s: float,
    capture_times_s: dict[str, float] | None,
) -> np.ndarray:
    """When each corner of each view was seen, relative to the frame set's time (s),
    (n_views, 4). A camera's capture time is that of its first image row; under a rolling
    shutter a corner was seen when its row was exposed (a tag spans ~2 ms of rows, in
    which a turning coil moves its corners by a pixel or more)."""
    times = capture_times_s or {}
    out = np.zeros((len(views), 4))
    for i, v in enumerate(views):
        cam = cameras[v.camera]
        out[i] = times.get(v.camera, timestamp_s) - timestamp_s
        if cam.row_time_s:
            out[i] += cam.row_time_s * v.corners_px[:, 1]
    return out


def _moved(twist: np.ndarray, dt: float) -> np.ndarray:
    """``Exp(xi * dt)``: how the body moved in ``dt`` seconds, in its own frame."""
    return make_T(so3_exp(twist[:3] * dt), twist[3:] * dt)


def placements(
    tags: list[TagSpec], offsets_s: np.ndarray, twist: np.ndarray | None
) -> list[Placement] | None:
    """Each view's tag at the frame set's time (``Exp(xi dt) @ T_body_tag``, per corner
    at the corner's own time), or None when nothing moves them: the fit is then exactly
    the synchronized one. A view further than ``MAX_PROPAGATION_S`` away stays put."""
    if twist is None or not np.any(offsets_s):
        return None
    out = []
    for tag, dts in zip(tags, offsets_s, strict=True):
        corners_tag = tag_corners_tag(tag.size_m)
        if np.max(np.abs(dts)) > MAX_PROPAGATION_S:
            corners = transform_points(tag.T_body_tag, corners_tag)
            out.append(Placement(tag.T_body_tag, corners))
            continue
        corners = np.array(
            [
                transform_points(_moved(twist, dt) @ tag.T_body_tag, c[None])[0]
                for c, dt in zip(corners_tag, dts, strict=True)
            ]
        )
        out.append(Placement(_moved(twist, float(np.mean(dts))) @ tag.T_body_tag, corners))
    return out
