"""Intrinsic camera calibration from a chessboard or a ChArUco board.

Why these steps: a clinic calibrates a cheap webcam once, from a folder or a short
video, and must learn there and then whether the result is any good. So:

1. **Detect** the board in every frame (``BoardDetector``): OpenCV's chessboard finder
   with the flags and ``cornerSubPix`` of OpenCV's calibration sample (its window capped
   at half the corner spacing), or ``cv2.aruco.CharucoDetector``.
2. **Select** far fewer views than the hundreds a video holds (``select_views``):
   greedy D-optimal design. Each candidate view's Fisher information on the
   intrinsics (its pose eliminated by a Schur complement, ``cv2.projectPoints``
   Jacobians at a rough first camera) is added while it most increases
   ``log det``; that rewards exactly what constrains a camera (tilted boards for the
   focal length, corners near the image edges for distortion) and skips duplicates.
3. **Calibrate** with ``cv2.calibrateCameraExtended``. ChArUco as OpenCV's
   ``calibrate_camera_charuco`` sample does: a first camera from the marker corners,
   the ChArUco corners re-interpolated through it, then the calibration from those
   (OpenCV 5 has no ``calibrateCameraCharuco``; it was ``calibrateCamera`` on them).
4. **Judge**: RMS and per-view residuals, the 1-sigma of every intrinsic, image
   coverage and tilt range; ``CalibrationResult.warnings`` says what to capture next.

Files are OpenCV FileStorage (YAML as OpenCV's calibration sample writes it, or JSON),
read back from either, with a check against the camera's resolution.

Default flags: ``CALIB_FIX_ASPECT_RATIO`` (``flags: 2``, fx = fy), webcams have square
pixels, and it is what OpenCV's sample used for its published ``left_intrinsics.yml``.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Collection, Iterable, Sequence
from dataclasses import dataclass, replace
from itertools import product
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from navapp import atomicio
from navapp.calibration.boards import BoardSpec, aruco_dictionary
from navapp.config import DIST_LENGTHS, CameraModel
from navapp.errors import UserError

DEFAULT_FLAGS = cv2.CALIB_FIX_ASPECT_RATIO
DEFAULT_MAX_VIEWS = 40
MIN_VIEWS = 3
COVERAGE_GRID = (8, 6)  # cells across and down the image for the coverage figure
MIN_CHARUCO_CORNERS = 6
MAX_SELECT_TILT_DEG = 65.0  # steeper views are too foreshortened for accurate corners
BAD_RMS_PX = 3.0  # above this the board options do not describe the printed board
# poorly constrained when any of these is exceeded
WARN_FX_REL_STD = 0.005
WARN_C_STD_FRAC = 0.01  # of the image width
WARN_MIN_COVERAGE = 0.5
WARN_MIN_TILT_DEG = 15.0
WARN_MIN_VIEWS = 6
OUTLIER_FACTOR = 3.0
OUTLIER_MIN_PX = 0.5
CHESSBOARD_FLAGS = (
    cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE | cv2.CALIB_CB_FAST_CHECK
)
SUBPIX_CRITERIA = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 30, 1e-4)
INTRINSIC_NAMES = ("fx", "fy", "cx", "cy", "k1", "k2", "p1", "p2", "k3")
FLAG_NAMES = {
    cv2.CALIB_USE_INTRINSIC_GUESS: "use_intrinsic_guess",
    cv2.CALIB_FIX_ASPECT_RATIO: "fix_aspectRatio",
    cv2.CALIB_FIX_PRINCIPAL_POINT: "fix_principal_point",
    cv2.CALIB_ZERO_TANGENT_DIST: "zero_tangent_dist",
    cv2.CALIB_FIX_K1: "fix_k1",
    cv2.CALIB_FIX_K2: "fix_k2",
    cv2.CALIB_FIX_K3: "fix_k3",
}

Image = np.ndarray
FrameSource = Callable[[Collection[str] | None], Iterable[tuple[str, Image]]]
"""``frames(wanted)`` yields ``(name, image)``; all frames for ``None``, else at least
those named in ``wanted`` (calibration reads the chosen frames a second time)."""


class CalibrationError(UserError):
    """Calibration input or file that cannot be used; one line naming the file."""


@dataclass(frozen=True)
class BoardView:
    """The board's corners found in one image."""

    source: str  # file name, or "video.mp4#000123"
    image_size: tuple[int, int]  # (width, height) px
    corners_px: np.ndarray  # (N, 2) float64, OpenCV pixel convention
    points_board: np.ndarray  # (N, 3) float64, m, board frame (boards.py)
    ids: np.ndarray  # (N,) int, index of each corner on the board
    marker_corners_px: np.ndarray | None = None  # (M, 4, 2) ChArUco markers, ArUco order
    marker_ids: np.ndarray | None = None  # (M,)


