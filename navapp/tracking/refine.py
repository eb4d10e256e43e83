"""Edge-based refinement of one tag's pose: every black/white edge of the tag, not 4 corners.

Four corners constrain a small tag's pose weakly: its depth and tilt rest on a
few tenths of a pixel. The tag's own pattern offers dozens of straight edges
(the black square's outline and every boundary between data cells). Here each
edge is sampled, the image is searched along the projected edge normal for the
gradient peak, and the pose is fitted to all of them at once.

One extra parameter, a uniform edge shift ``shift_px`` (along the normal from
black to white), absorbs what blurs a tag's edges symmetrically out of place:
an exposure that clips the white (black areas shrink), ink bleed, a soft
threshold. Corner detectors read such a shift as a smaller or larger tag, i.e.
as a depth error of 1 to 2 mm at half a metre; with interior edges, whose white
side lies inward, a shift and a change of scale are told apart.
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import lru_cache

import cv2
import numpy as np

from navapp.geometry import (
    make_T,
    project_cam_points_with_jacobian,
    project_points,
    so3_exp,
    tag_corners_tag,
)
from navapp.tracking.tag_pose import TagView, paper_sigma

CELLS = 10  # tag36h11 drawn with its white margin: 10 x 10 cells, black square = 8 cells
PROFILE_HALF_PX = 3.0
PROFILE_STEP_PX = 0.25
CENTROID_HALF_PX = 1.75  # the slope of a step blurred by ~1 px lies within this
MIN_CELL_PX = 4.0  # below this a cell is too small for its edges to be measured
ITERATIONS = 3
MIN_STEP_DN = 20.0  # an edge fainter than this (grey levels) is not measured
# The refined pose replaces the detector's only where the refinement measured an edge
# shift at least this large (px, black to white): clipped whites or ink bleed, which bias
# corners by up to millimetres (0.77 mm at 1.4x exposure, tests/test_refine.py). On clean
# images the shift is under 0.01 px and AprilTag 3.4's corners are the better estimate
# (0.04 mm against the edge fit's 0.15 mm 5 cm behind the tag; on the independent
# renderer 0.07 against 0.25 mm at the coil's +20 mm point). On the earlier `paper` preset (the
# rig of OBLIQUE_CAMERAS) the views with shifts under 0.03 px had better corners, those above
# 0.06 px a better fit;
# in the tracker 0.06 gave the better median there (+20 mm point 0.035 mm against 0.063).
MIN_SHIFT_PX = 0.06
MAX_EDGE_RMS_PX = 0.3  # worse fits (dark, noisy, blurred tags) keep the detector's corners
MAX_CORNER_MOVE_PX = 1.0
SAMPLES_PER_INDEPENDENT = 3.0
CORNER_SIGMA_FLOOR_PX = 0.025  # what a refined view's 4 virtual corners are worth, at best


@dataclass(frozen=True)
class EdgeModel:
    """Edge samples of one tag in units of the black square's edge (multiply by size_m)."""

    points: np.ndarray  # (n, 3) on the tag plane, z = 0
    normals: np.ndarray  # (n, 3) in-plane unit normals, from the black side to the white side
    bits: np.ndarray  # (10, 10) 1 = white, row 0 at the top of the printed image (y = +)


@lru_cache(maxsize=64)
def edge_model(tag_id: int) -> EdgeModel:
    """Sample points on every black/white cell boundary except the margin's outer edge.

    Samples sit at 1/4, 1/2 and 3/4 of each unit boundary, but the end samples are
    dropped where the boundary meets a corner of the pattern (there blur pulls the
    gradient peak sideways).
    """
    dictionary = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11)
    inner = dictionary.generateImageMarker(int(tag_id), 8)
    bits = np.ones((CELLS, CELLS), dtype=np.int8)
    bits[1:9, 1:9] = (inner > 127).astype(np.int8)
    cell = 1.0 / 8.0  # in units of the black square's edge
    pts, nrm = [], []

    def xy(col: float, row: float) -> tuple[float, float]:
        # column/row edges (0..10) to tag coordinates: x right, y up, centre at 0
        return (col - CELLS / 2) * cell, (CELLS / 2 - row) * cell

    for r in range(CELLS):
        for c in range(CELLS - 1):  # vertical boundary between (r, c) and (r, c + 1)
            a, b = bits[r, c], bits[r, c + 1]
            if a == b:
                continue
            n = (1.0, 0.0) if a == 0 else (-1.0, 0.0)  # towards the white cell
            for s in _samples(bits, r, c, vertical=True):
                pts.append(xy(c + 1, r + s))
                nrm.append(n)
    for r in range(CELLS - 1):
        for c in range(CELLS):  # horizontal boundary between (r, c) and (r + 1, c)
            a, b = bits[r, c], bits[r + 1, c]
            if a == b:
                continue
            n = (0.0, -1.0) if a == 0 else (0.0, 1.0)  # rows grow downwards, y upwards
            for s in _samples(bits, r, c, vertical=False):
                pts.append(xy(c + s, r + 1))
                nrm.append(n)
    p = np.array(pts)
    n = np.array(nrm)
    return EdgeModel(
        np.column_stack([p, np.zeros(len(p))]), np.column_stack([n, np.zeros(len(n))]), bits
    )


