"""Model-based tracking of a known tag under motion blur: fit its printed pattern to the image.

A coil moved quickly smears its tag over 8-22 px during a webcam's exposure; no detector
setting reads it (the quad's edges and the data bits are gone), yet the image still holds
the tag: we know its pattern exactly (tag36h11 bits with the one-cell white border as
printed), roughly where it is (the body's predicted pose) and roughly how it moves (the
body's twist). So instead of detecting, we render the pattern through a homography, blur
it along a straight image motion over the exposure and by the optics, and fit that render
to the pixels (Levenberg-Marquardt with Huber weights). Why not deblur and then detect:
deblurring a 20 px smear of a dim tag amplifies its noise, needs the smear exactly, and
leaves the detector the same problem (docs/design.md, *Smeared tags*).

Unknowns: the tag's four corners in undistorted pixels (an 8-DoF homography; the pose is
then the usual IPPE of those corners, ``tag_pose``) and the image motion of the tag during
the exposure (2), which the body's twist only seeds: a coil lost mid-move has a poorly
known velocity, while the smear measures its own length. Gain, offset and the brightness
around the printed square are solved linearly at every step (variable projection), so dim
light and vignetting cost nothing.

A fit is accepted only when it explains the pixels well (``MIN_NCC``) and clearly better
than the same geometry drawn with the pattern turned, shifted by one cell or of another id
(``MIN_NCC_GAP``): a smear of the wrong thing, or of the tag one cell off, must never pass.
Its corner sigma comes from the fit's Jacobian and residual, inflated for correlated pixels
and model error (``SIGMA_INFLATION``), so a blurred view weighs what it is worth.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from functools import lru_cache

import cv2
import numpy as np
from scipy.special import erf

from navapp.config import BodySpec, CameraModel, TagSpec
from navapp.geometry import (
    distort_normalized,
    inv_T,
    make_T,
    project_points,
    rotation_angle_rad,
    so3_exp,
    tag_corners_tag,
    undistort_pixels,
)
from navapp.tracking.refine import CELLS, edge_model
from navapp.tracking.tag_pose import TagView, estimate_tag_pose, paper_sigma, tag_normal_angle_deg

# A webcam indoors exposes for about a frame period's half to two thirds; only the first
# guess of the smear's length depends on it (the fit measures the smear).
DEFAULT_EXPOSURE_S = 0.02
PSF_SIGMA_PX = 1.0  # the optics' blur (plus JPEG's), a Gaussian, at the focus distance
TEXELS_PER_CELL = 12
TEXTURE_PAD_CELLS = 2
SEARCH_PX = 90  # the coarse search looks this far around the predicted tag
COARSE_BLUR_LENGTHS_PX = (10.0, 20.0)  # smears the coarse search tries besides the predicted
REFIT_BLUR_PX = 6.0  # a detected tag smeared this far is fitted again by its pattern
# A camera's exposure as its refits measure it: each measured smear against the predicted
# one moves it this share of the way (bounded: a short exposure still smears a fast tag).
EXPOSURE_LEARNING = 0.3
MIN_EXPOSURE_S, MAX_EXPOSURE_S = 0.001, 0.05
# While the learned exposure predicts no smear worth a refit, one in this many candidates
# (a tag whose smear the default exposure would predict) is fitted anyway, so a camera whose
# exposure grows (dimmer light, auto-exposure) is learned again.
EXPOSURE_PROBE_EVERY = 30
MIN_COARSE_NCC = 0.6  # the coarse search's best match must be this good (tags: 0.8-0.95)
MAX_FIT_MOVE_PX = 20.0  # the fit may move a corner this far from the coarse search's start
MAX_BLUR_PX = 40.0  # longer smears are not fitted
MAX_FACING_DEG = 82.0  # a tag predicted more edge-on than this is not fitted
MIN_TAG_PX = 24.0  # a tag smaller than this (its largest extent) is not fitted
MIN_CONTRAST_DN = 12.0  # printed black to white, after the gain fit
MIN_NCC = 0.85  # correlation of the fitted render with the pixels
MIN_NCC_GAP = 0.08  # ... and its lead over a turned, shifted or other-id pattern
OTHER_IDS = (11, 23, 37, 101, 211)  # patterns a fit must beat (any ids other than its own)
# Residuals of neighbouring pixels are correlated (optics, JPEG blocks, the smear itself)
# and the model is not the renderer: the Jacobian's corner sigma times this, at least
# ``MIN_CORNER_SIGMA_PX``, is what a fitted view claims.
SIGMA_INFLATION = 6.0
MIN_CORNER_SIGMA_PX = 0.25
MAX_CORNER_SIGMA_PX = 3.0  # a fit this loose is no view of the tag
# A view this many times less certain than the best of the same body is left out: the joint
# fit's outlier test weighs views in pixels, not by their sigma, and on `hard` it kept an
# oblique fit (5 px) against a frontal one (0.4 px) it disagreed with.
WEAK_VIEW_RATIO = 3.0
MAX_ITERATIONS = 8
MAX_SURROUND = 0.5  # fitted pixels owe at most this share to the tag's surround
FLOW_STEP_PX = 0.01  # corner step for the flow of the tag's points (ideal pixels)
SMEAR_STEP_PX = 0.1  # smear step for its forward differences (full-resolution pixels)


@dataclass(frozen=True)
class BlurFit:
    """A tag fitted to a blurred image."""

    tag_id: int
    corners_px: np.ndarray  # (4, 2) distorted pixels, OpenCV order and convention
    blur_px: np.ndarray  # (2,) image motion of the tag during the exposure
    ncc: float  # correlation of the fitted render with the pixels
    ncc_gap: float  # its lead over the best wrong pattern
    corner_sigma_px: float  # 1-sigma per corner coordinate, inflated
    contrast_dn: float  # printed white minus black, grey levels

    @property
    def accepted(self) -> bool:
        return (
            self.ncc >= MIN_NCC
            and self.ncc_gap >= MIN_NCC_GAP
            and self.contrast_dn >= MIN_CONTRAST_DN
            and self.corner_sigma_px <= MAX_CORNER_SIGMA_PX
        )


@lru_cache(maxsize=64)
def _texture(tag_id: int, turn: int = 0, shift: tuple[int, int] = (0, 0)) -> tuple:
    """Albedo (1 white, 0 black) and mask of the printed square (10 x 10 cells) as
    float32 texels, padded with zeros; ``turn``: quarter turns, ``shift``: cells (x, y)."""
    bits = edge_model(tag_id).bits.astype(np.float32)
    bits = np.rot90(bits, turn)
    if shift != (0, 0):
        inner = np.roll(bits[1:9, 1:9], (shift[1], shift[0]), axis=(0, 1))
        bits = bits.copy()
        bits[1:9, 1:9] = inner
    t = TEXELS_PER_CELL
    alb = np.kron(bits, np.ones((t, t), np.float32))
    pad = TEXTURE_PAD_CELLS * t
    alb = np.pad(alb, pad)
    mask = np.pad(np.ones((CELLS * t, CELLS * t), np.float32), pad)
    return np.ascontiguousarray(alb), np.ascontiguousarray(mask)


def _texture_corners() -> np.ndarray:
    """The black square's corners in texel coordinates (texel centres at integers)."""
    t, pad = TEXELS_PER_CELL, TEXTURE_PAD_CELLS * TEXELS_PER_CELL
    lo, hi = pad + t - 0.5, pad + 9 * t - 0.5
    return np.array([[lo, lo], [hi, lo], [hi, hi], [lo, hi]], np.float64)


