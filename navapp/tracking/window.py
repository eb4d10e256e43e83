"""A moving body's pose at the frame set's time and its twist, fitted together from the
corners of its last few frame sets, each corner at its own capture time.

Why: propagating views by a twist filtered from the body's own fused poses
(``tracking.motion``) lags a start and knows nothing of a body just found again mid-move,
which then sits 1-2 mm off for several frames, and a view the unpropagated fit cannot
reconcile with the others is rejected as an outlier. Free-running cameras see the body
at different instants, so the images themselves measure its motion: two views a few
milliseconds apart within one frame set, or the corners of the previous frame sets.

Model (continuous time, constant twist over the window): ``T(t) = T_ref @ Exp(xi (t -
t_ref))``, ``Exp`` as in ``tracking.motion``, xi the body-frame twist [w (rad/s), v
(m/s)]. A corner seen at ``t_k`` (its camera's capture time plus its row's) projects
``T_cam_world @ T(t_k) @ p_k``. The 12 unknowns are fitted to every corner of the last
``WINDOW_FRAME_SETS`` frame sets (none older than ``WINDOW_MAX_AGE_S``) by Levenberg-
Marquardt with ``body_pose``'s Huber loss and corner weights, with the body's filtered
twist (``BodyMotion.twist_prior``) as a Gaussian prior on xi: it holds the directions
the images leave open and hardly weighs on the rest (on ``unsync``, scaling its
covariance by 1 to 1e6 changed no figure in the third decimal). The
covariance comes from the Jacobian. A body whose fitted twist is within its own noise
(99 %) is still: its per-frame fit stands, untouched.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, replace

import numpy as np

from navapp.config import BodySpec, CameraModel
from navapp.geometry import project_cam_points_with_jacobian, so3_exp_batch
from navapp.tracking.body_pose import (
    CORNER_SIGMA_PX,
    HUBER_PX,
    OUTLIER_FACTOR,
    OUTLIER_MIN_PX,
    BodyPose,
    CornerProblem,
    corner_problem,
    huber_weights,
    levenberg_marquardt,
    point_jacobian,
    right_perturb,
    robust_cost,
)
from navapp.tracking.filter import CHI2_6DOF_99
from navapp.tracking.tag_pose import TagView

# Frame sets in a window (the current one included). Two give a body found again its
# velocity from its second frame set; three fit a coil turning at 2 rad/s and slowing
# down worse than its corner noise (0.7-1.1 px RMS against 0.1-0.2): on ``unsync``
# (seed 1) a +20 mm point in motion of 0.135 / 0.360 mm (median / p95) against 0.071 /
# 0.209 mm with two.
WINDOW_FRAME_SETS = 2
# Frame sets older than this (s) are left out: over a longer gap the motion has changed.
WINDOW_MAX_AGE_S = 0.12
# How fast a hand may move a body (rad/s, m/s, 1 sigma): the prior of a body whose
# filter knows nothing (just found), so that a twist the images cannot tell (one view at
# one instant) stays within it rather than anywhere.
HAND_TWIST_SIGMA = np.array([1.0, 1.0, 1.0, 0.1, 0.1, 0.1])
# From the per-frame fit and the filter's twist it converges fast: on unsync 2 iterations
# gave the same figures as 6.
LM_ITERATIONS = 3


@dataclass(frozen=True)
class FrameCorners:
    """One frame set's corners of one body: its views' fit problem (rig placements) and
    the absolute time (s) each corner was seen."""

    problem: CornerProblem
    t_s: np.ndarray  # (n,)


@dataclass(frozen=True)
class WindowFit:
    """The window's estimate at the reference time: pose, twist and 12x12 covariance
    ([pose right perturbation, twist]), and which views it kept."""

    T_world_body: np.ndarray
    twist: np.ndarray
    cov: np.ndarray
    keep: list[np.ndarray]  # per frame set of the window, the kept view indices
    residual_px: float  # RMS over the current frame set's kept corners

    @property
    def motion_unknown(self) -> bool:
        """Did the images leave the twist about as open as the hand prior had it?"""
        return bool(np.any(np.sqrt(np.diag(self.cov[6:, 6:])) > 0.5 * HAND_TWIST_SIGMA))

    @property
    def moving(self) -> bool:
        """Is the twist more than its own noise (99 %)?"""
        try:
            chi2 = float(self.twist @ np.linalg.solve(self.cov[6:, 6:], self.twist))
        except np.linalg.LinAlgError:
            return False
        return chi2 > CHI2_6DOF_99


@dataclass(frozen=True)
class _Stacked:
    """All frame sets' corners as one problem, per corner: body point, pixel, camera
    pose, intrinsics, time from the reference time, and which frame set and view."""

    p: np.ndarray  # (n, 3) body frame
    px: np.ndarray  # (n, 2)
    R_cw: np.ndarray  # (n, 3, 3)
    t_cw: np.ndarray  # (n, 3)
    intr: tuple[np.ndarray, ...]
    wr: np.ndarray  # (2n,) residual weights
    dt: np.ndarray  # (n,) s
    frame_of: np.ndarray  # (n,)
    view_of: np.ndarray  # (n,)


def _stack(frames: list[FrameCorners], t_ref_s: float) -> _Stacked:
    probs = [f.problem for f in frames]
    return _Stacked(
        np.concatenate([p.pts_body for p in probs]),
        np.concatenate([p.px for p in probs]),
        np.concatenate([p.R_cw for p in probs]),
        np.concatenate([p.t_cw for p in probs]),
        tuple(np.concatenate([p.intr[k] for p in probs]) for k in range(5)),
        np.concatenate([p.wr for p in probs]),
        np.concatenate([f.t_s for f in frames]) - t_ref_s,
        np.concatenate([np.full(len(p.px), i) for i, p in enumerate(probs)]),
        np.concatenate([p.view_of_point for p in probs]),
    )


def _residuals(st: _Stacked, T: np.ndarray, twist: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Residuals (2n,) and their Jacobian (2n, 12) in [pose perturbation, twist]."""
    p, R_cw, dt = st.p, st.R_cw, st.dt
    R_dt = so3_exp_batch(twist[:3] * dt[:, None])
    q = np.einsum("nij,nj->ni", R_dt, p) + twist[3:] * dt[:, None]  # in the body at t_ref
    p_cam = np.einsum("nij,nj->ni", R_cw, q @ T[:3, :3].T + T[:3, 3]) + st.t_cw
    uv, J_pc = project_cam_points_with_jacobian(*st.intr, p_cam)
    r = (uv - st.px).ravel()
    R_cb = R_cw @ T[:3, :3]
    J_pose = J_pc @ point_jacobian(R_cb, q)
    # xi + d: q gains R_dt (d_w dt x p) + d_v dt (the right Jacobian of Exp taken as 1:
    # |w dt| stays under ~0.3 rad, so only the step's length is a few % off, not the fit).
    d_rot = point_jacobian(R_cb @ R_dt, p)[:, :, :3] * dt[:, None, None]
    J_twist = J_pc @ np.concatenate([d_rot, R_cb * dt[:, None, None]], axis=2)
    return r, np.concatenate([J_pose, J_twist], axis=2).reshape(-1, 12)


