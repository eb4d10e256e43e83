"""Pose of a rigid body from every corner of every tag in every camera that sees it.

Joint fusion (the default) minimises the reprojection error of all corners at
once with a robust loss, so a camera that sees a tag obliquely contributes what
it measures well (its lateral position) without its poorly measured depth and
rotation pulling the estimate. The paper's method (Hu et al.: per-view poses
combined by inverse-variance weights) is kept as ``fuse_paper`` for comparison.

Perturbation convention for covariances: ``T = T0 @ exp([w, v])`` with
``exp([w, v]) = make_T(so3_exp(w), v)``, i.e. a rotation vector w (rad) and a
translation v (m), both in the BODY frame ("right" perturbation), order [w, v].
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from navapp.config import BodySpec, CameraModel
from navapp.geometry import (
    LENS_COEFFICIENTS,
    average_rotations,
    distort_normalized,
    inv_T,
    make_T,
    pose_sigma_mm_deg,
    project_cam_points_with_jacobian,
    rotation_angle_rad,
    so3_exp,
    so3_log,
    tag_corners_tag,
    transform_points,
)
from navapp.tracking.tag_pose import TagView

HUBER_PX = 1.0  # residuals beyond this (px) get linear, not quadratic, weight
OUTLIER_TRIGGER_PX = 1.0  # a view off by more than this (px RMS) is checked...
OUTLIER_MIN_PX = 2.0  # ...and is inconsistent if, fitted without it, it is off by more...
OUTLIER_FACTOR = 4.0  # ...and this multiple of the median view RMS
CORNER_SIGMA_PX = 0.07  # AprilTag 3 corner noise per coordinate (measured on the sim: 0.05)
AMBIGUOUS_COST_RATIO = 2.5  # raw candidate costs this close are worth refining
AMBIGUOUS_RMS_RATIO = 1.6  # refined branches this close explain the corners equally well,
PLAUSIBLE_RMS_PX = 0.8  # ...as does any branch within this RMS: then the prior decides
BRANCH_DEG = 2.0  # poses further apart than this in rotation are different IPPE branches


@dataclass(frozen=True)
class BodyPose:
    """A fused body pose with its uncertainty and what it was made from."""

    body: str
    T_world_body: np.ndarray  # (4, 4)
    cov: np.ndarray  # (6, 6) right perturbation [w (rad), v (m)] in the body frame
    residual_px: float  # RMS reprojection error over the corners used
    cameras: tuple[str, ...]
    tags: tuple[int, ...]
    n_views: int  # (camera, tag) pairs used
    rejected: tuple[tuple[str, int, str], ...]  # (camera, tag, reason)
    method: str  # "joint" or "paper"

    @property
    def sigma_translation_mm(self) -> float:
        """1-sigma radius of the origin's position, mm (sqrt of the trace)."""
        return pose_sigma_mm_deg(self.cov)[0]

    @property
    def sigma_rotation_deg(self) -> float:
        return pose_sigma_mm_deg(self.cov)[1]


def right_perturb(T: np.ndarray, delta: np.ndarray) -> np.ndarray:
    return T @ make_T(so3_exp(delta[:3]), delta[3:])


def right_log(T0: np.ndarray, T: np.ndarray) -> np.ndarray:
    """The [w, v] with right_perturb(T0, [w, v]) == T."""
    D = inv_T(T0) @ T
    return np.concatenate([so3_log(D[:3, :3]), D[:3, 3]])


@dataclass(frozen=True)
class Placement:
    """A view's tag in the body at the fit's time, when not the rig's ``T_body_tag``: a
    free-running camera saw the moving body earlier or later, and a rolling shutter saw
    each corner at its own row's time (``navapp.tracking.motion``)."""

    T_body_tag: np.ndarray  # (4, 4) the tag as a whole (for the view's IPPE candidates)
    corners_body: np.ndarray  # (4, 3) each corner, body frame, OpenCV order