def motion_kernel(blur_px: np.ndarray, sigma_px: float = PSF_SIGMA_PX) -> np.ndarray:
    """A straight smear of ``blur_px`` (its whole length, centred) convolved with a
    Gaussian: analytic (erf), so it varies smoothly with the smear."""
    d = np.asarray(blur_px, float)
    length = float(np.hypot(*d))
    half = int(math.ceil(length / 2 + 3.5 * sigma_px))
    y, x = np.mgrid[-half : half + 1, -half : half + 1].astype(np.float64)
    if length < 1e-3:
        k = np.exp(-(x * x + y * y) / (2 * sigma_px**2))
    else:
        ux, uy = d / length
        along, across = x * ux + y * uy, -x * uy + y * ux
        s = sigma_px * math.sqrt(2.0)
        k = np.exp(-(across**2) / (2 * sigma_px**2)) * (
            erf((along + length / 2) / s) - erf((along - length / 2) / s)
        )
    return (k / k.sum()).astype(np.float32)


class _Model:
    """The pixels of one window, downsampled by ``scale``, and the render of a tag over them.

    A smear of 8-22 px leaves nothing finer than a couple of pixels to fit: at half the
    resolution the render costs a quarter, and the corners stay in full-resolution pixels.
    """

    def __init__(
        self, gray: np.ndarray, box: tuple[int, int, int, int], cam: CameraModel, scale: int = 1
    ):
        x0, y0, x1, y1 = box
        x1 = x0 + (x1 - x0) // scale * scale
        y1 = y0 + (y1 - y0) // scale * scale
        self.box, self.scale = (x0, y0, x1, y1), scale
        patch = gray[y0:y1, x0:x1].astype(np.float32)
        if scale > 1:
            patch = cv2.resize(
                patch, ((x1 - x0) // scale, (y1 - y0) // scale), interpolation=cv2.INTER_AREA
            )
        self.pixels = patch
        self.shape = patch.shape
        h, w = self.shape
        off = (scale - 1) / 2.0  # a coarse pixel's centre in full-resolution pixels
        v, u = np.mgrid[0:h, 0:w]
        uv = np.column_stack([x0 + scale * u.ravel() + off, y0 + scale * v.ravel() + off])
        self.ideal_h = np.column_stack([_to_ideal(cam, uv), np.ones(len(uv))])
        # Per pixel, ideal pixels -> steps of this grid (the inverse of the lens' local
        # stretch, times 1/scale): how a move of the tag's image shows in this window.
        ideal = self.ideal_h[:, :2].reshape(h, w, 2)
        d_dv, d_du = np.gradient(ideal, axis=(0, 1))
        D = np.stack([d_du, d_dv], axis=-1).reshape(-1, 2, 2)  # columns: d ideal / d (u, v)
        self.grid_from_ideal = np.linalg.inv(D)
        # Area averaging blurs too; the optics' Gaussian shrinks with the pixels.
        self.psf_px = math.sqrt((PSF_SIGMA_PX / scale) ** 2 + (0.3 if scale > 1 else 0.0))

    def sharp(self, corners_ideal: np.ndarray, texture: tuple) -> tuple:
        """The pattern and its surround (1 outside the printed square) before any blur,
        and the texel coordinates (homogeneous, (n, 3)) of the window's pixels."""
        alb, mask = texture
        H = cv2.getPerspectiveTransform(
            corners_ideal.astype(np.float32), _texture_corners().astype(np.float32)
        )
        p = self.ideal_h @ H.T
        with np.errstate(divide="ignore", invalid="ignore"):
            mx = (p[:, 0] / p[:, 2]).reshape(self.shape).astype(np.float32)
            my = (p[:, 1] / p[:, 2]).reshape(self.shape).astype(np.float32)
        a = cv2.remap(alb, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
        o = 1.0 - cv2.remap(mask, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
        return a, o, p

    def smear(self, a: np.ndarray, o: np.ndarray, blur_px: np.ndarray) -> tuple:
        k = motion_kernel(np.asarray(blur_px) / self.scale, self.psf_px)
        return (
            cv2.filter2D(a, -1, k, borderType=cv2.BORDER_REPLICATE),
            cv2.filter2D(o, -1, k, borderType=cv2.BORDER_REPLICATE),
        )

    def layers(self, corners_ideal: np.ndarray, blur_px: np.ndarray, texture: tuple) -> tuple:
        """The blurred pattern and the blurred surround."""
        a, o, _ = self.sharp(corners_ideal, texture)
        return self.smear(a, o, blur_px)

    def jacobian(self, x: np.ndarray, start: np.ndarray, texture: tuple, where, coef):
        """d(residual)/d(4 corners, smear) at ``x``, (n, 10). The corners move the blurred
        render along the flow of its tag points (blur and a flow nearly constant over the
        kernel commute): no render per corner coordinate, so a step costs three renders
        instead of eleven. The smear's two columns are forward differences."""
        corners = start + x[:8].reshape(4, 2)
        a0, o0, t_h = self.sharp(corners, texture)
        a, o = self.smear(a0, o0, x[8:])
        m = coef[0] * a + coef[1] * o
        gv, gu = np.gradient(m)
        g = np.stack([gu.ravel(), gv.ravel()], axis=1)[where.ravel()]
        t_w = t_h[where.ravel()]
        x_w = self.ideal_h[where.ravel(), :2]
        J = np.empty((len(t_w), 10))
        tex = _texture_corners().astype(np.float32)
        for j in range(8):
            c2 = corners.copy()
            c2.flat[j] += FLOW_STEP_PX
            H2 = cv2.getPerspectiveTransform(c2.astype(np.float32), tex)
            q = t_w @ np.linalg.inv(H2).T
            flow = (q[:, :2] / q[:, 2:] - x_w) / FLOW_STEP_PX  # ideal px per corner px
            G = np.einsum("nij,nj->ni", self.grid_from_ideal[where.ravel()], flow)
            J[:, j] = np.sum(g * G, axis=1)  # the model moves with the flow: -dM, +dr
        for k in range(2):
            d = x[8:].copy()
            d[k] += SMEAR_STEP_PX
            a2, o2 = self.smear(a0, o0, d)
            J[:, 8 + k] = -((coef[0] * (a2 - a) + coef[1] * (o2 - o))[where]) / SMEAR_STEP_PX
        # The linear parameters are re-solved at every step: project their span out.
        X = np.column_stack([a[where], o[where], np.ones(len(t_w))]).astype(np.float64)
        return J - X @ (_inv3(X.T @ X + 1e-9 * np.eye(3)) @ (X.T @ J))

    def explain(self, a: np.ndarray, o: np.ndarray, where: np.ndarray) -> tuple:
        """Gain, surround and offset by linear least squares: (residual, coefficients)."""
        a, o = a[where].astype(np.float64), o[where].astype(np.float64)
        y = self.pixels[where].astype(np.float64)
        cols = (a, o, np.ones(len(y)))
        XtX = np.array([[float(u @ v) for v in cols] for u in cols]) + 1e-9 * np.eye(3)
        coef = _inv3(XtX) @ np.array([float(u @ y) for u in cols])
        return y - (coef[0] * a + coef[1] * o + coef[2]), coef

    def ncc(self, corners_ideal, blur_px, texture, where) -> float:
        a, o = self.layers(corners_ideal, blur_px, texture)
        r, _ = self.explain(a, o, where)
        var = float(np.var(self.pixels[where]))
        return float(np.sqrt(max(0.0, 1.0 - np.mean(r * r) / var))) if var > 0 else 0.0


def _inv3(A: np.ndarray) -> np.ndarray:
    """The inverse of a 3x3 matrix by its adjugate: LAPACK's call overhead dominates at
    this size (a least-squares call on the window's pixels took 55 ms, this 20 us)."""
    adj = np.array(
        [
            [
                A[1, 1] * A[2, 2] - A[1, 2] * A[2, 1],
                A[0, 2] * A[2, 1] - A[0, 1] * A[2, 2],
                A[0, 1] * A[1, 2] - A[0, 2] * A[1, 1],
            ],
            [
                A[1, 2] * A[2, 0] - A[1, 0] * A[2, 2],
                A[0, 0] * A[2, 2] - A[0, 2] * A[2, 0],
                A[0, 2] * A[1, 0] - A[0, 0] * A[1, 2],
            ],
            [
                A[1, 0] * A[2, 1] - A[1, 1] * A[2, 0],
                A[0, 1] * A[2, 0] - A[0, 0] * A[2, 1],
                A[0, 0] * A[1, 1] - A[0, 1] * A[1, 0],
            ],
        ]
    )
    det = float(A[0] @ adj[:, 0])
    return adj / det if abs(det) > 1e-12 else np.zeros((3, 3))


def _to_ideal(cam: CameraModel, px: np.ndarray) -> np.ndarray:
    """Undistorted ("ideal") pixel coordinates: the pinhole image of the same rays."""
    xy = undistort_pixels(cam.K, cam.dist, px)
    K = cam.K
    return np.column_stack([K[0, 0] * xy[:, 0] + K[0, 2], K[1, 1] * xy[:, 1] + K[1, 2]])


def _to_distorted(cam: CameraModel, ideal: np.ndarray) -> np.ndarray:
    K = cam.K
    xy = np.column_stack([(ideal[:, 0] - K[0, 2]) / K[0, 0], (ideal[:, 1] - K[1, 2]) / K[1, 1]])
    d = distort_normalized(xy, cam.dist) if len(cam.dist) else xy
    return np.column_stack([K[0, 0] * d[:, 0] + K[0, 2], K[1, 1] * d[:, 1] + K[1, 2]])


def _blur_hypotheses(blur_pred_px: np.ndarray) -> list[np.ndarray]:
    """Smears to try in the coarse search: the predicted one, and a fan of lengths and
    directions (a coil lost mid-move has a poorly known velocity; a smear's length is not
    found from none by the fit, whose kernel is even in it)."""
    out = [np.asarray(blur_pred_px, float)]
    for length in COARSE_BLUR_LENGTHS_PX:
        for deg in range(0, 180, 45):
            a = math.radians(deg)
            out.append(length * np.array([math.cos(a), math.sin(a)]))
    return out


def _coarse_start(gray, cam, corners_px, blur_pred_px, tag_id, scale):
    """The translation (px) and smear of the predicted tag that best match the image:
    the best normalised cross-correlation over ``SEARCH_PX`` and the smears to try."""
    lo, hi = corners_px.min(axis=0), corners_px.max(axis=0)
    m = int(math.ceil(max(COARSE_BLUR_LENGTHS_PX[-1], np.hypot(*blur_pred_px)) / 2 + 6))
    tb = (int(lo[0]) - m, int(lo[1]) - m, int(hi[0]) + m + 2, int(hi[1]) + m + 2)
    h, w = gray.shape
    if tb[0] < 0 or tb[1] < 0 or tb[2] > w or tb[3] > h:
        return None
    sb = (
        max(tb[0] - SEARCH_PX, 0),
        max(tb[1] - SEARCH_PX, 0),
        min(tb[2] + SEARCH_PX, w),
        min(tb[3] + SEARCH_PX, h),
    )
    img = gray[sb[1] : sb[3], sb[0] : sb[2]].astype(np.float32)
    if scale > 1:
        img = cv2.resize(
            img, (img.shape[1] // scale, img.shape[0] // scale), interpolation=cv2.INTER_AREA
        )
    tm = _Model(gray, tb, cam, scale)
    ideal = _to_ideal(cam, corners_px)
    best = None
    for blur in _blur_hypotheses(blur_pred_px):
        a, o = tm.layers(ideal, blur, _texture(tag_id))
        if img.shape[0] < a.shape[0] or img.shape[1] < a.shape[1]:
            return None
        # Matched where the printed square dominates: its surround (the coil, the room)
        # is unknown, and left in it drowns the pattern (0.28 against 0.95 at the truth).
        mask = (o < MAX_SURROUND).astype(np.float32)
        score = cv2.matchTemplate(img, a, cv2.TM_CCOEFF_NORMED, mask=mask)
        score = np.nan_to_num(score, nan=-1.0, posinf=-1.0, neginf=-1.0)
        _, top, _, (bx, by) = cv2.minMaxLoc(score)
        if best is None or top > best[0]:
            shift = np.array([sb[0] + scale * bx - tb[0], sb[1] + scale * by - tb[1]], float)
            best = (top, shift, blur)
    if best is None or best[0] < MIN_COARSE_NCC:
        return None  # nothing like the tag there (a hand, the coil's own body before it)
    return best[1], best[2]


def _huber_weights(r: np.ndarray, k: float) -> np.ndarray:
    a = np.abs(r)
    return np.where(a <= k, 1.0, k / np.maximum(a, 1e-12))


def _gauss_newton(residual, jacobian, x0: np.ndarray, k: float) -> tuple:
    """Levenberg-Marquardt with Huber weights; ``residual(x) -> (r, coef)``,
    ``jacobian(x, coef) -> J``. Returns the solution, its residual and its Jacobian."""
    x = x0.copy()
    r, coef = residual(x)
    lam = 1e-3
    J = jacobian(x, coef)
    for _ in range(MAX_ITERATIONS):
        w = _huber_weights(r, k)
        A = J.T @ (w[:, None] * J)
        g = J.T @ (w * r)
        cost = float(np.sum(w * r * r))
        improved = False
        for _ in range(6):
            step = -np.linalg.solve(A + lam * np.diag(np.diag(A) + 1e-9), g)
            r_new, coef_new = residual(x + step)
            w_new = _huber_weights(r_new, k)
            if float(np.sum(w_new * r_new * r_new)) < cost:
                x, r, coef = x + step, r_new, coef_new
                lam = max(lam / 3, 1e-6)
                improved = True
                break
            lam *= 4
        if not improved:
            break
        J = jacobian(x, coef)
        if np.max(np.abs(step)) < 0.03:
            break
    return x, r, J


def fit_blurred_tag(
    gray: np.ndarray,
    cam: CameraModel,
    tag_id: int,
    corners_pred_px: np.ndarray,
    blur_pred_px: np.ndarray,
    search: bool = True,
) -> BlurFit | None:
    """Fit the tag ``tag_id`` near its predicted corners (distorted px) and smear; None
    when it cannot be tried (too small, too near the image's edge, too long a smear).
    ``search``: first look for it around the prediction (else start right there)."""
    corners_pred_px = np.asarray(corners_pred_px, float)
    blur_pred_px = np.asarray(blur_pred_px, float)
    size = float(np.max(corners_pred_px.max(axis=0) - corners_pred_px.min(axis=0)))
    if size < MIN_TAG_PX or np.hypot(*blur_pred_px) > MAX_BLUR_PX:
        return None
    scale = 2 if size >= 2 * MIN_TAG_PX else 1
    shift = np.zeros(2)
    if search:
        coarse = _coarse_start(gray, cam, corners_pred_px, blur_pred_px, tag_id, scale)
        if coarse is None:
            return None
        shift, blur_pred_px = coarse
    start_px = corners_pred_px + shift
    lo, hi = start_px.min(axis=0), start_px.max(axis=0)
    blur_room = max(1.5 * float(np.hypot(*blur_pred_px)), 12.0)
    m = int(math.ceil(blur_room / 2 + size / 8 + 4 * PSF_SIGMA_PX + 8))
    box = (int(lo[0]) - m, int(lo[1]) - m, int(hi[0]) + m + 2, int(hi[1]) + m + 2)
    h, w = gray.shape
    if box[0] < 0 or box[1] < 0 or box[2] > w or box[3] > h:
        return None
    model = _Model(gray, box, cam, scale)
    start = _to_ideal(cam, start_px)
    texture = _texture(tag_id)
    # Fit where the tag's smeared image can reach, not over the whole window.
    reach = np.zeros(model.shape, np.uint8)
    quad = ((start_px - [box[0], box[1]]) / scale).astype(np.int32)
    cv2.fillConvexPoly(reach, quad, 1)
    grow = int(math.ceil((blur_room / 2 + size / 10 + 2) / scale))
    where = cv2.dilate(reach, np.ones((2 * grow + 1, 2 * grow + 1), np.uint8)) > 0
    # ...and mostly on the printed square: what lies around it (the coil, the room, a
    # hand) is no constant grey, so pixels it dominates are left out.
    _, o_start = model.layers(start, blur_pred_px, texture)
    where &= o_start < MAX_SURROUND

    def residual(x: np.ndarray) -> tuple:
        a, o = model.layers(start + x[:8].reshape(4, 2), x[8:], texture)
        return model.explain(a, o, where)

    def jacobian(x: np.ndarray, coef: np.ndarray) -> np.ndarray:
        return model.jacobian(x, start, texture, where, coef)

    x0 = np.concatenate([np.zeros(8), blur_pred_px])
    r0, _ = residual(x0)
    noise = 1.4826 * float(np.median(np.abs(r0 - np.median(r0)))) + 1.0
    x, r, J = _gauss_newton(residual, jacobian, x0, 2.0 * noise)
    corners_ideal = start + x[:8].reshape(4, 2)
    blur = x[8:]
    if np.hypot(*blur) > MAX_BLUR_PX or not _convex(corners_ideal):
        return None
    if np.max(np.abs(corners_ideal - start)) > MAX_FIT_MOVE_PX:
        return None  # the fit ran off: nothing like the tag where the search put it
    a, o = model.layers(corners_ideal, blur, texture)
    r, coef = model.explain(a, o, where)
    ncc = model.ncc(corners_ideal, blur, texture, where)
    rivals = [_texture(tag_id, turn) for turn in (1, 2, 3)]
    rivals += [_texture(tag_id, 0, s) for s in ((1, 0), (-1, 0), (0, 1), (0, -1))]
    rivals += [_texture(i) for i in OTHER_IDS if i != tag_id]
    best_rival = max(model.ncc(corners_ideal, blur, t, where) for t in rivals)
    # Corner covariance from the Jacobian (Gauss-Newton) and the residual's robust spread.
    s = 1.4826 * float(np.median(np.abs(r - np.median(r))))
    try:
        cov = s * s * np.linalg.inv(J.T @ J)[:8, :8]
        sigma = float(np.sqrt(max(np.linalg.eigvalsh(cov).max(), 0.0)))
    except np.linalg.LinAlgError:
        return None
    return BlurFit(
        tag_id,
        _to_distorted(cam, corners_ideal),
        blur,
        ncc,
        ncc - best_rival,
        max(SIGMA_INFLATION * sigma, MIN_CORNER_SIGMA_PX),
        float(coef[0]),
    )


def _convex(q: np.ndarray) -> bool:
    e = np.roll(q, -1, axis=0) - q
    cross = e[:, 0] * np.roll(e[:, 1], -1) - e[:, 1] * np.roll(e[:, 0], -1)
    return bool(np.all(cross > 0) or np.all(cross < 0))


def predicted_pose(T_world_body: np.ndarray, twist: np.ndarray | None, dt_s: float) -> np.ndarray:
    """The body ``dt_s`` after ``T_world_body`` at constant twist (body frame, [w, v])."""
    if twist is None:
        return T_world_body
    return T_world_body @ make_T(so3_exp(twist[:3] * dt_s), twist[3:] * dt_s)


def predicted_tag(
    cam: CameraModel,
    T_world_body: np.ndarray,
    twist: np.ndarray | None,
    tag: TagSpec,
    exposure_s: float = DEFAULT_EXPOSURE_S,
) -> tuple[np.ndarray, np.ndarray] | None:
    """The tag's predicted corners (px) and smear (px over the exposure) in this camera, or
    None unless it faces the camera and lies wholly inside the image."""
    T_cam_body = inv_T(cam.T_world_cam) @ T_world_body
    T_cam_tag = T_cam_body @ tag.T_body_tag
    if T_cam_tag[2, 3] <= 0.05:
        return None
    to_cam = -T_cam_tag[:3, 3] / np.linalg.norm(T_cam_tag[:3, 3])
    if T_cam_tag[:3, 2] @ to_cam < math.cos(math.radians(MAX_FACING_DEG)):
        return None
    corners = project_points(cam.K, cam.dist, T_cam_tag, tag_corners_tag(tag.size_m))
    if (
        corners.min() < 2
        or np.any(corners[:, 0] > cam.width - 3)
        or np.any(corners[:, 1] > cam.height - 3)
    ):
        return None
    if twist is None:
        return corners, np.zeros(2)
    ends = [
        project_points(
            cam.K,
            cam.dist,
            predicted_pose(T_cam_body, twist, sign * exposure_s),
            tag.T_body_tag[:3, 3],
        )
        for sign in (-0.5, 0.5)
    ]
    return corners, ends[1] - ends[0]  # the image motion of the tag's centre


def blurred_view(
    cam: CameraModel,
    fit: BlurFit,
    tag: TagSpec,
    T_cam_tag_ref: np.ndarray,
    keep_alt: bool = False,
) -> TagView | None:
    """The view a fitted tag gives: of the IPPE poses of its corners, the one nearer the
    pose it was fitted from (``T_cam_tag_ref``: predicted, or the detector's), with the
    fit's corner sigma. A smeared tag's corners are too coarse to tell the planar
    ambiguity's two poses apart (on `hard`, the other one put the coil 59 mm off), while
    its predicted pose is a frame or two old. ``keep_alt``: keep the other as an
    alternative (the detector's view was ambiguous)."""
    view = estimate_tag_pose(cam.name, fit.tag_id, fit.corners_px, tag.size_m, cam.K, cam.dist)
    if view is None:
        return None
    cands = view.candidates()
    gaps = [rotation_angle_rad(T[:3, :3].T @ T_cam_tag_ref[:3, :3]) for T in cands]
    order = np.argsort(gaps)
    T_cam_tag = cands[order[0]]
    alt = cands[order[1]] if keep_alt and len(cands) > 1 else None
    # Seen obliquely, the cells along one direction are a few pixels wide: a fit one cell
    # off there explains the smear nearly as well (on `hard`, 3.8 px off at 71 deg).
    cos_a = math.cos(math.radians(tag_normal_angle_deg(T_cam_tag)))
    corner_sigma = fit.corner_sigma_px / max(cos_a, 0.1)
    sigma, sd = paper_sigma(T_cam_tag, corner_sigma, cam.fx)
    return replace(
        view,
        T_cam_tag=T_cam_tag,
        reproj_error_px=max(view.reproj_error_px, corner_sigma),
        T_cam_tag_alt=alt,
        alt_error_px=view.alt_error_px if alt is not None else float("inf"),
        sigma_xyz_m=sigma,
        sigma_distance_m=sd,
        corner_sigma_px=corner_sigma,
    )


def recover_views(
    gray: np.ndarray,
    cam: CameraModel,
    bodies: dict[str, BodySpec],
    predicted: dict[str, tuple[np.ndarray, np.ndarray | None]],
    lost: set[str],
    found_ids: set[int],
    exposure_s: float = DEFAULT_EXPOSURE_S,
) -> list[TagView]:
    """Views fitted in one camera's image at the bodies' predicted poses (``predicted``:
    body -> (T_world_body, twist or None)) of the tags it did not detect: every tag of a
    ``lost`` body, a moving body's tags where they are smeared ``REFIT_BLUR_PX`` or more
    (a second view of a fast coil, which the detector read in one camera only)."""
    out = []
    for body, (T_world_body, twist) in predicted.items():
        for tag in bodies[body].tags:
            if tag.id in found_ids:
                continue
            pred = predicted_tag(cam, T_world_body, twist, tag, exposure_s)
            if pred is None or (body not in lost and np.hypot(*pred[1]) < REFIT_BLUR_PX):
                continue
            fit = fit_blurred_tag(gray, cam, tag.id, *pred)
            if fit is None or not fit.accepted:
                continue
            T_ref = inv_T(cam.T_world_cam) @ T_world_body @ tag.T_body_tag
            view = blurred_view(cam, fit, tag, T_ref)
            if view is not None:
                out.append(view)
    return out


@dataclass
class CameraExposure:
    """One camera's exposure, learned from its refits: the default is a guess, and a
    camera that exposes briefly would otherwise have every moving tag fitted in vain (on
    ``paper``, no motion blur: the p95 cost of a frame set 50 -> 80 ms)."""

    exposure_s: float = DEFAULT_EXPOSURE_S
    _candidates: int = 0

    def should_fit(self, smear_px: float) -> bool:
        """Fit a tag whose smear at the learned exposure is ``smear_px``? ``smear_px`` is
        predicted with the learned exposure; a probe now and then keeps learning."""
        if smear_px >= REFIT_BLUR_PX:
            return True
        if smear_px * DEFAULT_EXPOSURE_S / self.exposure_s < REFIT_BLUR_PX:
            return False  # the default exposure would not fit it either
        self._candidates += 1
        return self._candidates % EXPOSURE_PROBE_EVERY == 0

    def learn(self, predicted_px: float, measured_px: float) -> None:
        """Move the exposure towards what the fit measured (``predicted_px`` at the learned
        exposure)."""
        if predicted_px <= 1e-6:
            return
        seen = self.exposure_s * measured_px / predicted_px
        e = self.exposure_s + EXPOSURE_LEARNING * (seen - self.exposure_s)
        self.exposure_s = float(np.clip(e, MIN_EXPOSURE_S, MAX_EXPOSURE_S))


def refit_blurred(
    gray: np.ndarray,
    cam: CameraModel,
    views: tuple[TagView, ...],
    tag_index: dict[int, tuple[str, TagSpec]],
    twists: dict[str, np.ndarray],
    exposure: CameraExposure,
) -> tuple[TagView, ...]:
    """The views, those of tags smeared by ``REFIT_BLUR_PX`` or more (predicted by their
    body's twist at the camera's learned ``exposure``, and then measured by the fit)
    replaced by the pattern fit from the detector's corners where it is accepted: a
    detector that still reads a smeared tag places its corners a pixel or more off."""
    out = []
    for v in views:
        body, tag = tag_index[v.tag_id]
        twist = twists.get(body)
        T_world_body = cam.T_world_cam @ v.T_cam_tag @ inv_T(tag.T_body_tag)
        pred = (
            None
            if twist is None
            else predicted_tag(cam, T_world_body, twist, tag, exposure.exposure_s)
        )
        smear_px = 0.0 if pred is None else float(np.hypot(*pred[1]))
        if pred is not None and exposure.should_fit(smear_px):
            fit = fit_blurred_tag(gray, cam, v.tag_id, v.corners_px, pred[1], search=False)
            if fit is not None and fit.accepted:
                measured_px = float(np.hypot(*fit.blur_px))
                exposure.learn(smear_px, measured_px)
                # Only a smear the image shows: on a sharp tag (a short exposure) the
                # detector's corners are the better ones.
                if measured_px >= REFIT_BLUR_PX:
                    v = blurred_view(cam, fit, tag, v.T_cam_tag, v.ambiguous) or v
        out.append(v)
    return tuple(out)


def drop_weak_views(
    views: dict[str, tuple[TagView, ...]],
    fitted: set[tuple[str, int]],
    tag_index: dict[int, tuple[str, TagSpec]],
) -> dict[str, tuple[TagView, ...]]:
    """Each camera's views without the fitted ones (``fitted``: (camera, tag id)) that are
    ``WEAK_VIEW_RATIO`` times less certain (corner sigma) than the best fitted view of the
    same body; the detector's views are kept."""
    best: dict[str, float] = {}
    for cam, vs in views.items():
        for v in vs:
            if (cam, v.tag_id) in fitted:
                body = tag_index[v.tag_id][0]
                best[body] = min(best.get(body, math.inf), v.corner_sigma_px)

    def weak(cam: str, v: TagView) -> bool:
        limit = WEAK_VIEW_RATIO * best.get(tag_index[v.tag_id][0], math.inf)
        return (cam, v.tag_id) in fitted and v.corner_sigma_px > limit

    return {cam: tuple(v for v in vs if not weak(cam, v)) for cam, vs in views.items()}
