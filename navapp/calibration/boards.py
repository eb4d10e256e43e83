"""Calibration boards: one spec for what navapp prints and what the detectors look for.

Why one spec: a board printed from one description and detected with another (a square
count off by one, markers of another dictionary) is the commonest calibration failure,
so ``navapp print-board`` prints the exact ``navapp calibrate intrinsics`` options on
the sheet.

Conventions (OpenCV's): a chessboard is given by its *inner corners* (``cols`` x
``rows``; the printed grid has one more square each way, the top-left square black);
a ChArUco board by its *squares* (``cols`` x ``rows``, ``cv2.aruco.CharucoBoard``), its
markers sitting in the white squares. Board frame: x along ``cols``, y along ``rows``
(down the printed sheet), z into the board, metres; the origin is the first inner
corner for a chessboard and the board's top-left corner for ChArUco.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from navapp.errors import UserError
from navapp.printkit import (
    DEFAULT_DPI,
    CellBlock,
    Label,
    Page,
    PrintError,
    Rect,
    page_size_m,
    scale_bar,
    write_pages,
)

BOARD_KINDS = ("chessboard", "charuco")
HEADER_M = 16e-3  # room above the board for its description and the scale bar


class BoardError(UserError):
    """A board description that cannot be used; the message names the option."""


def aruco_dictionary(name: str) -> cv2.aruco.Dictionary:
    """``cv2.aruco.getPredefinedDictionary`` by name, e.g. ``DICT_6X6_250``."""
    code = getattr(cv2.aruco, name, None) if name.startswith("DICT_") else None
    if not isinstance(code, int):
        known = sorted(n for n in dir(cv2.aruco) if n.startswith("DICT_"))
        raise BoardError(f"--dict: unknown dictionary {name!r} (e.g. {', '.join(known[:4])}, ...)")
    return cv2.aruco.getPredefinedDictionary(code)


@dataclass(frozen=True)
class BoardSpec:
    """A planar calibration target. ``cols``/``rows``: inner corners for a chessboard,
    squares for ChArUco (OpenCV's conventions for each)."""

    kind: str
    cols: int
    rows: int
    square_m: float
    marker_m: float | None = None  # ChArUco only
    dictionary: str = "DICT_6X6_250"  # ChArUco only
    legacy: bool = False  # ChArUco only: the pattern of OpenCV < 4.6 (differs for even rows)

    def __post_init__(self) -> None:
        if self.kind not in BOARD_KINDS:
            raise BoardError(f"--board: {self.kind!r} is not one of {', '.join(BOARD_KINDS)}")
        low = 2 if self.kind == "chessboard" else 3
        if self.cols < low or self.rows < low:
            what = "inner corners" if self.kind == "chessboard" else "squares"
            raise BoardError(
                f"--cols/--rows: a {self.kind} needs at least {low}x{low} {what}, "
                f"got {self.cols}x{self.rows}"
            )
        if not 1e-3 <= self.square_m <= 1.0:
            raise BoardError(
                f"--square-mm: {self.square_m * 1e3:g} mm is not a plausible square size"
            )
        if self.kind == "charuco":
            if self.marker_m is None:
                raise BoardError("--marker-mm: a ChArUco board needs its marker size")
            if not 0.2 * self.square_m <= self.marker_m <= 0.9 * self.square_m:
                raise BoardError(
                    f"--marker-mm: {self.marker_m * 1e3:g} mm must be 0.2 to 0.9 of the square "
                    f"({self.square_m * 1e3:g} mm)"
                )
            d = aruco_dictionary(self.dictionary)
            need = (self.cols * self.rows) // 2
            if need > d.bytesList.shape[0]:
                raise BoardError(
                    f"--dict: {self.dictionary} has {d.bytesList.shape[0]} markers, a "
                    f"{self.cols}x{self.rows} board needs {need}"
                )

    @property
    def squares(self) -> tuple[int, int]:
        """Printed squares across and down."""
        if self.kind == "chessboard":
            return self.cols + 1, self.rows + 1
        return self.cols, self.rows

    @property
    def n_corners(self) -> int:
        sx, sy = self.squares
        return (sx - 1) * (sy - 1)

    def describe(self) -> str:
        if self.kind == "chessboard":
            sx, sy = self.squares
            return (
                f"chessboard {self.cols}x{self.rows} inner corners ({sx}x{sy} squares), "
                f"square {self.square_m * 1e3:g} mm"
            )
        assert self.marker_m is not None
        return (
            f"ChArUco {self.cols}x{self.rows} squares, square {self.square_m * 1e3:g} mm, "
            f"marker {self.marker_m * 1e3:g} mm, {self.dictionary}"
            + (", legacy pattern" if self.legacy else "")
        )

    def cli_args(self) -> str:
        """The ``navapp calibrate intrinsics`` options that detect this board."""
        args = f"--board {self.kind} --cols {self.cols} --rows {self.rows}"
        args += f" --square-mm {self.square_m * 1e3:g}"
        if self.kind == "charuco":
            assert self.marker_m is not None
            args += f" --marker-mm {self.marker_m * 1e3:g} --dict {self.dictionary}"
            if self.legacy:
                args += " --legacy"
        return args

    def chessboard_points(self) -> np.ndarray:
        """(cols*rows, 3) inner corners in the board frame, in the order
        ``cv2.findChessboardCorners`` reports them (row by row)."""
        j, i = np.meshgrid(np.arange(self.cols), np.arange(self.rows))
        pts = np.zeros((self.rows * self.cols, 3))
        pts[:, 0] = j.ravel() * self.square_m
        pts[:, 1] = i.ravel() * self.square_m
        return pts

    def charuco_board(self) -> cv2.aruco.CharucoBoard:
        if self.kind != "charuco":
            raise BoardError(f"{self.describe()} is not a ChArUco board")
        board = cv2.aruco.CharucoBoard(
            (self.cols, self.rows),
            float(self.square_m),
            float(self.marker_m),
            aruco_dictionary(self.dictionary),
        )
        board.setLegacyPattern(self.legacy)
        return board

    def blocks(self, x_m: float = 0.0, y_m: float = 0.0) -> list[CellBlock]:
        """The printed pattern as cell blocks, its top-left corner at (x_m, y_m)."""
        sx, sy = self.squares
        if self.kind == "chessboard":
            i, j = np.mgrid[0:sy, 0:sx]
            return [CellBlock(x_m, y_m, self.square_m, (i + j) % 2 == 0)]
        board = self.charuco_board()
        px = 40  # per square, to read OpenCV's choice of black squares off its own render
        ref = board.generateImage((sx * px, sy * px), marginSize=0, borderBits=1)
        black = ref[1::px, 1::px][:sy, :sx] < 128
        out = [CellBlock(x_m, y_m, self.square_m, black)]
        d = board.getDictionary()
        n = d.markerSize + 2
        for corners, marker_id in zip(board.getObjPoints(), board.getIds().ravel(), strict=True):
            code = cv2.aruco.generateImageMarker(d, int(marker_id), n, borderBits=1) < 128
            x0, y0 = (float(v) for v in np.asarray(corners)[0, :2])
            out.append(CellBlock(x_m + x0, y_m + y0, self.marker_m / n, code))
        return out


# The board navapp's calibration steps start with (the 3D view's calibration panel, the
# device page): an A4 sheet of ``navapp print-board --board chessboard --cols 9 --rows 6
# --square-mm 25`` (OpenCV's sample board, 250 x 175 mm).
DEFAULT_BOARD = BoardSpec("chessboard", 9, 6, 0.025)


def board_pages(spec: BoardSpec, *, page: str = "a4", margin_m: float = 0.008) -> list[Page]:
    """One page with the board centred, its description and a scale bar above it.

    ``page="fit"`` makes the page just large enough (for print shops); otherwise the
    orientation is chosen to fit, or PrintError says what size would.
    """
    sx, sy = spec.squares
    bw, bh = sx * spec.square_m, sy * spec.square_m
    # findChessboardCorners needs white around the outer squares
    quiet = max(margin_m, 0.3 * spec.square_m) if spec.kind == "chessboard" else margin_m
    need_w, need_h = bw + 2 * quiet, bh + 2 * quiet + HEADER_M
    if page == "fit":
        width, height = max(need_w, 0.16), need_h
    else:
        for landscape in (False, True):
            width, height = page_size_m(page, landscape)
            if need_w <= width and need_h <= height:
                break
        else:
            raise PrintError(
                f"--page: the {bw * 1e3:.0f} x {bh * 1e3:.0f} mm board needs at least "
                f"{need_w * 1e3:.0f} x {need_h * 1e3:.0f} mm with its white border; "
                f"use a larger --page, --page fit, or a smaller --square-mm"
            )
    x0 = (width - bw) / 2
    y0 = HEADER_M + quiet + (height - need_h) / 2
    texts = [
        Label(margin_m, margin_m + 2.5e-3, 2.8e-3, f"navapp {spec.describe()}. Print at 100 %."),
        Label(
            margin_m,
            margin_m + 6.5e-3,
            2.5e-3,
            f"navapp calibrate intrinsics SRC {spec.cli_args()}",
        ),
    ]
    bar_len = min(0.1, width - 2 * margin_m - 45e-3)
    bar, bar_label = scale_bar(margin_m, margin_m + 11e-3, bar_len)
    rects: list[Rect] = list(bar)
    return [Page(width, height, tuple(spec.blocks(x0, y0)), tuple(rects), (*texts, bar_label))]


def print_board(
    spec: BoardSpec, out: str | Path, *, dpi: float = DEFAULT_DPI, page: str = "a4"
) -> list[Path]:
    """Write the board as a vector PDF or a PNG at ``dpi``; returns the files written."""
    return write_pages(
        board_pages(spec, page=page), out, dpi=dpi, title=f"navapp {spec.describe()}"
    )