@dataclass(frozen=True)
class CameraIntrinsics:
    """What a calibration file holds: the camera model at one resolution."""

    width: int
    height: int
    K: np.ndarray  # (3, 3)
    dist: np.ndarray  # (n,), OpenCV order k1 k2 p1 p2 k3 ...
    rms_px: float | None = None
    flags: int = 0

    @property
    def fx(self) -> float:
        return float(self.K[0, 0])

    def rig_camera_entry(self, name: str, T_world_cam: np.ndarray | None = None) -> dict:
        """A ``rig.json`` camera entry (docs/design.md) with these intrinsics."""
        return {
            "name": name,
            "width": self.width,
            "height": self.height,
            "K": self.K.tolist(),
            "dist": self.dist.tolist(),
            "T_world_cam": None if T_world_cam is None else np.asarray(T_world_cam).tolist(),
        }

    def camera_model(self, name: str, T_world_cam: np.ndarray | None = None) -> CameraModel:
        return CameraModel(
            name,
            self.width,
            self.height,
            self.K.copy(),
            self.dist.copy(),
            None if T_world_cam is None else np.array(T_world_cam, float),
        )

    def for_camera(self, camera: CameraModel, source: str = "calibration") -> CameraModel:
        """``camera`` with these intrinsics; refuses a calibration made at another
        resolution (webcams crop differently per mode, so K does not simply scale)."""
        check_resolution(self, (camera.width, camera.height), source, camera.name)
        return replace(camera, K=self.K.copy(), dist=self.dist.copy())


@dataclass(frozen=True)
class ViewResidual:
    source: str
    rms_px: float
    n_points: int
    tilt_deg: float  # angle between the board normal and the optical axis
    corners_px: np.ndarray | None = None  # (n_points, 2): where the view covers the image


@dataclass(frozen=True)
class CalibrationResult:
    """A calibration with the figures that say how far to trust it."""

    intrinsics: CameraIntrinsics
    views: tuple[ViewResidual, ...]
    std: dict[str, float]  # 1-sigma of fx, fy, cx, cy, k1, ... (px or unitless)
    coverage: float  # fraction of COVERAGE_GRID cells holding a corner of some view
    board: BoardSpec | None = None
    frames_seen: int = 0
    frames_with_board: int = 0
    skipped: tuple[str, ...] = ()  # frames without a usable board
    warnings: tuple[str, ...] = ()  # poorly constrained: what to capture next
    outliers: tuple[str, ...] = ()  # views whose residual stands out

    @property
    def poorly_constrained(self) -> bool:
        return bool(self.warnings)

    @property
    def tilt_range_deg(self) -> tuple[float, float]:
        tilts = [v.tilt_deg for v in self.views]
        return (min(tilts), max(tilts))

    def summary_lines(self) -> list[str]:
        """What ``navapp calibrate intrinsics`` prints."""
        c = self.intrinsics
        s = self.std
        lines = []
        if self.board is not None:
            lines.append(f"board: {self.board.describe()}")
        if self.frames_seen:
            lines.append(
                f"frames: {self.frames_seen} examined, board in {self.frames_with_board}, "
                f"{len(self.views)} views used"
            )
        fx, fy, cx, cy = c.K[0, 0], c.K[1, 1], c.K[0, 2], c.K[1, 2]
        lines.append(
            f"fx {fx:.2f} ± {s.get('fx', 0):.2f}  fy {fy:.2f} ± {s.get('fy', 0):.2f}  "
            f"cx {cx:.2f} ± {s.get('cx', 0):.2f}  cy {cy:.2f} ± {s.get('cy', 0):.2f}  (px)"
        )
        lines.append("dist " + " ".join(f"{v:.5f}" for v in c.dist) + "  (k1 k2 p1 p2 k3)")
        lo, hi = self.tilt_range_deg
        lines.append(
            f"RMS {c.rms_px:.3f} px over {len(self.views)} views; coverage "
            f"{100 * self.coverage:.0f} % of an {COVERAGE_GRID[0]}x{COVERAGE_GRID[1]} grid; "
            f"tilt {lo:.0f}-{hi:.0f} deg"
        )
        lines.append(
            "per view (px): "
            + ", ".join(f"{Path(v.source).name} {v.rms_px:.2f}" for v in self.views)
        )
        lines += [f"outlier: {o}" for o in self.outliers]
        lines += [f"warning: {w}" for w in self.warnings]
        return lines


# ---------------------------------------------------------------- detection


def to_grey(image: Image) -> Image:
    if image.ndim == 2:
        return image
    code = cv2.COLOR_BGRA2GRAY if image.shape[2] == 4 else cv2.COLOR_BGR2GRAY
    return cv2.cvtColor(image, code)