def _samples(bits: np.ndarray, r: int, c: int, vertical: bool) -> list[float]:
    """Positions along a unit boundary, keeping the ends only where the edge runs straight on."""

    def same_edge(r2: int, c2: int) -> bool:
        if vertical:
            if not 0 <= r2 < CELLS:
                return False
            return bits[r2, c2] == bits[r, c] and bits[r2, c2 + 1] == bits[r, c + 1]
        if not 0 <= c2 < CELLS:
            return False
        return bits[r2, c2] == bits[r, c] and bits[r2 + 1, c2] == bits[r + 1, c]

    before = same_edge(r - 1, c) if vertical else same_edge(r, c - 1)
    after = same_edge(r + 1, c) if vertical else same_edge(r, c + 1)
    out = [0.5]
    if before:
        out.append(0.2)
    if after:
        out.append(0.8)
    return out


@dataclass(frozen=True)
class RefinedTag:
    T_cam_tag: np.ndarray
    shift_px: float
    edge_rms_px: float  # RMS of the edge residuals after the fit
    n_edges: int
    corner_sigma_px: float  # the 4-corner noise that would give this fit's precision


def _median(x: np.ndarray) -> float:
    k = len(x) // 2
    return float(np.partition(x, k)[k])


def _profiles(gray: np.ndarray, uv: np.ndarray, m: np.ndarray, offsets: np.ndarray):
    pts = uv[:, None, :] + offsets[None, :, None] * m[:, None, :]
    mx = pts[..., 0].astype(np.float32)
    my = pts[..., 1].astype(np.float32)
    return cv2.remap(gray, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE).astype(
        np.float64
    )


