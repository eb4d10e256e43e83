"""Bundle adjustment of camera, body and tag poses over tag corners: the solver under
``extrinsics`` (camera poses), ``camera_check`` (has a camera moved?) and ``layout``
(where the tags sit on a body).

The steps, each a function here: per frame and camera, each body's pose in that camera
alone (``per_camera_body_poses``: IPPE of its largest tags, then Levenberg-Marquardt on
all its corners); initial camera poses chained along a maximum spanning tree of the
co-visibility graph (``spanning_tree``); one initial pose per (frame, body)
(``build_bundle``); then ``adjust_bundle``: scipy ``least_squares`` with a sparse
finite-difference Jacobian and a Huber loss over the reprojection error of every corner,
rounds that drop the tag views the adjusted model cannot explain, and optionally each
camera's pose covariance. The input is ``FrameDetections``, one frame set's detections.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from contextlib import AbstractContextManager, nullcontext
from dataclasses import dataclass, field, replace
from typing import NamedTuple

import cv2
import numpy as np
from scipy.optimize import least_squares
from scipy.sparse import coo_matrix

from navapp.config import CameraModel, Rig, TagSpec
from navapp.errors import UserError
from navapp.geometry import (
    T_to_rvec_tvec,
    average_rotations,
    distort_normalized,
    inv_T,
    make_T,
    rotation_angle_rad,
    rvec_tvec_to_T,
    so3_exp_batch,
    tag_corners_tag,
    transform_points,
)
from navapp.tracking.detect import TagDetection
from navapp.tracking.tag_pose import estimate_tag_pose

MIN_SHARED_VIEWS = 3  # (frame, body) co-observations that link two cameras in the graph
HUBER_PX = 1.0  # bundle adjustment: residuals beyond this (px) get linear weight
OUTLIER_MIN_PX = 0.5  # a tag view is dropped if its RMS exceeds this...
OUTLIER_FACTOR = 6.0  # ...and this multiple of the median tag-view RMS
OUTLIER_ROUNDS = 4
SEED_TAGS = 2  # per body and camera, the largest tags whose IPPE poses seed its pose
ROT_INLIER_MIN_RAD = np.radians(2.0)  # relative-pose samples closer than this are inliers
TRANS_INLIER_MIN_M = 0.01
# Corners carry a bias common to a camera's views (measured: ~0.05 px in the simulated
# far camera, at half and full resolution alike), which more frames do not average out.
CORNER_BIAS_PX = 0.05
FEW_VIEWS = 20  # tag views below which a camera's pose is reported as poorly constrained
_LM_CRITERIA = (cv2.TERM_CRITERIA_EPS | cv2.TERM_CRITERIA_COUNT, 20, 1e-10)


class ExtrinsicsError(UserError):
    """Camera poses that cannot be estimated; the one-line message names the camera."""


@dataclass(frozen=True)
class FrameDetections:
    """Full-frame tag detections of one frame set, per camera: the input of the solver."""

    frame: int
    cameras: Mapping[str, tuple[TagDetection, ...]]
    errors: Mapping[str, str] = field(default_factory=dict)  # camera -> why it has no image


@dataclass
class Observations:
    """Tag views for the bundle adjustment, sorted by camera; shapes in comments."""

    cam: np.ndarray  # (M,) camera index
    pose: np.ndarray  # (M,) index into the (frame, body) poses
    pts_body: np.ndarray  # (M, 4, 3) tag corners in the body frame (fixed layouts)
    px: np.ndarray  # (M, 4, 2) detected corners
    tag: np.ndarray  # (M,) tag id
    learned: np.ndarray | None = None  # (M,) index of the view's learned T_body_tag, or -1
    pts_tag: np.ndarray | None = None  # (M, 4, 3) tag corners in the tag frame

    def take(self, keep: np.ndarray) -> Observations:
        return Observations(
            self.cam[keep],
            self.pose[keep],
            self.pts_body[keep],
            self.px[keep],
            self.tag[keep],
            None if self.learned is None else self.learned[keep],
            None if self.pts_tag is None else self.pts_tag[keep],
        )

    def with_pose_index(self, pose: np.ndarray) -> Observations:
        return replace(self, pose=pose)


def _exp_batch(d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotations (n, 3, 3) and translations (n, 3) of ``make_T(so3_exp(w), v)`` for d = [w, v]."""
    return so3_exp_batch(d[:, :3]), d[:, 3:].copy()