class BoardDetector:
    """Finds one board's corners; with a camera, ChArUco corners are interpolated
    through its model (more accurate under distortion than local homographies)."""

    def __init__(
        self, spec: BoardSpec, K: np.ndarray | None = None, dist: np.ndarray | None = None
    ):
        self.spec = spec
        self._charuco: cv2.aruco.CharucoDetector | None = None
        if spec.kind == "charuco":
            self._board = spec.charuco_board()
            params = cv2.aruco.CharucoParameters()
            if K is not None:
                params.cameraMatrix = np.asarray(K, np.float64)
                params.distCoeffs = np.asarray(
                    np.zeros(5) if dist is None else dist, np.float64
                ).reshape(1, -1)
            self._charuco = cv2.aruco.CharucoDetector(self._board, params)
            self._corners_board = np.asarray(self._board.getChessboardCorners(), np.float64)
        else:
            self._points = spec.chessboard_points()

    def detect(self, image: Image, source: str = "") -> BoardView | None:
        grey = to_grey(image)
        h, w = grey.shape
        if self._charuco is None:
            corners, ids = self._chessboard(grey)
            if corners is None:
                return None
            return BoardView(source, (w, h), corners, self._points, ids)
        cc, ci, mc, mi = self._charuco.detectBoard(grey)
        if ci is None or len(ci) < MIN_CHARUCO_CORNERS:
            return None
        if self._board.checkCharucoCornersCollinear(ci):
            return None
        ids = ci.ravel().astype(int)
        markers = np.asarray(mc, np.float64).reshape(-1, 4, 2)
        return BoardView(
            source,
            (w, h),
            cc.reshape(-1, 2).astype(np.float64),
            self._corners_board[ids],
            ids,
            markers,
            mi.ravel().astype(int),
        )

    def marker_view(self, view: BoardView) -> BoardView | None:
        """The view's ArUco marker corners as a view of their own: OpenCV's ChArUco
        sample calibrates these first, to interpolate the corners through a camera."""
        if self._charuco is None or view.marker_ids is None or len(view.marker_ids) < 3:
            return None
        index = {int(m): k for k, m in enumerate(self._board.getIds().ravel())}
        keep = [k for k, m in enumerate(view.marker_ids) if int(m) in index]
        if len(keep) < 3:
            return None
        obj = np.asarray(self._board.getObjPoints(), np.float64)
        pts = obj[[index[int(view.marker_ids[k])] for k in keep]].reshape(-1, 3)
        corners = view.marker_corners_px[keep].reshape(-1, 2)
        return BoardView(view.source, view.image_size, corners, pts, np.arange(len(pts)))

    def larger_board(self, grey: Image, view: BoardView) -> str | None:
        """What shows that the board in view is larger than the spec, or None.

        Why: OpenCV finds an 8x6 chessboard inside a 9x6 one, and ChArUco corners of a
        5x6 board inside a 5x7 one; such a calibration looks fine and is silently tied
        to the wrong board.
        """
        c, r = self.spec.cols, self.spec.rows
        if self._charuco is None:
            side = _chessboard_continues(grey, view, c, r, self.spec.square_m)
            return None if side is None else f"more corners beyond its {side} edge"
        known = set(self._board.getIds().ravel().tolist())
        extra = sorted({int(m) for m in view.marker_ids if int(m) not in known})
        if len(extra) >= 2:
            return f"marker ids {', '.join(map(str, extra[:5]))} that a {c}x{r} board lacks"
        return None

    def _chessboard(self, grey: Image) -> tuple[np.ndarray | None, np.ndarray]:
        size = (self.spec.cols, self.spec.rows)
        ok, c = cv2.findChessboardCorners(grey, size, flags=CHESSBOARD_FLAGS)
        n = self.spec.cols * self.spec.rows
        if not ok or c is None or len(c) != n:
            return None, np.arange(0)
        grid = c.reshape(self.spec.rows, self.spec.cols, 2)
        spacing = min(
            np.linalg.norm(np.diff(grid, axis=1), axis=-1).min(),
            np.linalg.norm(np.diff(grid, axis=0), axis=-1).min(),
        )
        half = int(np.clip(round(0.5 * spacing), 2, 11))  # 11: OpenCV's sample default
        c = cv2.cornerSubPix(grey, c, (half, half), (-1, -1), SUBPIX_CRITERIA)
        return c.reshape(-1, 2).astype(np.float64), np.arange(n)


def _chessboard_continues(
    grey: Image, view: BoardView, cols: int, rows: int, square_m: float
) -> str | None:
    """The side ("left", "right", "top", "bottom") beyond which the chessboard grid goes
    on with more X-junctions, or None.

    Each grid position one step outside the detected corners (extrapolated by the
    board-to-image homography) is scored like the inner corners: quadrant intensities
    around an X-junction alternate (diagonals alike, neighbours different). At the true
    board edge two quadrants fall off the board and the pattern breaks.
    """
    grid = view.points_board[:, :2] / square_m  # (j, i)
    Hm, _ = cv2.findHomography(grid, view.corners_px)
    if Hm is None:
        return None
    h, w = grey.shape
    blur = cv2.blur(grey, (3, 3)).astype(np.float32)
    d = 0.3
    offsets = np.array([[-d, -d], [d, -d], [d, d], [-d, d]])  # TL TR BR BL

    def scores(ji: np.ndarray) -> np.ndarray:
        pts = (ji[:, None, :] + offsets[None]).reshape(-1, 1, 2)
        px = cv2.perspectiveTransform(pts, Hm).reshape(-1, 4, 2)
        inside = np.all(
            (px[..., 0] >= 0) & (px[..., 0] < w - 1) & (px[..., 1] >= 0) & (px[..., 1] < h - 1),
            axis=1,
        )
        q = blur[
            np.clip(np.round(px[..., 1]), 0, h - 1).astype(int),
            np.clip(np.round(px[..., 0]), 0, w - 1).astype(int),
        ]
        adjacent = np.abs(q - np.roll(q, -1, axis=1)).min(axis=1)
        diagonal = np.maximum(np.abs(q[:, 0] - q[:, 2]), np.abs(q[:, 1] - q[:, 3]))
        return np.where(inside, adjacent - diagonal, np.nan)

    ref = float(np.nanmedian(scores(grid)))
    if not np.isfinite(ref) or ref < 10:
        return None
    j, i = np.arange(cols, dtype=float), np.arange(rows, dtype=float)
    sides = {
        "left": np.column_stack([np.full(rows, -1.0), i]),
        "right": np.column_stack([np.full(rows, float(cols)), i]),
        "top": np.column_stack([j, np.full(cols, -1.0)]),
        "bottom": np.column_stack([j, np.full(cols, float(rows))]),
    }
    for name, ji in sides.items():
        sc = scores(ji)
        if np.sum(np.isfinite(sc)) >= 2 and np.nanmedian(sc) > 0.5 * ref:
            return name
    return None