def _solve(
    stacked: _Stacked,
    T0: np.ndarray,
    twist0: np.ndarray,
    prior: tuple[np.ndarray, np.ndarray],
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Levenberg-Marquardt on the robust cost plus the twist prior: pose, twist, the
    normal matrix and the final residuals."""
    wr = stacked.wr
    x_prior, P = prior
    H_prior = np.zeros((12, 12))
    H_prior[6:, 6:] = CORNER_SIGMA_PX**2 * np.linalg.inv(P)

    def evaluate(x: tuple[np.ndarray, np.ndarray]) -> tuple[np.ndarray, np.ndarray, float]:
        r, J = _residuals(stacked, *x)
        d = x[1] - x_prior
        return r, J, robust_cost(r, HUBER_PX, wr) + 0.5 * float(d @ H_prior[6:, 6:] @ d)

    def normal(x, r: np.ndarray, J: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        w = huber_weights(r, HUBER_PX, wr)
        g = J.T @ (w * r)
        g[6:] += H_prior[6:, 6:] @ (x[1] - x_prior)
        return J.T @ (w[:, None] * J) + H_prior, g

    def perturb(x, step: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return right_perturb(x[0], step[:6]), x[1] + step[6:]

    # 0.1 um, 0.1 urad (per s): far below the corner noise
    (T, twist), r, J = levenberg_marquardt(
        evaluate, normal, perturb, (T0, twist0.copy()), LM_ITERATIONS, 1e-7
    )
    H, _ = normal((T, twist), r, J)
    return T, twist, H, r


def _view_rms(stacked: _Stacked, r: np.ndarray) -> dict[tuple[int, int], float]:
    """RMS pixel error of each (frame set, view)."""
    frame_of, view_of = stacked.frame_of, stacked.view_of
    e2 = r[0::2] ** 2 + r[1::2] ** 2
    out = {}
    for key in set(zip(frame_of.tolist(), view_of.tolist(), strict=True)):
        sel = (frame_of == key[0]) & (view_of == key[1])
        out[key] = float(np.sqrt(np.mean(e2[sel])))
    return out


def _subset(frames: list[FrameCorners], keep: set[tuple[int, int]], body, cameras):
    """Per frame set with a view in ``keep`` ((frame, view) pairs): its index, the kept
    views' indices and its corners with only those."""
    out = []
    for i, f in enumerate(frames):
        views = np.array([k for k in range(len(f.problem.views)) if (i, k) in keep], int)
        if len(views):
            out.append((i, views.tolist(), _kept(f, views, body, cameras)))
    return out


def fit_window(
    body: BodySpec,
    frames: list[FrameCorners],
    cameras: dict[str, CameraModel],
    t_ref_s: float,
    T0: np.ndarray,
    prior: tuple[np.ndarray, np.ndarray],
) -> WindowFit | None:
    """The window's fit; ``frames``' last entry is the current frame set. A view that the
    fit explains worse than ``body_pose``'s outlier limit is dropped and the fit redone
    once. None when the current frame set keeps no view."""
    stacked = _stack(frames, t_ref_s)
    T, twist, H, r = _solve(stacked, T0, prior[0], prior)
    rms = _view_rms(stacked, r)
    limit = max(OUTLIER_MIN_PX, OUTLIER_FACTOR * float(np.median(list(rms.values()))))
    keep = {k for k, e in rms.items() if e <= limit}
    if len(keep) < len(rms):
        sub = _subset(frames, keep, body, cameras)
        if not sub or sub[-1][0] != len(frames) - 1:
            return None
        frames = [f for _, _, f in sub]
        stacked = _stack(frames, t_ref_s)
        T, twist, H, r = _solve(stacked, T, twist, prior)
        kept = {i: views for i, views, _ in sub}
    else:
        kept = {i: list(range(len(f.problem.views))) for i, f in enumerate(frames)}
    n = len(r)
    dof = max(n - 12, 1)
    factor = max(float(np.sum(stacked.wr * r * r)) / (CORNER_SIGMA_PX**2 * dof), 1.0)
    try:
        cov = CORNER_SIGMA_PX**2 * factor * np.linalg.inv(H)
    except np.linalg.LinAlgError:
        return None
    current = np.repeat(stacked.frame_of == len(frames) - 1, 2)
    rc = r[current]
    residual = float(np.sqrt(np.mean(rc[0::2] ** 2 + rc[1::2] ** 2)))
    keep_lists = [np.array(kept.get(i, []), int) for i in range(len(frames))]
    return WindowFit(T, twist, 0.5 * (cov + cov.T), keep_lists, residual)


class BodyWindow:
    """One body's last frame sets of corners, and the window fit over them."""

    def __init__(self, frame_sets: int = WINDOW_FRAME_SETS, max_age_s: float = WINDOW_MAX_AGE_S):
        self.max_age_s = max_age_s
        self._past: deque[FrameCorners] = deque(maxlen=frame_sets - 1)

    def reset(self) -> None:
        self._past.clear()

    def update(
        self,
        body: BodySpec,
        views: list[TagView],
        cameras: dict[str, CameraModel],
        t_ref_s: float,
        offsets_s: np.ndarray,
        pose: BodyPose | None,
        prior: tuple[np.ndarray, np.ndarray] | None,
    ) -> tuple[BodyPose | None, np.ndarray | None]:
        """The body's pose at ``t_ref_s`` from this frame set's ``views`` (corner times
        ``t_ref_s + offsets_s``) and the window's past ones, started from ``pose`` (the
        per-frame fit, returned as it is for a still body), and the twist (None: still)."""
        while self._past and t_ref_s - float(self._past[0].t_s.min()) > self.max_age_s:
            self._past.popleft()
        if pose is None:
            return None, None
        posed = [i for i, v in enumerate(views) if cameras[v.camera].T_world_cam is not None]
        views = [views[i] for i in posed]
        now = FrameCorners(
            corner_problem(body, views, cameras), t_ref_s + offsets_s[posed].reshape(-1)
        )
        frames = [*self._past, now]
        if prior is None:
            prior = (np.zeros(6), np.diag(HAND_TWIST_SIGMA**2))
        fit = fit_window(body, frames, cameras, t_ref_s, pose.T_world_body, prior)
        if fit is None:
            self._past.append(now)
            return pose, None
        used = [views[k] for k in fit.keep[-1]]
        self._past.append(_kept(now, fit.keep[-1], body, cameras))
        if not fit.moving:
            if fit.motion_unknown:  # seen dt after t_ref, moving at an unknown twist
                dt = float(np.mean(offsets_s[posed]))
                pose = replace(pose, cov=pose.cov + dt**2 * fit.cov[6:, 6:])
            return pose, None
        kept = set(fit.keep[-1].tolist())
        rejected = tuple(
            (v.camera, v.tag_id, "inconsistent with the body's motion over the window")
            for k, v in enumerate(views)
            if k not in kept
        )
        moved = replace(
            pose,
            T_world_body=fit.T_world_body,
            cov=fit.cov[:6, :6],
            residual_px=fit.residual_px,
            cameras=tuple(sorted({v.camera for v in used})),
            tags=tuple(sorted({v.tag_id for v in used})),
            n_views=len(used),
            rejected=rejected,
        )
        return moved, fit.twist


def _kept(fc: FrameCorners, keep: np.ndarray, body, cameras) -> FrameCorners:
    """``fc`` with only the views ``keep``."""
    if len(keep) == len(fc.problem.views):
        return fc
    views = [fc.problem.views[k] for k in keep]
    t = np.concatenate([fc.t_s[fc.problem.view_of_point == k] for k in keep])
    return FrameCorners(corner_problem(body, views, cameras), t)