def _peaks(prof: np.ndarray, offsets: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Position of the strongest rising step (dark to bright) and its strength (max slope).

    The centroid of the slope over the step is the edge of a symmetrically blurred
    step whatever the sampling phase (a parabola through the top three slopes is
    biased by up to a tenth of a pixel, and the bias does not average out).
    """
    d = prof[:, 2:] - prof[:, :-2]  # slope at offsets[1:-1]
    t = offsets[1:-1]
    k = np.argmax(d, axis=1)
    peak = d[np.arange(len(d)), k]
    half = int(round(CENTROID_HALF_PX / PROFILE_STEP_PX))
    idx = np.clip(k[:, None] + np.arange(-half, half + 1)[None, :], 0, d.shape[1] - 1)
    dw = np.take_along_axis(d, idx, axis=1)
    wgt = np.clip(dw - 0.1 * peak[:, None], 0.0, None)
    pos = np.sum(wgt * t[idx], axis=1) / np.maximum(np.sum(wgt, axis=1), 1e-9)
    return pos, peak / (2 * PROFILE_STEP_PX)


def refine_tag(
    gray: np.ndarray,
    view: TagView,
    size_m: float,
    K: np.ndarray,
    dist: np.ndarray,
) -> RefinedTag | None:
    """Refine ``view.T_cam_tag`` on the tag's edges; None if the tag is too small or unclear."""
    model = edge_model(view.tag_id)
    P = model.points * size_m
    N = model.normals
    T = view.T_cam_tag.copy()
    shift = 0.0
    offsets = np.arange(-PROFILE_HALF_PX, PROFILE_HALF_PX + 1e-9, PROFILE_STEP_PX)
    h, w = gray.shape
    for it in range(ITERATIONS):
        uv, J_all = _project_with_jacobian(K, dist, T, P)
        step_m = 0.25 * size_m / 8.0
        uv_n = project_points(K, dist, T, P + step_m * N)
        m = uv_n - uv
        m_len = np.linalg.norm(m, axis=1)
        if 4.0 * float(m_len.mean()) < MIN_CELL_PX:
            return None
        m /= m_len[:, None]
        if it == 0 and not _pattern_matches(gray, model, T, size_m, K, dist):
            return None
        inside = (uv[:, 0] > 3) & (uv[:, 1] > 3) & (uv[:, 0] < w - 4) & (uv[:, 1] < h - 4)
        prof = _profiles(gray, uv, m, offsets)
        pos, strength = _peaks(prof, offsets)
        step = prof[:, -1] - prof[:, 0]  # local dark-to-bright step across the edge
        ok = (
            inside
            & (step > MIN_STEP_DN)
            & (strength > 0.2 * step)
            & (np.abs(pos) < PROFILE_HALF_PX - 0.5)
        )
        if ok.sum() < 24:
            return None
        # Residual: measured offset minus the offset the pose change and the shift predict.
        J = np.einsum("ni,nij->nj", m[ok], J_all[ok])
        A = np.column_stack([J, np.ones(ok.sum())])
        e = pos[ok] - shift
        # Huber re-weighting keeps a stray gradient (glare, an occluder's edge) from pulling.
        for _ in range(2):
            s = 1.4826 * _median(np.abs(e - _median(e))) + 1e-3
            wgt = np.minimum(1.0, 2.0 * s / np.maximum(np.abs(e), 1e-9))
            H = A.T @ (wgt[:, None] * A)
            x = np.linalg.solve(H + 1e-9 * np.eye(7), A.T @ (wgt * (pos[ok])))
            e = pos[ok] - A @ x
        dpose, shift = x[:6], float(x[6])
        T = T @ make_T(so3_exp(dpose[:3]), dpose[3:])
        if np.abs(dpose).max() < 1e-7:
            break
    rms = float(np.sqrt(np.mean(e**2)))
    n = int(ok.sum())
    if rms > MAX_EDGE_RMS_PX or abs(shift) > 1.0:
        return None
    # The fit may correct the detector's corners by a clipped white's few tenths of a
    # pixel, not move them further: beyond that the edges, not the corners, are suspect.
    corners = tag_corners_tag(size_m)
    moved = project_points(K, dist, T, corners) - project_points(K, dist, view.T_cam_tag, corners)
    if np.max(np.linalg.norm(moved, axis=1)) > MAX_CORNER_MOVE_PX:
        return None
    # Samples along one edge share its blur and compression errors: count about one
    # independent measurement per three samples, and never claim better than the floor.
    corner_sigma = max(rms * np.sqrt(8.0 / (n / SAMPLES_PER_INDEPENDENT)), CORNER_SIGMA_FLOOR_PX)
    return RefinedTag(T, shift, rms, n, corner_sigma)


def _pattern_matches(gray, model: EdgeModel, T, size_m, K, dist) -> bool:
    """The data cells under the current pose must show the model's bits (else do nothing)."""
    rows, cols = np.mgrid[1:9, 1:9]
    cell = size_m / 8.0
    centres = np.column_stack(
        [((cols - 4.5) * cell).ravel(), ((4.5 - rows) * cell).ravel(), np.zeros(64)]
    )
    uv = project_points(K, dist, T, centres).astype(np.float32)
    vals = cv2.remap(gray, uv[:, 0:1], uv[:, 1:2], cv2.INTER_LINEAR).ravel().astype(float)
    bits = model.bits[1:9, 1:9].ravel()
    if bits.min() == bits.max():
        return True
    return float(np.corrcoef(vals, bits)[0, 1]) > 0.8


def _project_with_jacobian(K, dist, T_cam_tag, P_tag) -> tuple[np.ndarray, np.ndarray]:
    """Pixels (n, 2) and d(pixel)/d(right perturbation [w, v]) (n, 2, 6) of tag points."""
    n = len(P_tag)
    R = T_cam_tag[:3, :3]
    p_cam = P_tag @ R.T + T_cam_tag[:3, 3]
    uv, J_pc = project_cam_points_with_jacobian(K[0, 0], K[1, 1], K[0, 2], K[1, 2], dist, p_cam)
    # R (w x p): columns R (e_k x p); tag points have z = 0.
    x, y = P_tag[:, 0], P_tag[:, 1]
    z0 = np.zeros(n)
    cross = np.stack(
        [np.stack([z0, z0, y], -1), np.stack([z0, z0, -x], -1), np.stack([-y, x, z0], -1)], 1
    )  # (n, 3 [k], 3)
    d_rot = np.einsum("ij,nkj->nik", R, cross)
    return uv, np.concatenate([J_pc @ d_rot, np.broadcast_to(J_pc @ R, (n, 2, 3))], axis=2)


def refined_view(view: TagView, r: RefinedTag, size_m: float, K, dist) -> TagView:
    """The view with the corners the refined pose implies (the detector's are replaced)."""
    corners = project_points(K, dist, r.T_cam_tag, tag_corners_tag(size_m))
    sigma, sd = paper_sigma(r.T_cam_tag, view.reproj_error_px, float(K[0, 0]))
    return TagView(
        view.camera,
        view.tag_id,
        corners,
        r.T_cam_tag,
        view.reproj_error_px,
        None,
        view.alt_error_px,
        sigma,
        sd,
        corner_sigma_px=r.corner_sigma_px,
    )


def refine_view(image: np.ndarray, view: TagView, size_m: float, K, dist) -> TagView:
    """The refined view where the edges show a shift (``MIN_SHIFT_PX``), else ``view``."""
    r = refine_tag(image, view, size_m, K, dist)
    if r is None or abs(r.shift_px) < MIN_SHIFT_PX:
        return view
    return refined_view(view, r, size_m, K, dist)
