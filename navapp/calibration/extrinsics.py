"""Camera extrinsics from the tagged bodies themselves, for rigs whose rig.json has no T_world_cam.

The head (and the coil, and any other tagged body) is a calibration object of
known geometry: every frame in which two cameras see the same body ties their
poses together. The work is split so that a live app can feed its own
detections instead of a recording:

1. ``collect_detections`` (a recording) or ``detect_frame_set`` (a live frame
   set): full-frame detection, each tag's corners then taken from its
   edge-refined pose as the tracker does; over a recording, frames spread over
   it, in threads (OpenCV and the AprilTag library release the GIL).
2. ``solve_extrinsics``: per frame and camera, each body's pose in that camera
   (IPPE of its largest tags, then Levenberg-Marquardt on all its corners: a
   small solver, several times faster here than ``fuse_joint`` with the camera at the
   origin); per camera pair, a robust mean of the relative poses that shared
   bodies imply; camera poses chained from cam0 along a maximum spanning tree of
   the co-visibility graph; then a bundle adjustment (scipy ``least_squares``,
   sparse finite-difference Jacobian, Huber loss) of every camera pose (cam0
   fixed) and one pose per (frame, body) seen by two cameras, over the
   reprojection error of every corner of every tag; tag views that the adjusted
   model cannot explain are dropped and the adjustment repeated.

World = the rig's first camera ("cam0"): ``T_world_cam0`` is the identity, so
``T_world_camk`` is ``T_cam0_camk``. The tag sizes fix the scale.
"""

from __future__ import annotations

import os
import time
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
    tag_corners_tag,
    transform_points,
)
from navapp.recording import FrameError, FrameInfo, Recording
from navapp.tracking.detect import TagDetection, TagDetector, make_detector
from navapp.tracking.refine import refine_tag, refined_view
from navapp.tracking.tag_pose import estimate_tag_pose
from navapp.workers import shared_pool

MIN_SHARED_VIEWS = 3  # (frame, body) co-observations that link two cameras in the graph
HUBER_PX = 1.0  # bundle adjustment: residuals beyond this (px) get linear weight
OUTLIER_MIN_PX = 0.5  # a tag view is dropped if its RMS exceeds this...
OUTLIER_FACTOR = 6.0  # ...and this multiple of the median tag-view RMS
OUTLIER_ROUNDS = 4
SEED_TAGS = 2  # per body and camera, the largest tags whose IPPE poses seed its pose
ROT_INLIER_MIN_RAD = np.radians(2.0)  # relative-pose samples closer than this are inliers
TRANS_INLIER_MIN_M = 0.01
HIGH_RESIDUAL_PX = 1.0  # a BA residual above this is reported: a model error, not noise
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

    The tracker refines sparsely seen bodies on every black/white edge of their tags
    (``tracking.refine``); calibrating on the raw corners would leave their bias
    (a few hundredths of a pixel, the same in every frame) in the camera poses.
    A tag whose refinement fails keeps the detector's corners.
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
) -> list[FrameDetections]:
    """Decode, detect and refine (full frame) every camera's image of frames spread over ``rec``."""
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

    results = list(shared_pool(workers or os.cpu_count() or 1).map(work, tasks))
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
) -> ExtrinsicsResult:
    """Camera poses (world = cam0) of a recording whose rig lacks them; see the module doc.

    ``refine=False`` skips the edge refinement of the corners: about a third faster,
    and camera poses biased by the detector's corners (sub-millimetre here).
    """
    rig = rig or rec.rig
    t0 = time.perf_counter()
    dets = collect_detections(rec, rig, detector, max_frames, workers, refine)
    t_detect = time.perf_counter() - t0
    res = solve_extrinsics(rig, dets, huber_px=huber_px)
    warnings = tuple(rec.warnings) + tuple(e for d in dets for e in d.errors.values())
    return replace(
        res,
        timings_s={"detect": t_detect, **res.timings_s},
        warnings=warnings + res.warnings,
    )


# ----------------------------------------------------------------------------- solver