@dataclass
class CornerProblem:
    """All corner observations of one body, flattened across cameras.

    Per point: its body-frame position, its pixel, its camera's pose and
    intrinsics, and the view (camera, tag) it belongs to.
    """

    pts_body: np.ndarray  # (n, 3)
    px: np.ndarray  # (n, 2)
    R_cw: np.ndarray  # (n, 3, 3) camera-from-world rotation of each point's camera
    t_cw: np.ndarray  # (n, 3)
    intr: tuple[np.ndarray, ...]  # fx, fy, cx, cy (n,) and dist (n, 14), OpenCV order
    view_of_point: np.ndarray  # (n,)
    wr: np.ndarray  # (2n,) weight of each residual: (CORNER_SIGMA_PX / view's corner sigma)^2
    views: list[TagView]
    placements: list[Placement] | None  # per view, when not the rig's (a moving body)

    def p_cam(self, T_world_body: np.ndarray) -> np.ndarray:
        p_world = self.pts_body @ T_world_body[:3, :3].T + T_world_body[:3, 3]
        return np.einsum("nij,nj->ni", self.R_cw, p_world) + self.t_cw

    def residuals(self, T_world_body: np.ndarray) -> np.ndarray:
        return self.residuals_batch(T_world_body[None])[0]

    def residuals_batch(self, Ts: np.ndarray) -> np.ndarray:
        """Residuals for a batch of poses (B, 4, 4) -> (B, 2n)."""
        p_world = np.einsum("bij,nj->bni", Ts[:, :3, :3], self.pts_body) + Ts[:, None, :3, 3]
        p_cam = np.einsum("nij,bnj->bni", self.R_cw, p_world) + self.t_cw
        fx, fy, cx, cy, dist = self.intr
        xyd = distort_normalized(p_cam[..., :2] / p_cam[..., 2:3], dist)
        uv = np.stack([fx * xyd[..., 0] + cx, fy * xyd[..., 1] + cy], axis=-1)
        return (uv - self.px).reshape(len(Ts), -1)

    def group_index(self) -> np.ndarray:
        return np.repeat(self.view_of_point, 2)


def _placement(body: BodySpec, placements: list[Placement] | None, i: int, tag_id: int):
    """``T_body_tag`` of view ``i``: its placement, else the rig's."""
    if placements is not None:
        return placements[i].T_body_tag
    return next(t.T_body_tag for t in body.tags if t.id == tag_id)


def corner_problem(
    body: BodySpec,
    views: list[TagView],
    cameras: dict[str, CameraModel],
    placements: list[Placement] | None = None,
) -> CornerProblem:
    """``placements``: per view, where its tag was in the body at the fit's time (a view
    taken earlier or later by a free-running camera sees the moving body elsewhere,
    ``navapp.tracking.motion``); None: the rig's ``T_body_tag``."""
    tags = {t.id: t for t in body.tags}
    pts, px, R_cw, t_cw, intr, vop, wr = [], [], [], [], [], [], []
    for i, v in enumerate(views):
        cam = cameras[v.camera]
        tag = tags[v.tag_id]
        T_cw = inv_T(cam.T_world_cam)
        if placements is None:
            pts.append(transform_points(tag.T_body_tag, tag_corners_tag(tag.size_m)))
        else:
            pts.append(placements[i].corners_body)
        px.append(v.corners_px)
        R_cw.append(np.broadcast_to(T_cw[:3, :3], (4, 3, 3)))
        t_cw.append(np.broadcast_to(T_cw[:3, 3], (4, 3)))
        d = np.zeros(LENS_COEFFICIENTS)
        d[: len(cam.dist)] = cam.dist
        intr.append(np.tile([cam.K[0, 0], cam.K[1, 1], cam.K[0, 2], cam.K[1, 2], *d], (4, 1)))
        vop.append(np.full(4, i))
        sigma = v.corner_sigma_px if v.corner_sigma_px else CORNER_SIGMA_PX
        wr.append(np.full(8, (CORNER_SIGMA_PX / max(sigma, 1e-3)) ** 2))
    intr_all = np.concatenate(intr)
    return CornerProblem(
        np.concatenate(pts),
        np.concatenate(px),
        np.concatenate(R_cw),
        np.concatenate(t_cw),
        (intr_all[:, 0], intr_all[:, 1], intr_all[:, 2], intr_all[:, 3], intr_all[:, 4:]),
        np.concatenate(vop),
        np.concatenate(wr),
        list(views),
        None if placements is None else list(placements),
    )