def _project_cam(cam: CameraModel, p_cam: np.ndarray) -> np.ndarray:
    """Pixels of camera-frame points (..., 3), like ``geometry.project_points``."""
    xy = p_cam[..., :2] / np.maximum(p_cam[..., 2:3], 1e-6)
    xyd = distort_normalized(xy, cam.dist)
    K = cam.K
    u = K[0, 0] * xyd[..., 0] + K[0, 1] * xyd[..., 1] + K[0, 2]
    v = K[1, 1] * xyd[..., 1] + K[1, 2]
    return np.stack([u, v], axis=-1)


class _BundleProblem:
    """Reprojection residuals over camera poses 1..C-1, (frame, body) poses and learned tags.

    Parameters are right perturbations of initial poses, ``T = T0 @ exp([w, v])``,
    of ``T_world_cam`` (so a camera rotates about its own centre), of
    ``T_world_body`` (about the body origin, near its tags) and of each learned
    ``T_body_tag`` (about the tag centre): all well conditioned. Layout learning
    (``calibration.layout``) adds the tags; ``fix_cameras`` keeps calibrated cameras.
    """

    def __init__(
        self,
        cams: Sequence[CameraModel],
        T_world_cam0: np.ndarray,  # (C, 4, 4)
        T_world_body0: np.ndarray,  # (P, 4, 4)
        obs: Observations,
        T_body_tag0: np.ndarray | None = None,  # (L, 4, 4) learned tags, see ``obs.learned``
        fix_cameras: bool = False,
    ):
        self.cams = cams
        self.T_wc0 = T_world_cam0
        self.T_wb0 = T_world_body0
        self.T_bt0 = np.zeros((0, 4, 4)) if T_body_tag0 is None else T_body_tag0
        self.T_cw0 = np.array([inv_T(T) for T in T_world_cam0])
        self.obs = obs
        self.nc = 0 if fix_cameras else 6 * (len(cams) - 1)
        self.np_ = 6 * len(T_world_body0)
        self.n_params = self.nc + self.np_ + 6 * len(self.T_bt0)
        bounds = np.searchsorted(obs.cam, np.arange(len(cams) + 1))
        self.slices = [slice(bounds[i], bounds[i + 1]) for i in range(len(cams))]
        self.lmask = np.zeros(len(obs.cam), bool) if obs.learned is None else obs.learned >= 0

    def poses(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``T_world_cam`` (C, 4, 4) and ``T_world_body`` (P, 4, 4) at parameters ``x``."""
        T_wc = self.T_wc0.copy()
        if self.nc:
            R, v = _exp_batch(x[: self.nc].reshape(-1, 6))
            T_wc[1:] = self.T_wc0[1:] @ _stack_T(R, v)
        R, v = _exp_batch(x[self.nc : self.nc + self.np_].reshape(-1, 6))
        return T_wc, self.T_wb0 @ _stack_T(R, v)

    def tag_poses(self, x: np.ndarray) -> np.ndarray:
        """Learned ``T_body_tag`` (L, 4, 4) at parameters ``x``."""
        if not len(self.T_bt0):
            return self.T_bt0.copy()
        R, v = _exp_batch(x[self.nc + self.np_ :].reshape(-1, 6))
        return self.T_bt0 @ _stack_T(R, v)

    def _pts_body(self, x: np.ndarray) -> np.ndarray:
        o = self.obs
        if not np.any(self.lmask):
            return o.pts_body
        T_bt = self.tag_poses(x)[o.learned[self.lmask]]
        pts = o.pts_body.copy()
        pts[self.lmask] = (
            np.einsum("mij,mkj->mki", T_bt[:, :3, :3], o.pts_tag[self.lmask]) + T_bt[:, None, :3, 3]
        )
        return pts

    def residuals(self, x: np.ndarray) -> np.ndarray:
        """(M, 4, 2) projected minus detected corners."""
        R_cw = self.T_cw0[:, :3, :3].copy()
        t_cw = self.T_cw0[:, :3, 3].copy()
        if self.nc:
            Rd, v = _exp_batch(x[: self.nc].reshape(-1, 6))
            RdT = np.transpose(Rd, (0, 2, 1))
            R_cw[1:] = _bmm(RdT, self.T_cw0[1:, :3, :3])
            t_cw[1:] = np.einsum("nij,nj->ni", RdT, self.T_cw0[1:, :3, 3] - v)
        Rp, vp = _exp_batch(x[self.nc : self.nc + self.np_].reshape(-1, 6))
        R_wb = _bmm(self.T_wb0[:, :3, :3], Rp)
        t_wb = np.einsum("nij,nj->ni", self.T_wb0[:, :3, :3], vp) + self.T_wb0[:, :3, 3]
        o = self.obs
        Rc, Rb = R_cw[o.cam], R_wb[o.pose]
        R_cb = _bmm(Rc, Rb)
        t_cb = np.einsum("mij,mj->mi", Rc, t_wb[o.pose]) + t_cw[o.cam]
        p_cam = np.einsum("mij,mkj->mki", R_cb, self._pts_body(x)) + t_cb[:, None, :]
        out = np.empty_like(o.px)
        for cam, s in zip(self.cams, self.slices, strict=True):
            out[s] = _project_cam(cam, p_cam[s]) - o.px[s]
        return out

    def sparsity(self) -> coo_matrix:
        """Which parameters each residual depends on: its camera's, pose's and learned tag's 6."""
        o = self.obs
        m = len(o.cam)
        rows_v = np.arange(m)[:, None] * 8 + np.arange(8)  # (M, 8) rows of each view

        def block(sel: np.ndarray, first_col: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            cols = first_col[:, None] + np.arange(6)  # (m_sel, 6)
            return np.repeat(rows_v[sel], 6, axis=1).ravel(), np.tile(cols, (1, 8)).ravel()

        blocks = [block(np.ones(m, bool), self.nc + 6 * o.pose)]
        has_cam = o.cam > 0
        if self.nc and np.any(has_cam):
            blocks.append(block(has_cam, 6 * (o.cam[has_cam] - 1)))
        if np.any(self.lmask):
            blocks.append(block(self.lmask, self.nc + self.np_ + 6 * o.learned[self.lmask]))
        rows = np.concatenate([b[0] for b in blocks])
        cols = np.concatenate([b[1] for b in blocks])
        return coo_matrix((np.ones(len(rows)), (rows, cols)), shape=(8 * m, self.n_params))

    def solve(self, huber_px: float) -> np.ndarray:
        with _one_blas_thread():
            return self._solve(huber_px)

    def _solve(self, huber_px: float) -> np.ndarray:
        sol = least_squares(
            lambda x: self.residuals(x).ravel(),
            np.zeros(self.n_params),
            jac_sparsity=self.sparsity(),
            method="trf",
            loss="huber",
            f_scale=huber_px,
            x_scale="jac",
            tr_solver="lsmr",
            tr_options={"atol": 1e-12, "btol": 1e-12},
            ftol=1e-6,
            xtol=1e-8,
            gtol=1e-8,
            max_nfev=100,
        )
        return sol.x

    def camera_covariance(
        self, x: np.ndarray, step: float = 1e-6, corner_bias_px: float = CORNER_BIAS_PX
    ) -> np.ndarray:
        """(C, 6, 6) covariance of each camera's ``[w, v]`` perturbation at ``x`` (cam0
        fixed: zeros), the bodies' poses marginalised out (Schur complement).

        Why: a camera that sees one small tag far away is placed to centimetres only,
        and the moved-camera check must not mistake that for a move. The Jacobian comes
        from ``7 + 6 (C - 1)`` residual evaluations: the six columns of every body pose are
        perturbed together, since each view depends on one pose only; the corner noise
        is the residual variance (inliers of the robust fit, 6 dof per pose removed).
        A corner bias common to a camera's views (``corner_bias_px``) does not average
        out over its ``n`` views: it scales that camera's covariance by
        ``1 + n bias^2 / noise^2``.
        """
        C, o = len(self.cams), self.obs
        cov = np.zeros((C, 6, 6))
        if not self.nc:
            return cov
        r0 = self.residuals(x).reshape(len(o.cam), 8)
        m = len(o.cam)
        J_pose = np.empty((m, 8, 6))
        for k in range(6):
            dx = x.copy()
            dx[self.nc + k : self.nc + self.np_ : 6] += step
            J_pose[:, :, k] = (self.residuals(dx).reshape(m, 8) - r0) / step
        J_cam = np.zeros((m, 8, 6))
        for i in range(self.nc):
            dx = x.copy()
            dx[i] += step
            rows = o.cam == 1 + i // 6
            J_cam[rows, :, i % 6] = (self.residuals(dx).reshape(m, 8)[rows] - r0[rows]) / step
        e = np.linalg.norm(r0.reshape(m, 4, 2), axis=-1)
        inl = e <= 3.0 * max(float(np.median(e)), 1e-9)
        dof = max(2 * int(np.sum(inl)) - self.np_ - self.nc, 1)
        sigma2 = float(np.sum(e[inl] ** 2)) / dof
        P, nc = len(self.T_wb0), self.nc
        Jc = np.zeros((m, 8, nc))  # each view's rows against all free camera parameters
        for c in range(1, C):
            rows = o.cam == c
            Jc[rows, :, 6 * (c - 1) : 6 * c] = J_cam[rows]
        H_cc = np.einsum("mri,mrj->ij", Jc, Jc)
        H_pp = np.zeros((P, 6, 6))
        np.add.at(H_pp, o.pose, np.einsum("mri,mrj->mij", J_pose, J_pose))
        H_cp = np.zeros((P, nc, 6))
        np.add.at(H_cp, o.pose, np.einsum("mri,mrj->mij", Jc, J_pose))
        H_pp_inv = np.linalg.pinv(H_pp)
        S = H_cc - np.einsum("pij,pjk,plk->il", H_cp, H_pp_inv, H_cp)
        full = sigma2 * np.linalg.pinv(S)
        for c in range(1, C):
            n_views = int(np.sum(o.cam == c))
            inflate = 1.0 + n_views * corner_bias_px**2 / max(sigma2, 1e-12)
            cov[c] = inflate * full[6 * (c - 1) : 6 * c, 6 * (c - 1) : 6 * c]
        return cov


@dataclass
class Adjusted:
    """The outcome of ``adjust_bundle``: poses, learned tags, surviving views, residuals."""

    T_world_cam: np.ndarray  # (C, 4, 4)
    T_world_body: np.ndarray  # (P, 4, 4)
    T_body_tag: np.ndarray  # (L, 4, 4)
    obs: Observations
    keys: list[tuple[int, str]]  # (frame, body) of each pose
    residuals: np.ndarray  # (M, 4, 2)
    initial_rms_px: float
    n_rejected: int
    camera_cov: np.ndarray  # (C, 6, 6) of each camera's [w, v] (camera frame; cam0 zero)


def adjust_bundle(
    cams: Sequence[CameraModel],
    T_world_cam: np.ndarray,
    T_world_body: np.ndarray,
    obs: Observations,
    keys: list[tuple[int, str]],
    huber_px: float = HUBER_PX,
    T_body_tag: np.ndarray | None = None,
    fix_cameras: bool = False,
    covariance: bool = False,
) -> Adjusted:
    """Bundle adjustment, then rounds that drop the worst unexplained tag view per pose;
    ``covariance``: also the cameras' pose covariance (without learned tags only)."""
    T_bt = np.zeros((0, 4, 4)) if T_body_tag is None else T_body_tag
    first = _BundleProblem(cams, T_world_cam, T_world_body, obs, T_bt, fix_cameras)
    r0 = first.residuals(np.zeros(first.n_params))
    initial_rms = float(np.sqrt(np.mean(np.sum(r0**2, axis=-1))))
    n_rejected = 0
    for rnd in range(OUTLIER_ROUNDS + 1):
        prob = _BundleProblem(cams, T_world_cam, T_world_body, obs, T_bt, fix_cameras)
        x = prob.solve(huber_px)
        T_world_cam, T_world_body = prob.poses(x)
        T_bt = prob.tag_poses(x)
        r = prob.residuals(x)
        keep = _inliers(obs, r)
        if np.all(keep) or rnd == OUTLIER_ROUNDS:
            break
        n_rejected += int(np.sum(~keep))
        obs, T_world_body, keys = reindex_poses(obs.take(keep), T_world_body, keys)
    cov = prob.camera_covariance(x) if covariance else np.zeros((len(cams), 6, 6))
    return Adjusted(T_world_cam, T_world_body, T_bt, obs, keys, r, initial_rms, n_rejected, cov)


def _one_blas_thread() -> AbstractContextManager:
    """LSMR's many short vector operations run slower, and erratically, on threaded BLAS."""
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # optional: only the run time depends on it
        return nullcontext()
    return threadpool_limits(limits=1, user_api="blas")


def _bmm(A: np.ndarray, B: np.ndarray) -> np.ndarray:
    """Batched product of small matrices (n, i, j) x (n, j, k)."""
    return np.einsum("nij,njk->nik", A, B)


def _stack_T(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.zeros((len(R), 4, 4))
    T[:, :3, :3] = R
    T[:, :3, 3] = t
    T[:, 3, 3] = 1.0
    return T


def robust_mean_pose(Ts: np.ndarray) -> tuple[np.ndarray, int]:
    """Chordal mean rotation and mean translation of the samples that agree; (T, inliers)."""
    Rs, ts = Ts[:, :3, :3], Ts[:, :3, 3]
    keep = np.ones(len(Ts), bool)
    for _ in range(2):
        R = average_rotations(Rs[keep])
        t = np.median(ts[keep], axis=0)
        ang = np.array([rotation_angle_rad(R.T @ Ri) for Ri in Rs])
        dist = np.linalg.norm(ts - t, axis=1)
        lim_a = max(ROT_INLIER_MIN_RAD, 3.0 * 1.4826 * float(np.median(ang[keep])))
        lim_t = max(TRANS_INLIER_MIN_M, 3.0 * 1.4826 * float(np.median(dist[keep])))
        keep = (ang <= lim_a) & (dist <= lim_t)
        if not np.any(keep):
            keep = ang <= np.min(ang)
    return make_T(average_rotations(Rs[keep]), ts[keep].mean(axis=0)), int(np.sum(keep))


class SeenBody(NamedTuple):
    """One body in one camera at one frame: its single-camera pose and the tag views."""

    T_cam_body: np.ndarray  # (4, 4)
    alternatives: tuple[np.ndarray, ...]  # other IPPE-derived T_cam_body, unrefined
    tag_ids: np.ndarray  # (n,)
    pts_body: np.ndarray  # (n, 4, 3) tag corners in the body frame
    corners_px: np.ndarray  # (n, 4, 2)


def _quad_area_px(c: np.ndarray) -> float:
    x, y = c[:, 0], c[:, 1]
    return 0.5 * abs(float(x @ np.roll(y, -1) - y @ np.roll(x, -1)))


def _body_in_camera(
    cam: CameraModel, dets: list[TagDetection], tags: dict[int, TagSpec]
) -> SeenBody | None:
    """A body's pose in one camera from all its tags there; None if no tag gives a pose.

    Start from the IPPE solutions (both, when ambiguous) of the largest tags, keeping
    the one that best explains all the corners (which settles a tag's planar
    ambiguity when the body shows several), then Levenberg-Marquardt on all corners.
    Not robust on its own: the pairwise averaging and the bundle adjustment reject
    what is wrong here.
    """
    dets = sorted(dets, key=lambda d: -_quad_area_px(d.corners_px))
    cands = []
    for d in dets[:SEED_TAGS]:
        t = tags[d.tag_id]
        v = estimate_tag_pose(cam.name, d.tag_id, d.corners_px, t.size_m, cam.K, cam.dist)
        if v is not None:
            cands.extend(T @ inv_T(t.T_body_tag) for T in v.candidates())
    if not cands:
        return None
    ids = np.array([d.tag_id for d in dets])
    pts = np.array(
        [transform_points(tags[i].T_body_tag, tag_corners_tag(tags[i].size_m)) for i in ids]
    )
    px = np.array([d.corners_px for d in dets])
    obj, img = pts.reshape(-1, 3), px.reshape(-1, 2)
    costs = [_huber_cost(_project_cam(cam, transform_points(T, obj)) - img) for T in cands]
    best = int(np.argmin(costs))
    T = cands[best]
    if len(dets) > 1:
        r, t = T_to_rvec_tvec(T)
        r, t = cv2.solvePnPRefineLM(
            obj, img, cam.K, cam.dist, r.reshape(3, 1), t.reshape(3, 1), _LM_CRITERIA
        )
        T = rvec_tvec_to_T(r, t)
    return SeenBody(T, tuple(cands[:best] + cands[best + 1 :]), ids, pts, px)


def _huber_cost(r: np.ndarray, k: float = HUBER_PX) -> float:
    """Huber cost of corner residuals (..., 2), each corner's error as one value."""
    e = np.linalg.norm(r, axis=-1)
    return float(np.sum(np.where(e <= k, 0.5 * e**2, k * (e - 0.5 * k))))


Views = dict[tuple[int, str], dict[int, SeenBody]]  # (frame, body) -> camera index -> seen


def per_camera_body_poses(rig: Rig, detections: Iterable[FrameDetections]) -> tuple[Views, list]:
    """Every body's pose in every camera and frame that sees it, from that camera alone."""
    names = {c.name: i for i, c in enumerate(rig.cameras)}
    tag_index = rig.tag_index()
    tags = {tid: t for tid, (_, t) in tag_index.items()}
    out: Views = {}
    unknown: set[str] = set()
    for fd in detections:
        for cam_name, dets in fd.cameras.items():
            if cam_name not in names:
                unknown.add(cam_name)
                continue
            cam = rig.cameras[names[cam_name]]
            by_body: dict[str, list[TagDetection]] = {}
            for d in dets:
                if d.tag_id in tag_index:
                    by_body.setdefault(tag_index[d.tag_id][0], []).append(d)
            for body, ds in by_body.items():
                seen = _body_in_camera(cam, ds, tags)
                if seen is not None:
                    out.setdefault((fd.frame, body), {})[names[cam_name]] = seen
    warnings = (
        [f"detections of cameras not in the rig ignored: {sorted(unknown)}"] if unknown else []
    )
    return out, warnings


def linked_pairs(
    samples: Mapping[tuple[int, int], Sequence[np.ndarray]],
) -> dict[tuple[int, int], tuple[np.ndarray, int]]:
    """The pairs whose relative-pose samples agree in at least ``MIN_SHARED_VIEWS``:
    ``(a, b)`` -> (robust mean ``T_a_b``, inliers), and ``(b, a)`` with its inverse. The
    links of a co-visibility graph, of cameras (``spanning_tree``) or tags (``layout``)."""
    edges: dict[tuple[int, int], tuple[np.ndarray, int]] = {}
    for (a, b), Ts in samples.items():
        if len(Ts) >= MIN_SHARED_VIEWS:
            T_ab, n_in = robust_mean_pose(np.array(Ts))
            if n_in >= MIN_SHARED_VIEWS:
                edges[(a, b)] = (T_ab, n_in)
                edges[(b, a)] = (inv_T(T_ab), n_in)
    return edges


def spanning_tree(
    rig: Rig, views: Views, require_all: bool = True
) -> tuple[list[np.ndarray | None], list[tuple[int, int]]]:
    """Initial ``T_cam0_camk`` chained along a maximum spanning tree of co-visibility.

    ``require_all=False`` leaves the cameras it cannot reach as None instead of raising
    (layout learning places them later, through the tags it learns).
    """
    C = len(rig.cameras)
    names = rig.camera_names
    seen = np.zeros(C, int)
    samples: dict[tuple[int, int], list[np.ndarray]] = {}
    for per_cam in views.values():
        for a in per_cam:
            seen[a] += 1
        ids = sorted(per_cam)
        for i, a in enumerate(ids):
            for b in ids[i + 1 :]:
                samples.setdefault((a, b), []).append(
                    per_cam[a].T_cam_body @ inv_T(per_cam[b].T_cam_body)
                )
    for k in range(C):
        if seen[k] == 0 and require_all:
            raise ExtrinsicsError(
                f"{names[k]}: no tag of the rig was detected in any frame searched; "
                "its pose cannot be estimated (does it see the head?)"
            )
    edges = linked_pairs(samples)
    T_0k: list[np.ndarray | None] = [np.eye(4)] + [None] * (C - 1)
    tree: list[tuple[int, int]] = []
    while True:  # Prim: add the best-supported link from the placed cameras to a new one
        best = max(
            (
                (n, a, b)
                for (a, b), (_, n) in edges.items()
                if T_0k[a] is not None and T_0k[b] is None
            ),
            default=None,
        )
        if best is None:
            break
        _, a, b = best
        T_0k[b] = T_0k[a] @ edges[(a, b)][0]
        tree.append((a, b))
    missing = [k for k in range(C) if T_0k[k] is None]
    if not require_all:
        return T_0k, tree
    if missing:
        placed = [k for k in range(C) if T_0k[k] is not None]
        # cam0 is the odd one out only when the cameras it cannot reach see each other.
        if placed == [0] and any(a in missing and b in missing for a, b in edges):
            k, others = 0, missing
        else:
            k, others = missing[0], placed
        shared = max(
            (len(Ts) for (a, b), Ts in samples.items() if k in (a, b) and a + b - k in others),
            default=0,
        )
        raise ExtrinsicsError(
            f"{names[k]}: never sees a tagged body together with "
            f"{', '.join(names[j] for j in others)} (in {shared} frames, needs "
            f"{MIN_SHARED_VIEWS}); its pose cannot be estimated"
        )
    return [T for T in T_0k if T is not None], tree


def build_bundle(
    rig: Rig, views: Views, T_world_cam: list[np.ndarray], min_cams: int
) -> tuple[np.ndarray, Observations, list[tuple[int, str]]]:
    """Initial (frame, body) poses and the tag views of every body seen by ``min_cams`` cameras.

    Each (frame, body) starts from the single-camera estimate (or IPPE alternative),
    mapped to the world, that best explains the corners in all cameras: this settles
    a lone tag's planar ambiguity by the other views.
    """
    T_cw = [inv_T(T) for T in T_world_cam]
    keys, T_wb0 = [], []
    cam_i, pose_i, pts, px, tag_ids = [], [], [], [], []
    for key in sorted(views):
        per_cam = views[key]
        if len(per_cam) < min_cams:
            continue
        cands = np.array(
            [
                T_world_cam[k] @ T
                for k, s in per_cam.items()
                for T in (s.T_cam_body, *s.alternatives)
            ]
        )  # (B, 4, 4)
        costs = np.zeros(len(cands))
        for c, s in per_cam.items():
            T = T_cw[c] @ cands  # (B, 4, 4) T_cam_body of every candidate
            p_cam = np.einsum("bij,nj->bni", T[:, :3, :3], s.pts_body.reshape(-1, 3))
            uv = _project_cam(rig.cameras[c], p_cam + T[:, None, :3, 3])
            costs += [_huber_cost(r) for r in uv - s.corners_px.reshape(-1, 2)]
        p = len(keys)
        keys.append(key)
        T_wb0.append(cands[int(np.argmin(costs))])
        for c, s in per_cam.items():
            n = len(s.tag_ids)
            cam_i.append(np.full(n, c))
            pose_i.append(np.full(n, p))
            pts.append(s.pts_body)
            px.append(s.corners_px)
            tag_ids.append(s.tag_ids)
    cam = np.concatenate(cam_i)
    order = np.argsort(cam, kind="stable")
    obs = Observations(
        cam[order],
        np.concatenate(pose_i)[order],
        np.concatenate(pts)[order],
        np.concatenate(px)[order],
        np.concatenate(tag_ids)[order],
    )
    return np.array(T_wb0), obs, keys


def _inliers(obs: Observations, r: np.ndarray) -> np.ndarray:
    """Tag views to keep: all but, per (frame, body), the worst one beyond the outlier limit.

    One bad view (a tag half hidden by a hand) drags its pose, so its partners in
    other cameras look bad too; dropping only the worst per pose and re-solving
    keeps them.
    """
    view_rms = np.sqrt(np.mean(np.sum(r**2, axis=-1), axis=-1))
    limit = max(OUTLIER_MIN_PX, OUTLIER_FACTOR * float(np.median(view_rms)))
    keep = np.ones(len(view_rms), bool)
    for i in np.argsort(-view_rms):
        if view_rms[i] <= limit:
            break
        if np.all(keep[obs.pose == obs.pose[i]]):
            keep[i] = False
    return keep


def reindex_poses(
    obs: Observations, T_wb: np.ndarray, keys: list
) -> tuple[Observations, np.ndarray, list]:
    """Drop poses left without observations, so every BA column is constrained."""
    used = np.unique(obs.pose)
    remap = np.full(len(T_wb), -1)
    remap[used] = np.arange(len(used))
    return obs.with_pose_index(remap[obs.pose]), T_wb[used], [keys[i] for i in used]


def orthonormal(T: np.ndarray) -> np.ndarray:
    U, _, Vt = np.linalg.svd(T[:3, :3])
    return make_T(U @ Vt, T[:3, 3])