def detect_views(
    frames: Iterable[tuple[str, Image]], detector: BoardDetector
) -> tuple[list[BoardView], list[str], tuple[int, int] | None, Image | None]:
    """Views found, names of frames without a board, the common image size, and the
    first board-less frame (grey) for the diagnosis of a total failure.

    Raises when most views show a board larger than the spec (see ``larger_board``).
    """
    views, skipped = [], []
    size: tuple[int, int] | None = None
    first_miss: Image | None = None
    larger: list[tuple[str, str]] = []
    for name, image in frames:
        grey = to_grey(image)
        h, w = grey.shape
        if size is None:
            size = (w, h)
        elif (w, h) != size:
            raise CalibrationError(
                f"{name}: image is {w}x{h} but earlier ones are {size[0]}x{size[1]}; "
                "a calibration holds for one resolution"
            )
        view = detector.detect(grey, name)
        if view is None:
            skipped.append(name)
            if first_miss is None:
                first_miss = grey
            continue
        if (why := detector.larger_board(grey, view)) is not None:
            larger.append((name, why))
        views.append(view)
    if views and len(larger) > len(views) / 2:
        name, why = larger[0]
        raise CalibrationError(
            f"{name}: the board in view is larger than the {detector.spec.describe()} given "
            f"({why}, and so in {len(larger)} of {len(views)} views); check --cols/--rows"
        )
    return views, skipped, size, first_miss


def diagnose_missing_board(grey: Image | None, spec: BoardSpec, source: str, n: int) -> str:
    """Why no image showed the board, as one line: the other board size or dictionary
    that the first image does show, when one is found."""
    base = f"{source}: no {spec.describe()} found in any of {n} images"
    if grey is None:
        return base
    if spec.kind == "chessboard":
        c, r = spec.cols, spec.rows
        nearby = sorted(product(range(-2, 3), repeat=2), key=lambda d: abs(d[0]) + abs(d[1]))
        for dc, dr in nearby[1:]:  # the nearest sizes first, (0, 0) left out
            size = (c + dc, r + dr)
            if min(size) < 2 or size == (r, c):
                continue
            if _has_chessboard(grey, size):
                grown = True
                while grown:  # OpenCV also finds boards inside boards: report the whole one
                    grown = False
                    for bigger in ((size[0] + 1, size[1]), (size[0], size[1] + 1)):
                        if _has_chessboard(grey, bigger):
                            size, grown = bigger, True
                            break
                return (
                    f"{base}; the first image shows a {size[0]}x{size[1]} one: use "
                    f"--cols {size[0]} --rows {size[1]} (inner corners, not squares)"
                )
        found = _markers_in(grey)
        if found:
            return f"{base}; the images show {found} markers: a ChArUco board (--board charuco)?"
        return f"{base} (--cols/--rows count inner corners; the whole board must be in view)"
    markers = _markers_in(grey, [spec.dictionary])
    if not markers:
        other = _markers_in(grey)
        if other:
            return f"{base}; no {spec.dictionary} markers, but {other} ones: use --dict {other}"
        return f"{base}; no {spec.dictionary} markers in view"
    return (
        f"{base}; {spec.dictionary} markers are visible but do not form a "
        f"{spec.cols}x{spec.rows} board: check --cols/--rows (squares) and --legacy"
    )


def _has_chessboard(grey: Image, size: tuple[int, int]) -> bool:
    return bool(cv2.findChessboardCorners(grey, size, flags=CHESSBOARD_FLAGS)[0])


def _markers_in(grey: Image, names: Sequence[str] | None = None) -> str | None:
    """The first of ``names`` (common dictionaries by default) with 3+ markers in ``grey``."""
    names = names or (
        "DICT_4X4_50",
        "DICT_5X5_100",
        "DICT_6X6_250",
        "DICT_7X7_250",
        "DICT_ARUCO_ORIGINAL",
        "DICT_APRILTAG_36h11",
    )
    for name in names:
        det = cv2.aruco.ArucoDetector(aruco_dictionary(name))
        _, ids, _ = det.detectMarkers(grey)
        if ids is not None and len(ids) >= 3:
            return name
    return None


# ---------------------------------------------------------------- selection