def huber_weights(r: np.ndarray, k: float, wr: np.ndarray) -> np.ndarray:
    """IRLS weights per residual: Huber on each corner's pixel error, times the view weight."""
    e = np.sqrt(r[0::2] ** 2 + r[1::2] ** 2)
    w = np.where(e <= k, 1.0, k / np.maximum(e, 1e-12))
    return np.repeat(w, 2) * wr


def robust_cost(r: np.ndarray, k: float, wr: np.ndarray) -> float:
    e = np.sqrt(r[0::2] ** 2 + r[1::2] ** 2)
    return float(np.sum(wr[0::2] * np.where(e <= k, 0.5 * e**2, k * (e - 0.5 * k))))


def _jacobian(prob: CornerProblem, T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Residuals (2n,) and their Jacobian (2n, 6) in the right perturbation.

    With T @ exp([w, v]) a body point p moves by R (w x p + v), so in the camera
    d p_cam / d w = -R_cam_body [p]_x and d p_cam / d v = R_cam_body.
    """
    p_cam = prob.p_cam(T)
    uv, J_pc = project_cam_points_with_jacobian(*prob.intr, p_cam)
    J = J_pc @ point_jacobian(prob.R_cw @ T[:3, :3], prob.pts_body)  # (n, 2, 6)
    return (uv - prob.px).ravel(), J.reshape(-1, 6)


def point_jacobian(R_cb: np.ndarray, p: np.ndarray) -> np.ndarray:
    """d p_cam / d [w, v] (n, 3, 6) of body points p (n, 3) under the right perturbation,
    ``R_cb`` (n, 3, 3) each point's camera-from-body rotation."""
    # R (w x p) = -R [p]_x w, so the rotation columns are R (e_k x p) for k = x, y, z.
    cross = np.zeros((len(p), 3, 3))  # column k: e_k x p
    cross[:, 1, 0], cross[:, 2, 0] = -p[:, 2], p[:, 1]
    cross[:, 0, 1], cross[:, 2, 1] = p[:, 2], -p[:, 0]
    cross[:, 0, 2], cross[:, 1, 2] = -p[:, 1], p[:, 0]
    out = np.empty((len(p), 3, 6))
    out[:, :, :3] = R_cb @ cross
    out[:, :, 3:] = R_cb
    return out


def levenberg_marquardt(
    evaluate: Callable[[Any], tuple[np.ndarray, np.ndarray, float]],
    normal: Callable[[Any, np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]],
    perturb: Callable[[Any, np.ndarray], Any],
    x0: Any,
    iters: int,
    tol: float,
) -> tuple[Any, np.ndarray, np.ndarray]:
    """Levenberg-Marquardt: ``evaluate(x)`` -> residuals, Jacobian, cost; ``normal(x, r,
    J)`` -> normal matrix and gradient (Huber IRLS weights, priors); ``perturb(x, step)``.
    Stops when no step lowers the cost or the step is below ``tol``; returns x, r, J."""
    x, lam = x0, 1e-4
    r, J, cost = evaluate(x)
    for _ in range(iters):
        H, g = normal(x, r, J)
        improved = False
        for _ in range(8):
            try:
                step = -np.linalg.solve(H + lam * np.diag(np.diag(H) + 1e-12), g)
            except np.linalg.LinAlgError:
                lam *= 10
                continue
            x_new = perturb(x, step)
            r_new, J_new, cost_new = evaluate(x_new)
            if cost_new <= cost:
                x, cost, r, J = x_new, cost_new, r_new, J_new
                lam = max(lam / 10, 1e-9)
                improved = True
                break
            lam *= 10
        if not improved or np.abs(step).max() < tol:
            break
    return x, r, J


def _refine(prob: CornerProblem, T0: np.ndarray, iters: int = 20) -> tuple[np.ndarray, np.ndarray]:
    """Levenberg-Marquardt with Huber IRLS; returns the pose and the weighted normal matrix."""

    def evaluate(T: np.ndarray) -> tuple[np.ndarray, np.ndarray, float]:
        r, J = _jacobian(prob, T)
        return r, J, robust_cost(r, HUBER_PX, prob.wr)

    def normal(_T: np.ndarray, r: np.ndarray, J: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        w = huber_weights(r, HUBER_PX, prob.wr)
        return J.T @ (w[:, None] * J), J.T @ (w * r)

    # Converged: the step moves no corner by more than ~1e-4 px.
    T, r, J = levenberg_marquardt(evaluate, normal, right_perturb, T0, iters, 1e-8)
    w = huber_weights(r, HUBER_PX, prob.wr)
    return T, J.T @ (w[:, None] * J)


def _view_rms(prob: CornerProblem, T: np.ndarray) -> np.ndarray:
    r = prob.residuals(T)
    g = prob.group_index()
    n = len(prob.views)
    sq = np.bincount(g, weights=r**2, minlength=n)
    cnt = np.bincount(g, minlength=n)
    return np.sqrt(sq / np.maximum(cnt / 2, 1))


def _covariance(H: np.ndarray, r: np.ndarray, wr: np.ndarray) -> np.ndarray:
    """sigma^2 H^-1, sigma^2 = CORNER_SIGMA_PX^2 scaled up (never down) by the fit's own chi^2.

    Never down: with few corners (one tag: 2 degrees of freedom) the residuals
    understate the noise, and an edge-refined view has no corner residual at all.
    """
    dof = max(len(r) - 6, 1)
    factor = max(float(np.sum(wr * r * r)) / (CORNER_SIGMA_PX**2 * dof), 1.0)
    try:
        return CORNER_SIGMA_PX**2 * factor * np.linalg.inv(H)
    except np.linalg.LinAlgError:
        return np.full((6, 6), np.inf)


def candidates_from_views(
    body: BodySpec,
    views: list[TagView],
    cameras: dict[str, CameraModel],
    placements: list[Placement] | None = None,
) -> list[np.ndarray]:
    """Every body pose that any single view (either IPPE solution) implies."""
    out = []
    for i, v in enumerate(views):
        T_world_cam = cameras[v.camera].T_world_cam
        T_tag_body = inv_T(_placement(body, placements, i, v.tag_id))
        out.extend(T_world_cam @ T_cam_tag @ T_tag_body for T_cam_tag in v.candidates())
    return out


def _subproblem(prob: CornerProblem, body: BodySpec, keep: list[int], cameras) -> CornerProblem:
    placements = None if prob.placements is None else [prob.placements[i] for i in keep]
    return corner_problem(body, [prob.views[i] for i in keep], cameras, placements)


def _start(
    prob: CornerProblem, cands: list[np.ndarray], T_prior: np.ndarray | None
) -> tuple[np.ndarray, np.ndarray]:
    """Refined pose from the best candidate; with a prior, settle a planar ambiguity by it.

    Candidates whose rotations differ by more than ``BRANCH_DEG`` are separate
    branches; a refined branch whose RMS is within ``AMBIGUOUS_RMS_RATIO`` of the
    best, or below ``PLAUSIBLE_RMS_PX``, explains the corners as well as noise
    allows, and of those the one nearest the previous pose is kept.
    """
    costs = np.array(
        [robust_cost(r, HUBER_PX, prob.wr) for r in prob.residuals_batch(np.array(cands))]
    )
    order = np.argsort(costs)
    T_best, H_best = _refine(prob, cands[order[0]])
    if T_prior is None:
        return T_best, H_best
    branches = [(T_best, robust_cost(prob.residuals(T_best), HUBER_PX, prob.wr), H_best)]
    # The previous pose always gets refined (its raw cost says little after motion);
    # other candidates only if they are nearly as good as the best.
    limit = AMBIGUOUS_COST_RATIO * max(costs[order[0]], 1e-6)
    to_try = [T_prior] + [cands[i] for i in order[1:] if costs[i] <= limit]
    for C in to_try:
        gaps = [rotation_angle_rad(B[:3, :3].T @ C[:3, :3]) for B, _, _ in branches]
        if min(gaps) < np.radians(BRANCH_DEG):
            continue
        T_i, H_i = _refine(prob, C)
        branches.append((T_i, robust_cost(prob.residuals(T_i), HUBER_PX, prob.wr), H_i))
    if len(branches) == 1:
        return T_best, H_best
    n = len(prob.px)
    rms = [np.sqrt(2 * c / n) for _, c, _ in branches]
    plausible = max(AMBIGUOUS_RMS_RATIO * min(rms), PLAUSIBLE_RMS_PX)
    close = [(T, H) for (T, _, H), e in zip(branches, rms, strict=True) if e <= plausible]
    return min(close, key=lambda TH: rotation_angle_rad(TH[0][:3, :3].T @ T_prior[:3, :3]))


def fuse_joint(
    body: BodySpec,
    views: list[TagView],
    cameras: dict[str, CameraModel],
    T_prior: np.ndarray | None = None,
    placements: list[Placement] | None = None,
) -> BodyPose | None:
    """Robust joint estimate of ``T_world_body``; None when no view is usable.

    ``placements``: per view, the tag's pose in the body at the estimate's time (views
    of free-running cameras, propagated by the body's motion); None: the rig's.

    Start: the candidate (from any view's IPPE solutions, or the previous pose)
    with the lowest robust cost over all corners, which settles each view's
    planar ambiguity by the others (or by the previous pose when they cannot).
    Then, while some view is off by more than ``OUTLIER_TRIGGER_PX``, the view that
    the others (fitted without it) explain worst is dropped if it exceeds the
    outlier limit, and the pose is re-solved.
    """
    views, placements = _posed(views, cameras, placements)
    if not views:
        return None
    rejected: list[tuple[str, int, str]] = []
    prob = corner_problem(body, views, cameras, placements)
    cands = candidates_from_views(body, views, cameras, placements)
    if T_prior is not None:
        cands.append(T_prior)
    T, H = _start(prob, cands, T_prior)
    while len(prob.views) > 1:
        rms = _view_rms(prob, T)
        if rms.max() <= OUTLIER_TRIGGER_PX:
            break
        # Leave-one-out on the worst few: a bad view drags the joint fit towards
        # itself, so judge each suspect against a fit made without it. Drop the one
        # whose absence leaves the others agreeing (within noise), and of those the
        # one they explain worst: of two disagreeing views, the one that fits its own
        # corners stays, even when the other, oblique one explains it worse.
        floor = OUTLIER_MIN_PX / OUTLIER_FACTOR
        best = None
        for i in np.argsort(rms)[::-1][:3]:
            keep = [k for k in range(len(prob.views)) if k != i]
            sub = _subproblem(prob, body, keep, cameras)
            T_i, H_i = _refine(sub, T, iters=5)
            r_i = _subproblem(prob, body, [i], cameras).residuals(T_i)
            err = float(np.sqrt(np.mean(r_i[0::2] ** 2 + r_i[1::2] ** 2)))
            rest = float(np.median(_view_rms(sub, T_i)))
            key = (max(rest, floor), -err)
            if best is None or key < best[0]:
                best = (key, err, rest, i, sub, T_i, H_i)
        _, err, rest, i, sub, T_i, H_i = best
        if err <= max(OUTLIER_MIN_PX, OUTLIER_FACTOR * rest):
            break
        v = prob.views[i]
        rejected.append((v.camera, v.tag_id, f"inconsistent with the other views: {err:.2f} px"))
        prob, T, H = sub, T_i, H_i
    r = prob.residuals(T)
    used = prob.views
    return BodyPose(
        body=body.name,
        T_world_body=T,
        cov=_covariance(H, r, prob.wr),
        residual_px=float(np.sqrt(np.mean(r[0::2] ** 2 + r[1::2] ** 2))),
        cameras=tuple(sorted({v.camera for v in used})),
        tags=tuple(sorted({v.tag_id for v in used})),
        n_views=len(used),
        rejected=tuple(rejected),
        method="joint",
    )


def _posed(
    views: list[TagView],
    cameras: dict[str, CameraModel],
    placements: list[Placement] | None,
) -> tuple[list[TagView], list[Placement] | None]:
    """The views of cameras with a known pose, and their placements."""
    keep = [i for i, v in enumerate(views) if cameras[v.camera].T_world_cam is not None]
    kept = [views[i] for i in keep]
    return kept, None if placements is None else [placements[i] for i in keep]


def fuse_paper(
    body: BodySpec,
    views: list[TagView],
    cameras: dict[str, CameraModel],
    placements: list[Placement] | None = None,
) -> BodyPose | None:
    """Hu et al.'s fusion: each view's body pose, weighted by its inverse variance.

    Positions are combined in information form with each view's per-axis sigma
    rotated into the world frame; rotations by a weighted quaternion mean with
    weights 1 / sigma_distance^2. ``placements`` as in ``fuse_joint``.
    """
    views, placements = _posed(views, cameras, placements)
    if not views:
        return None
    info = np.zeros((3, 3))
    info_t = np.zeros(3)
    Rs, ws = [], []
    for i, v in enumerate(views):
        T_world_cam = cameras[v.camera].T_world_cam
        T = T_world_cam @ v.T_cam_tag @ inv_T(_placement(body, placements, i, v.tag_id))
        R_wc = T_world_cam[:3, :3]
        sigma = np.maximum(v.sigma_xyz_m, 1e-7)
        omega = R_wc @ np.diag(1.0 / sigma**2) @ R_wc.T
        info += omega
        info_t += omega @ T[:3, 3]
        Rs.append(T[:3, :3])
        ws.append(1.0 / max(v.sigma_distance_m, 1e-7) ** 2)
    t = np.linalg.solve(info, info_t)
    R = average_rotations(np.array(Rs), np.array(ws))
    T_world_body = make_T(R, t)
    cov = np.zeros((6, 6))
    cov[3:, 3:] = R.T @ np.linalg.inv(info) @ R
    spread = [np.linalg.norm(so3_log(R.T @ Ri)) for Ri in Rs]
    cov[:3, :3] = np.eye(3) * max(float(np.mean(np.square(spread))), 1e-8)
    prob = corner_problem(body, views, cameras, placements)
    r = prob.residuals(T_world_body)
    return BodyPose(
        body=body.name,
        T_world_body=T_world_body,
        cov=cov,
        residual_px=float(np.sqrt(np.mean(r[0::2] ** 2 + r[1::2] ** 2))),
        cameras=tuple(sorted({v.camera for v in views})),
        tags=tuple(sorted({v.tag_id for v in views})),
        n_views=len(views),
        rejected=(),
        method="paper",
    )


def relative_pose(a: BodyPose, b: BodyPose, eps: float = 1e-6) -> tuple[np.ndarray, np.ndarray]:
    """``T_a_b`` and its 6x6 covariance (right perturbation of T_a_b), a and b independent."""
    T_ab = inv_T(a.T_world_body) @ b.T_world_body
    J = np.zeros((6, 12))
    for j in range(6):
        d = np.zeros(6)
        d[j] = eps
        Tp = inv_T(right_perturb(a.T_world_body, d)) @ b.T_world_body
        Tm = inv_T(right_perturb(a.T_world_body, -d)) @ b.T_world_body
        J[:, j] = (right_log(T_ab, Tp) - right_log(T_ab, Tm)) / (2 * eps)
        J[:, 6 + j] = d / eps  # b's right perturbation carries over unchanged
    cov = np.zeros((12, 12))
    cov[:6, :6] = a.cov
    cov[6:, 6:] = b.cov
    return T_ab, J @ cov @ J.T