@dataclass
class _Obs:
    """Tag views for the bundle adjustment, sorted by camera; shapes in comments."""

    cam: np.ndarray  # (M,) camera index
    pose: np.ndarray  # (M,) index into the (frame, body) poses
    pts_body: np.ndarray  # (M, 4, 3) tag corners in the body frame (fixed layouts)
    px: np.ndarray  # (M, 4, 2) detected corners
    tag: np.ndarray  # (M,) tag id
    learned: np.ndarray | None = None  # (M,) index of the view's learned T_body_tag, or -1
    pts_tag: np.ndarray | None = None  # (M, 4, 3) tag corners in the tag frame

    def take(self, keep: np.ndarray) -> _Obs:
        return _Obs(
            self.cam[keep],
            self.pose[keep],
            self.pts_body[keep],
            self.px[keep],
            self.tag[keep],
            None if self.learned is None else self.learned[keep],
            None if self.pts_tag is None else self.pts_tag[keep],
        )

    def with_pose_index(self, pose: np.ndarray) -> _Obs:
        return replace(self, pose=pose)


def _exp_batch(d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotations (n, 3, 3) and translations (n, 3) of ``make_T(so3_exp(w), v)`` for d = [w, v]."""
    w = d[:, :3]
    theta2 = np.sum(w * w, axis=1)
    theta = np.sqrt(theta2)
    small = theta < 1e-6
    th = np.where(small, 1.0, theta)
    a = np.where(small, 1.0 - theta2 / 6.0, np.sin(th) / th)
    b = np.where(small, 0.5 - theta2 / 24.0, (1.0 - np.cos(th)) / (th * th))
    K = np.zeros((len(d), 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -w[:, 2], w[:, 1], -w[:, 0]
    K[:, 1, 0], K[:, 2, 0], K[:, 2, 1] = w[:, 2], -w[:, 1], w[:, 0]
    R = np.eye(3) + a[:, None, None] * K + b[:, None, None] * _bmm(K, K)
    return R, d[:, 3:].copy()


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
        obs: _Obs,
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
class _Adjusted:
    """The outcome of ``adjust_bundle``: poses, learned tags, surviving views, residuals."""

    T_world_cam: np.ndarray  # (C, 4, 4)
    T_world_body: np.ndarray  # (P, 4, 4)
    T_body_tag: np.ndarray  # (L, 4, 4)
    obs: _Obs
    keys: list[tuple[int, str]]  # (frame, body) of each pose
    residuals: np.ndarray  # (M, 4, 2)
    initial_rms_px: float
    n_rejected: int
    camera_cov: np.ndarray  # (C, 6, 6) of each camera's [w, v] (camera frame; cam0 zero)


def adjust_bundle(
    cams: Sequence[CameraModel],
    T_world_cam: np.ndarray,
    T_world_body: np.ndarray,
    obs: _Obs,
    keys: list[tuple[int, str]],
    huber_px: float = HUBER_PX,
    T_body_tag: np.ndarray | None = None,
    fix_cameras: bool = False,
    covariance: bool = False,
) -> _Adjusted:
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
        obs, T_world_body, keys = _reindex_poses(obs.take(keep), T_world_body, keys)
    cov = prob.camera_covariance(x) if covariance else np.zeros((len(cams), 6, 6))
    return _Adjusted(T_world_cam, T_world_body, T_bt, obs, keys, r, initial_rms, n_rejected, cov)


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


def _robust_mean_pose(Ts: np.ndarray) -> tuple[np.ndarray, int]:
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


class _Seen(NamedTuple):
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
) -> _Seen | None:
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
    return _Seen(T, tuple(cands[:best] + cands[best + 1 :]), ids, pts, px)


def _huber_cost(r: np.ndarray, k: float = HUBER_PX) -> float:
    """Huber cost of corner residuals (..., 2), each corner's error as one value."""
    e = np.linalg.norm(r, axis=-1)
    return float(np.sum(np.where(e <= k, 0.5 * e**2, k * (e - 0.5 * k))))


_Views = dict[tuple[int, str], dict[int, _Seen]]  # (frame, body) -> camera index -> seen


def _per_camera_body_poses(rig: Rig, detections: Iterable[FrameDetections]) -> tuple[_Views, list]:
    """Every body's pose in every camera and frame that sees it, from that camera alone."""
    names = {c.name: i for i, c in enumerate(rig.cameras)}
    tag_index = rig.tag_index()
    tags = {tid: t for tid, (_, t) in tag_index.items()}
    out: _Views = {}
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


def _spanning_tree(
    rig: Rig, views: _Views, require_all: bool = True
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
    edges: dict[tuple[int, int], tuple[np.ndarray, int]] = {}
    for (a, b), Ts in samples.items():
        if len(Ts) >= MIN_SHARED_VIEWS:
            T_ab, n_in = _robust_mean_pose(np.array(Ts))
            if n_in >= MIN_SHARED_VIEWS:
                edges[(a, b)] = (T_ab, n_in)
                edges[(b, a)] = (inv_T(T_ab), n_in)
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


def _build_bundle(
    rig: Rig, views: _Views, T_world_cam: list[np.ndarray], min_cams: int
) -> tuple[np.ndarray, _Obs, list[tuple[int, str]]]:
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
    obs = _Obs(
        cam[order],
        np.concatenate(pose_i)[order],
        np.concatenate(pts)[order],
        np.concatenate(px)[order],
        np.concatenate(tag_ids)[order],
    )
    return np.array(T_wb0), obs, keys


def _inliers(obs: _Obs, r: np.ndarray) -> np.ndarray:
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


def _reindex_poses(obs: _Obs, T_wb: np.ndarray, keys: list) -> tuple[_Obs, np.ndarray, list]:
    """Drop poses left without observations, so every BA column is constrained."""
    used = np.unique(obs.pose)
    remap = np.full(len(T_wb), -1)
    remap[used] = np.arange(len(used))
    return obs.with_pose_index(remap[obs.pose]), T_wb[used], [keys[i] for i in used]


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
    views, warnings = _per_camera_body_poses(rig, detections)
    t1 = time.perf_counter()
    T_wc, tree = _spanning_tree(rig, views)
    T_wb, obs, keys = _build_bundle(rig, views, T_wc, min_cams=min(2, C))
    t2 = time.perf_counter()
    adj = adjust_bundle(rig.cameras, np.array(T_wc), T_wb, obs, keys, huber_px, covariance=True)
    T_wc_arr, obs, keys, r = adj.T_world_cam, adj.obs, adj.keys, adj.residuals
    t3 = time.perf_counter()
    T_wc_arr = np.array([_orthonormal(T) for T in T_wc_arr])  # cam0 stays the identity
    e2 = np.sum(r**2, axis=-1)  # (M, 4) squared corner errors
    per_cam = {
        n: float(np.sqrt(np.mean(e2[obs.cam == i]))) if np.any(obs.cam == i) else float("inf")
        for i, n in enumerate(names)
    }
    counts = {n: int(np.sum(obs.cam == i)) for i, n in enumerate(names)}
    cov = adj.camera_cov
    sigma_mm = {n: 1000 * float(np.sqrt(np.trace(cov[i, 3:, 3:]))) for i, n in enumerate(names)}
    sigma_deg = {
        n: float(np.degrees(np.sqrt(np.trace(cov[i, :3, :3])))) for i, n in enumerate(names)
    }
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


def _orthonormal(T: np.ndarray) -> np.ndarray:
    U, _, Vt = np.linalg.svd(T[:3, :3])
    return make_T(U @ Vt, T[:3, 3])


# ----------------------------------------------------------------------------- moved cameras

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
    views, _ = _per_camera_body_poses(rig, detections)
    T_rig = np.array([c.T_world_cam for c in rig.cameras])
    T_wb, obs, keys = _build_bundle(rig, views, list(T_rig), min_cams=min(2, len(names)))
    adj = adjust_bundle(rig.cameras, T_rig, T_wb, obs, keys, huber_px, fix_cameras=True)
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
        {n: _orthonormal(A @ T_now[i]) for i, n in enumerate(names) if moved[i]}
    )
    return ExtrinsicsCheck(out, now, updated)


def calibration_record(res: ExtrinsicsResult, source: str) -> dict:
    """What rig.json keeps of a calibration (under ``calibration.extrinsics``), for checks."""
    return {
        "source": source,
        "rms_px": round(res.rms_px, 4),
        "residual_px": {k: round(v, 4) for k, v in res.residual_px.items()},
        "frames": len(res.frames_used),
        "time": time.strftime("%Y-%m-%dT%H:%M:%S%z"),
    }