def coverage(
    views: Sequence[BoardView], image_size: tuple[int, int], grid: tuple[int, int] = COVERAGE_GRID
) -> float:
    """Fraction of a ``grid`` of image cells that hold a corner of some view."""
    w, h = image_size
    hit = np.zeros((grid[1], grid[0]), bool)
    for v in views:
        i = np.clip((v.corners_px[:, 1] / h * grid[1]).astype(int), 0, grid[1] - 1)
        j = np.clip((v.corners_px[:, 0] / w * grid[0]).astype(int), 0, grid[0] - 1)
        hit[i, j] = True
    return float(hit.mean())


def _rough_camera(
    views: Sequence[BoardView], image_size: tuple[int, int], aspect_ratio: float
) -> np.ndarray:
    """A pinhole camera good enough to rank views: principal point at the centre, the
    focal length from the views' homographies (``cv2.initCameraMatrix2D``)."""
    w, h = image_size
    step = max(1, len(views) // 50)
    sub = views[::step]
    try:
        K = cv2.initCameraMatrix2D(
            [v.points_board.astype(np.float32) for v in sub],
            [v.corners_px.astype(np.float32) for v in sub],
            image_size,
            aspect_ratio,
        )
    except cv2.error:
        K = None
    f_ok = K is not None and np.all(np.isfinite(K)) and 0.2 < K[1, 1] / max(w, h) < 20
    if not f_ok:  # all views frontal: the focal length is not observable from homographies
        K = np.array([[max(w, h), 0, 0], [0, max(w, h), 0], [0, 0, 1]], float)
    K = np.array(K, float)
    K[0, 2], K[1, 2] = (w - 1) / 2, (h - 1) / 2
    return K


def _free_parameters(flags: int, aspect_ratio: float, width: int) -> tuple[np.ndarray, np.ndarray]:
    """(9, n) matrix S mapping the free intrinsics to (fx fy cx cy k1 k2 p1 p2 k3), so the
    free Jacobian is ``J9 @ S``, and a weak prior sigma per free parameter."""
    cols: list[np.ndarray] = []
    sigma: list[float] = []

    def unit(*pairs: tuple[int, float]) -> np.ndarray:
        e = np.zeros(9)
        for k, v in pairs:
            e[k] = v
        return e

    if not flags & cv2.CALIB_FIX_FOCAL_LENGTH:
        if flags & cv2.CALIB_FIX_ASPECT_RATIO:
            cols.append(unit((0, aspect_ratio), (1, 1.0)))
            sigma.append(width)
        else:
            cols += [unit((0, 1.0)), unit((1, 1.0))]
            sigma += [width, width]
    if not flags & cv2.CALIB_FIX_PRINCIPAL_POINT:
        cols += [unit((2, 1.0)), unit((3, 1.0))]
        sigma += [width, width]
    dist_flags = (
        (4, cv2.CALIB_FIX_K1),
        (5, cv2.CALIB_FIX_K2),
        (6, cv2.CALIB_ZERO_TANGENT_DIST),
        (7, cv2.CALIB_ZERO_TANGENT_DIST),
        (8, cv2.CALIB_FIX_K3),
    )
    for k, flag in dist_flags:
        if not flags & flag:
            cols.append(unit((k, 1.0)))
            sigma.append(1.0)
    return np.stack(cols, axis=1), np.array(sigma, float)


def _view_information(
    view: BoardView, K: np.ndarray, S: np.ndarray
) -> tuple[np.ndarray, float] | None:
    """Fisher information of one view on the free intrinsics (pose marginalised, 1 px
    noise), and its tilt in degrees; None when its pose cannot be estimated."""
    obj = view.points_board.astype(np.float64)
    img = view.corners_px.astype(np.float64)
    ok, rvec, tvec = cv2.solvePnP(obj, img, K, None)
    if not ok:
        return None
    _, jac = cv2.projectPoints(obj, rvec, tvec, K, np.zeros(5))
    Jp = jac[:, :6]  # rvec, tvec
    Ji = jac[:, 6:15] @ S  # from fx fy cx cy k1 k2 p1 p2 k3 to the free parameters
    A = Ji.T @ Ji
    B = Ji.T @ Jp
    C = Jp.T @ Jp
    try:
        info = A - B @ np.linalg.solve(C, B.T)
    except np.linalg.LinAlgError:
        return None
    R = cv2.Rodrigues(rvec)[0]
    tilt = float(np.degrees(np.arccos(np.clip(abs(R[2, 2]), 0.0, 1.0))))
    return 0.5 * (info + info.T), tilt


def select_views(
    views: Sequence[BoardView],
    image_size: tuple[int, int],
    *,
    max_views: int = DEFAULT_MAX_VIEWS,
    flags: int = DEFAULT_FLAGS,
    aspect_ratio: float = 1.0,
) -> list[int]:
    """Indices (ascending) of at most ``max_views`` views, chosen greedily to maximise
    the log-determinant of the information on the free intrinsics (D-optimal)."""
    if len(views) <= max_views:
        return list(range(len(views)))
    K = _rough_camera(views, image_size, aspect_ratio)
    S, prior_sigma = _free_parameters(flags, aspect_ratio, max(image_size))
    infos, idx = [], []
    for i, v in enumerate(views):
        got = _view_information(v, K, S)
        if got is not None and got[1] <= MAX_SELECT_TILT_DEG:
            infos.append(got[0])
            idx.append(i)
    if len(idx) <= max_views:
        return sorted(idx) if len(idx) >= MIN_VIEWS else list(range(min(len(views), max_views)))
    info = np.stack(infos)
    total = np.diag(1.0 / prior_sigma**2)  # weak prior: log det is finite from the start
    chosen: list[int] = []
    free = np.ones(len(idx), bool)
    for _ in range(max_views):
        _, logdet = np.linalg.slogdet(total[None] + info)
        logdet[~free] = -np.inf
        best = int(np.argmax(logdet))
        chosen.append(best)
        free[best] = False
        total = total + info[best]
    return sorted(idx[k] for k in chosen)


# ---------------------------------------------------------------- calibration


def _flag_text(flags: int) -> str:
    return " ".join(f"+{name}" for bit, name in FLAG_NAMES.items() if flags & bit) or "none"


def calibrate_views(
    views: Sequence[BoardView],
    image_size: tuple[int, int],
    *,
    flags: int = DEFAULT_FLAGS,
    aspect_ratio: float = 1.0,
    board: BoardSpec | None = None,
    source: str = "calibration",
    max_rms_px: float | None = BAD_RMS_PX,
) -> CalibrationResult:
    """``cv2.calibrateCameraExtended`` on ``views`` and the figures to judge it by; an RMS
    above ``max_rms_px`` means the board options do not match the board."""
    if len(views) < MIN_VIEWS:
        raise CalibrationError(
            f"{source}: only {len(views)} images show the board; need at least {MIN_VIEWS} "
            "(10-30 at different positions and tilts are best)"
        )
    obj = [v.points_board.astype(np.float32) for v in views]
    img = [v.corners_px.astype(np.float32) for v in views]
    K0 = np.eye(3)
    if flags & cv2.CALIB_FIX_ASPECT_RATIO:
        K0[0, 0] = aspect_ratio
    try:
        rms, K, dist, rvecs, _, std_i, _, per_view = cv2.calibrateCameraExtended(
            obj, img, image_size, K0, None, flags=flags
        )
    except cv2.error as e:
        msg = str(e).strip().splitlines()[-1] if str(e).strip() else "cv2.error"
        raise CalibrationError(f"{source}: OpenCV could not calibrate ({msg})") from None
    if not (np.all(np.isfinite(K)) and np.isfinite(rms)):
        raise CalibrationError(f"{source}: calibration diverged (non-finite result)")
    if max_rms_px is not None and rms > max_rms_px:
        hint = "--cols/--rows" + (
            " and --marker-mm/--legacy" if board and board.kind == "charuco" else ""
        )
        raise CalibrationError(
            f"{source}: RMS reprojection error {rms:.1f} px (a good calibration has 0.1-1 px): "
            f"the board options probably do not match the printed board ({hint}), "
            "or the images are blurred"
        )
    dist = dist.ravel()
    std = dict(zip(INTRINSIC_NAMES[: 4 + len(dist)], std_i.ravel()[: 4 + len(dist)], strict=False))
    std = {k: float(v) for k, v in std.items()}
    if flags & cv2.CALIB_FIX_ASPECT_RATIO:  # OpenCV reports 0 for the tied fx
        std["fx"] = std["fy"] * float(K[0, 0] / K[1, 1])
    residuals = []
    for v, rv, e in zip(views, rvecs, per_view.ravel(), strict=True):
        R = cv2.Rodrigues(rv)[0]
        tilt = float(np.degrees(np.arccos(np.clip(abs(R[2, 2]), 0.0, 1.0))))
        residuals.append(ViewResidual(v.source, float(e), len(v.corners_px), tilt, v.corners_px))
    intr = CameraIntrinsics(image_size[0], image_size[1], K, dist, float(rms), flags)
    cov = coverage(views, image_size)
    result = CalibrationResult(intr, tuple(residuals), std, cov, board=board)
    return replace(result, warnings=tuple(_warnings(result)), outliers=tuple(_outliers(result)))


def _warnings(r: CalibrationResult) -> list[str]:
    """Why a calibration is poorly constrained, each with what to capture next."""
    out = []
    K, s, w = r.intrinsics.K, r.std, r.intrinsics.width
    if len(r.views) < WARN_MIN_VIEWS:
        out.append(f"only {len(r.views)} views: use 10-30 at different positions and tilts")
    rel = s.get("fy", 0.0) / K[1, 1]
    if rel > WARN_FX_REL_STD:
        out.append(
            f"focal length poorly constrained: fy {K[1, 1]:.1f} ± {s['fy']:.1f} px "
            f"({100 * rel:.1f} %); add views with the board tilted 20-45 deg both ways"
        )
    c_std = max(s.get("cx", 0.0), s.get("cy", 0.0))
    if c_std > WARN_C_STD_FRAC * w:
        out.append(
            f"principal point poorly constrained (± {c_std:.1f} px): add tilted views "
            "and views near the image corners"
        )
    if r.coverage < WARN_MIN_COVERAGE:
        out.append(
            f"corners cover only {100 * r.coverage:.0f} % of the image: also hold the board "
            "near the edges and corners, where distortion is strongest"
        )
    if r.tilt_range_deg[1] < WARN_MIN_TILT_DEG:
        out.append(
            f"the board is nearly frontal in every view (tilt at most "
            f"{r.tilt_range_deg[1]:.0f} deg): tilt it 20-45 deg"
        )
    return out


def _outliers(r: CalibrationResult) -> list[str]:
    errs = np.array([v.rms_px for v in r.views])
    limit = max(OUTLIER_FACTOR * float(np.median(errs)), OUTLIER_MIN_PX)
    return [
        f"{v.source}: {v.rms_px:.2f} px, {v.rms_px / np.median(errs):.0f}x the median view "
        "(blurred or misdetected?)"
        for v in r.views
        if v.rms_px > limit
    ]


def calibrate_intrinsics(
    frames: FrameSource,
    spec: BoardSpec,
    *,
    flags: int = DEFAULT_FLAGS,
    aspect_ratio: float = 1.0,
    max_views: int = DEFAULT_MAX_VIEWS,
    source: str = "input",
) -> CalibrationResult:
    """Detect, select, calibrate (twice for ChArUco) and judge; ``source`` names the
    folder or video in errors."""
    detector = BoardDetector(spec)
    views, skipped, size, first_miss = detect_views(frames(None), detector)
    n_seen = len(views) + len(skipped)
    if n_seen == 0 or size is None:
        raise CalibrationError(f"{source}: no images")
    if not views:
        raise CalibrationError(diagnose_missing_board(first_miss, spec, source, n_seen))
    chosen = select_views(views, size, max_views=max_views, flags=flags, aspect_ratio=aspect_ratio)
    used = [views[i] for i in chosen]
    if spec.kind == "charuco":
        first = [m for v in used if (m := detector.marker_view(v)) is not None]
        if len(first) < MIN_VIEWS:
            first = used
    else:
        first = used
    result = calibrate_views(
        first, size, flags=flags, aspect_ratio=aspect_ratio, board=spec, source=source
    )
    if spec.kind == "charuco":
        intr = result.intrinsics
        wanted = {v.source for v in used}
        again = BoardDetector(spec, intr.K, intr.dist)
        redone = [again.detect(img, name) for name, img in frames(wanted) if name in wanted]
        redone_views = [v for v in redone if v is not None]
        if len(redone_views) < MIN_VIEWS:  # the frames changed between the two reads
            redone_views = used
        result = calibrate_views(
            redone_views, size, flags=flags, aspect_ratio=aspect_ratio, board=spec, source=source
        )
    return replace(result, frames_seen=n_seen, frames_with_board=len(views), skipped=tuple(skipped))


# ---------------------------------------------------------------- files


def save_calibration(calib: CalibrationResult | CameraIntrinsics, path: str | Path) -> None:
    """Write OpenCV FileStorage: YAML (``.yml``/``.yaml``, as OpenCV's calibration sample
    writes it), ``.json`` or ``.xml``, chosen by the extension. Composed in memory, then
    written atomically: a failed write leaves the previous file."""
    path = check_output_path(path)
    result = calib if isinstance(calib, CalibrationResult) else None
    intr = calib.intrinsics if isinstance(calib, CalibrationResult) else calib
    is_json = path.suffix.lower() == ".json"
    try:
        fs = cv2.FileStorage(path.name, cv2.FILE_STORAGE_WRITE | cv2.FILE_STORAGE_MEMORY)
    except cv2.error:
        fs = None
    if fs is None or not fs.isOpened():
        raise CalibrationError(f"{path}: cannot write")
    fs.write("calibration_time", time.strftime("%c"))
    if result is not None:
        fs.write("nb_frames", len(result.views))
    fs.write("image_width", intr.width)
    fs.write("image_height", intr.height)
    board = result.board if result is not None else None
    if board is not None:
        fs.write("board_type", board.kind)
        fs.write("board_width", board.cols)
        fs.write("board_height", board.rows)
        fs.write("square_size", float(board.square_m))
        if board.kind == "charuco":
            fs.write("marker_size", float(board.marker_m))
            fs.write("dictionary", board.dictionary)
    if intr.flags & cv2.CALIB_FIX_ASPECT_RATIO:
        fs.write("aspectRatio", float(intr.K[0, 0] / intr.K[1, 1]))
    if not is_json:  # FileStorage writes JSON comments as "//", which is not JSON
        fs.writeComment(f"flags: {_flag_text(intr.flags)}")
    fs.write("flags", int(intr.flags))
    fs.write("camera_matrix", np.asarray(intr.K, np.float64))
    fs.write("distortion_coefficients", np.asarray(intr.dist, np.float64).reshape(-1, 1))
    if intr.rms_px is not None:
        fs.write("avg_reprojection_error", float(intr.rms_px))
    if result is not None:
        errs = np.array([v.rms_px for v in result.views], np.float64).reshape(-1, 1)
        fs.write("per_view_reprojection_errors", errs)
        names = [k for k in INTRINSIC_NAMES if k in result.std]
        if not is_json:
            fs.writeComment("std_intrinsics: 1-sigma of " + " ".join(names))
        fs.write("std_intrinsics", np.array([result.std[k] for k in names]).reshape(-1, 1))
        _write_strings(fs, "views", [v.source for v in result.views])
        if result.warnings:
            _write_strings(fs, "warnings", list(result.warnings))
    try:
        atomicio.write_text(path, fs.releaseAndGetString())
    except OSError as e:
        raise CalibrationError(f"{path}: cannot write ({e.strerror})") from None


def check_output_path(path: str | Path) -> Path:
    """Refuse an output file that could not be written, before any work is done."""
    path = Path(path)
    if path.suffix.lower() not in (".yml", ".yaml", ".json", ".xml"):
        raise CalibrationError(f"{path}: calibration files end in .yml, .yaml, .json or .xml")
    if not path.parent.is_dir():
        raise CalibrationError(f"{path}: folder {path.parent} does not exist")
    return path


def _write_strings(fs: cv2.FileStorage, name: str, items: Sequence[str]) -> None:
    fs.startWriteStruct(name, cv2.FileNode_SEQ)
    for s in items:
        fs.write("", s)
    fs.endWriteStruct()


_KEYS = {
    "K": ("camera_matrix", "K", "cameraMatrix", "camera_matrix_K"),
    "dist": ("distortion_coefficients", "dist", "distCoeffs", "dist_coeffs"),
    "width": ("image_width", "width"),
    "height": ("image_height", "height"),
}


def _node_numbers(node: Any) -> np.ndarray | None:
    """A FileStorage matrix node, or (nested) sequences of numbers, as a flat array."""
    if node.isMap():
        m = node.mat()
        return None if m is None else np.asarray(m, np.float64).ravel()
    if node.isSeq():
        parts = [_node_numbers(node.at(i)) for i in range(node.size())]
        if any(p is None for p in parts):
            return None
        return np.concatenate(parts) if parts else np.zeros(0)
    if node.isReal() or node.isInt():
        return np.array([node.real()])
    return None


def load_intrinsics(
    path: str | Path, expected_size: tuple[int, int] | None = None
) -> CameraIntrinsics:
    """Read a calibration written by navapp or OpenCV's samples (YAML, JSON or XML
    FileStorage; plain JSON with the same keys, or ``K``/``dist``/``width``/``height``,
    also works). ``expected_size`` (width, height) rejects another resolution."""
    path = Path(path)
    if not path.is_file():
        raise CalibrationError(f"{path}: no such file")
    try:
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
        opened = fs.isOpened()
    except (cv2.error, SystemError):  # the binding wraps parse errors in SystemError
        opened = False
    if not opened:
        raise CalibrationError(
            f"{path}: not a readable OpenCV FileStorage file (YAML, JSON or XML)"
        )
    values: dict[str, np.ndarray] = {}
    for key, names in _KEYS.items():
        node = next((fs.getNode(n) for n in names if not fs.getNode(n).empty()), None)
        if node is None:
            raise CalibrationError(f"{path}: {names[0]}: missing")
        arr = _node_numbers(node)
        if arr is None:
            raise CalibrationError(f"{path}: {names[0]}: expected numbers")
        values[key] = arr
    rms_node = fs.getNode("avg_reprojection_error")
    flags_node = fs.getNode("flags")
    rms = None if rms_node.empty() else float(rms_node.real())
    flags = 0 if flags_node.empty() else int(flags_node.real())
    fs.release()
    K = values["K"]
    if K.size != 9:
        raise CalibrationError(f"{path}: camera_matrix: expected 3x3, got {K.size} numbers")
    K = K.reshape(3, 3)
    if K[0, 0] <= 0 or K[1, 1] <= 0 or not np.allclose(K[2], [0, 0, 1]) or K[1, 0] != 0:
        raise CalibrationError(f"{path}: camera_matrix: expected [[fx,0,cx],[0,fy,cy],[0,0,1]]")
    dist = values["dist"]
    if len(dist) not in DIST_LENGTHS:
        raise CalibrationError(
            f"{path}: distortion_coefficients: expected 4, 5, 8, 12 or 14 numbers, got {len(dist)}"
        )
    w, h = values["width"], values["height"]
    if w.size != 1 or h.size != 1 or w[0] <= 0 or h[0] <= 0 or w[0] % 1 or h[0] % 1:
        raise CalibrationError(f"{path}: image_width/image_height: expected positive integers")
    intr = CameraIntrinsics(int(w[0]), int(h[0]), K, dist, rms, flags)
    if expected_size is not None:
        check_resolution(intr, expected_size, str(path))
    return intr


def check_resolution(
    intr: CameraIntrinsics, size: tuple[int, int], source: str, camera: str = "the camera"
) -> None:
    if (intr.width, intr.height) != tuple(size):
        who = camera if camera == "the camera" else f"camera {camera!r}"
        raise CalibrationError(
            f"{source}: calibrated at {intr.width}x{intr.height} but {who} delivers "
            f"{size[0]}x{size[1]}; calibrate at the resolution you track with"
        )
