"""Printable kit: tags and boards at true scale, read back from the files written."""

from __future__ import annotations

import re
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest

from navapp.calibration.boards import BoardError, BoardSpec, board_pages
from navapp.cli import main
from navapp.printkit import (
    INCH_M,
    PT_M,
    Page,
    PrintError,
    parse_ids,
    png_dpi,
    rasterize,
    tag_cells,
    tag_sheet,
)

IDS = [0, 1, 2, 3, 4, 10]


def _black_squares_px(img: np.ndarray) -> list[tuple[int, int, int, int]]:
    """Bounding boxes (x, y, w, h) of the large square dark connected regions: each tag's
    black square is one (its border ring joins the black data cells)."""
    n, _, stats, _ = cv2.connectedComponentsWithStats((img < 128).astype(np.uint8), 8)
    boxes = [tuple(int(v) for v in stats[k, :4]) for k in range(1, n)]
    boxes = [b for b in boxes if abs(b[2] - b[3]) <= 2]  # not the scale bar, not text
    big = max(b[2] for b in boxes)
    return sorted((b for b in boxes if b[2] > 0.8 * big), key=lambda b: (b[1], b[0]))


def test_png_tag_black_square_is_24_mm_at_the_stated_dpi(tmp_path, capsys):
    out = tmp_path / "tags.png"
    assert main(["print-tags", "--ids", "0-4,10", "--size-mm", "24", "--out", str(out)]) == 0
    assert "6 tag36h11 tags" in capsys.readouterr().out
    dpi = png_dpi(out)
    assert dpi == pytest.approx(600, rel=1e-5)
    img = cv2.imread(str(out), cv2.IMREAD_GRAYSCALE)
    assert img.shape == (round(0.297 / INCH_M * 600), round(0.210 / INCH_M * 600))  # A4
    boxes = _black_squares_px(img)
    assert len(boxes) == 6
    half_px_mm = 0.5 * 25.4 / dpi
    for _, _, w, h in boxes:
        assert abs(w * 25.4 / dpi - 24.0) <= half_px_mm + 1e-9
        assert abs(h * 25.4 / dpi - 24.0) <= half_px_mm + 1e-9
    small = cv2.resize(img, None, fx=0.25, fy=0.25, interpolation=cv2.INTER_AREA)
    aruco = cv2.aruco.ArucoDetector(
        cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11)
    )
    _, ids, _ = aruco.detectMarkers(small)
    assert sorted(ids.ravel().tolist()) == IDS
    pyapriltags = pytest.importorskip("pyapriltags")
    found = pyapriltags.Detector(families="tag36h11").detect(small)
    assert sorted(d.tag_id for d in found) == IDS


def test_png_dpi_is_readable_by_pillow(tmp_path):
    image = pytest.importorskip("PIL.Image")
    out = tmp_path / "tags.png"
    assert (
        main(["print-tags", "--ids", "7", "--size-mm", "30", "--dpi", "300", "--out", str(out)])
        == 0
    )
    with image.open(out) as im:
        assert im.info["dpi"][0] == pytest.approx(300, rel=1e-4)


def _pdf_pages(data: bytes) -> list[tuple[list[float], list[tuple[float, ...]]]]:
    """Each page's MediaBox and the black rectangles of its content, in points; checks
    the cross-reference table on the way."""
    assert data.startswith(b"%PDF-1.6")
    assert b"/PrintScaling /None" in data  # viewers print at 100 % by default
    xref = int(re.search(rb"startxref\s+(\d+)", data).group(1))
    table = data[xref:].split(b"trailer")[0].split(b"\n")[3:]
    for n, row in enumerate(r for r in table if r.strip()):
        off = int(row[:10])
        assert data[off:].startswith(f"{n + 1} 0 obj".encode())
    pages = []
    for m in re.finditer(rb"/MediaBox \[([^\]]+)\].*?/Contents (\d+) 0 R", data):
        box = [float(v) for v in m.group(1).split()]
        obj = re.search(rb"\n%d 0 obj\n<< /Length (\d+) [^>]*>>\nstream\n" % int(m.group(2)), data)
        start = obj.end()
        content = zlib.decompress(data[start : start + int(obj.group(1))]).decode()
        black, rects = False, []
        for line in content.splitlines():
            if line.endswith(" g"):
                black = float(line.split()[0]) == 0.0
            elif line.endswith(" re") and black:
                rects.append(tuple(float(v) for v in line.split()[:4]))
        pages.append((box, rects))
    return pages


def test_pdf_tag_is_vector_at_true_size(tmp_path):
    out = tmp_path / "tags.pdf"
    assert main(["print-tags", "--ids", "0-4,10", "--size-mm", "24", "--out", str(out)]) == 0
    ((box, rects),) = _pdf_pages(out.read_bytes())
    assert box[2] * PT_M == pytest.approx(0.210, abs=1e-6)
    assert box[3] * PT_M == pytest.approx(0.297, abs=1e-6)
    block = tag_sheet(IDS, 0.024)[0].blocks[0]
    x0 = block.x_m / PT_M
    y_top = box[3] - block.y_m / PT_M
    tag = [
        r
        for r in rects
        if x0 - 1e-6 <= r[0] <= x0 + 0.030 / PT_M and y_top - 0.030 / PT_M <= r[1] <= y_top
    ]
    left = min(r[0] for r in tag)
    right = max(r[0] + r[2] for r in tag)
    bottom = min(r[1] for r in tag)
    top = max(r[1] + r[3] for r in tag)
    assert (right - left) * PT_M == pytest.approx(0.024, abs=1e-6)
    assert (top - bottom) * PT_M == pytest.approx(0.024, abs=1e-6)
    assert (left - x0) * PT_M == pytest.approx(0.003, abs=1e-6)  # one white cell


def test_tag_image_is_opencv_marker_with_white_border():
    cells = tag_cells(10)
    assert cells.shape == (10, 10)
    assert not cells[0].any() and not cells[-1].any() and not cells[:, 0].any()
    assert cells[1, 1:9].all() and cells[8, 1:9].all()  # the black border ring
    d = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11)
    np.testing.assert_array_equal(cells[1:9, 1:9], cv2.aruco.generateImageMarker(d, 10, 8) < 128)


def test_ids_parsing_and_bad_requests(tmp_path, capsys):
    assert parse_ids("0-4,10") == IDS
    assert parse_ids("3,3,1-2") == [3, 1, 2]
    for bad in ("a", "4-2", "590", ""):
        with pytest.raises(PrintError):
            parse_ids(bad)
    assert (
        main(["print-tags", "--ids", "0", "--size-mm", "400", "--out", str(tmp_path / "t.pdf")])
        == 2
    )
    err = capsys.readouterr().err.strip()
    assert err.startswith("error: --size-mm") and "\n" not in err
    assert (
        main(["print-tags", "--ids", "0", "--size-mm", "24", "--out", str(tmp_path / "t.svg")]) == 2
    )
    assert "t.svg" in capsys.readouterr().err
    with pytest.raises(PrintError, match="--dpi"):
        rasterize(tag_sheet([0], 0.003)[0], dpi=150)


def test_many_tags_make_several_png_pages(tmp_path):
    out = tmp_path / "sheet.png"
    assert (
        main(["print-tags", "--ids", "0-59", "--size-mm", "40", "--dpi", "100", "--out", str(out)])
        == 0
    )
    pages = sorted(tmp_path.glob("sheet-*.png"))
    assert len(pages) == len(tag_sheet(range(60), 0.040)) > 1


def test_charuco_board_matches_opencv_rendering():
    for legacy in (False, True):
        spec = BoardSpec("charuco", 6, 8, 0.04, 0.02, legacy=legacy)
        px = 80  # per square: marker cells are whole pixels
        img = rasterize(Page(6 * 0.04, 8 * 0.04, tuple(spec.blocks())), px / 0.04 * INCH_M)
        ref = spec.charuco_board().generateImage((6 * px, 8 * px), marginSize=0, borderBits=1)
        np.testing.assert_array_equal(img, ref)


@pytest.mark.parametrize(
    "args",
    [
        ["--board", "chessboard", "--cols", "9", "--rows", "6", "--square-mm", "25"],
        [
            "--board",
            "charuco",
            "--cols",
            "5",
            "--rows",
            "7",
            "--square-mm",
            "35",
            "--marker-mm",
            "20",
        ],
    ],
)
def test_printed_board_is_detected_at_true_scale(tmp_path, args, capsys):
    out = tmp_path / "board.png"
    assert main(["print-board", *args, "--out", str(out), "--dpi", "150"]) == 0
    printed = capsys.readouterr().out
    assert "calibrate with: navapp calibrate intrinsics SRC " + " ".join(args) in printed
    dpi = png_dpi(out)
    img = cv2.imread(str(out), cv2.IMREAD_GRAYSCALE)
    if args[1] == "chessboard":
        ok, corners = cv2.findChessboardCorners(img, (9, 6))
        assert ok
        step_px = np.linalg.norm(np.diff(corners.reshape(6, 9, 2), axis=1), axis=-1).mean()
        square_m = 0.025
    else:
        spec = BoardSpec("charuco", 5, 7, 0.035, 0.02)
        cc, ci, _, _ = cv2.aruco.CharucoDetector(spec.charuco_board()).detectBoard(img)
        assert len(ci) == 24
        order = np.argsort(ci.ravel())
        step_px = np.linalg.norm(
            np.diff(cc.reshape(-1, 2)[order].reshape(6, 4, 2), axis=1), axis=-1
        ).mean()
        square_m = 0.035
    assert step_px / dpi * INCH_M == pytest.approx(square_m, abs=0.5 * INCH_M / dpi)


def test_board_pdf_and_page_errors(tmp_path, capsys):
    out = tmp_path / "board.pdf"
    args = [
        "--board",
        "charuco",
        "--cols",
        "5",
        "--rows",
        "7",
        "--square-m",
        "0.04",
        "--marker-m",
        "0.02",
    ]
    assert main(["print-board", *args, "--out", str(out)]) == 2  # 200x280 mm: not on A4
    err = capsys.readouterr().err
    assert "--page fit" in err  # and the old metres spelling still works, with a notice:
    assert "navapp: --square-m (metres) is deprecated; use --square-mm 40 (millimetres)" in err
    assert "--marker-m (metres) is deprecated; use --marker-mm 20" in err
    assert main(["print-board", *args, "--page", "fit", "--out", str(out)]) == 0
    ((box, rects),) = _pdf_pages(out.read_bytes())
    page = board_pages(BoardSpec("charuco", 5, 7, 0.04, 0.02), page="fit")[0]
    assert box[2] * PT_M == pytest.approx(page.width_m, abs=1e-6)
    assert len(rects) > 17 * 6
    with pytest.raises(BoardError, match="--marker-mm"):
        BoardSpec("charuco", 5, 7, 0.04)
    with pytest.raises(BoardError, match="--dict"):
        BoardSpec("charuco", 5, 7, 0.04, 0.02, "DICT_NOPE")
    assert (
        main(
            [
                "print-board",
                "--board",
                "chessboard",
                "--cols",
                "1",
                "--rows",
                "6",
                "--square-mm",
                "20",
                "--out",
                str(tmp_path / "b.png"),
            ]
        )
        == 2
    )
    assert "--cols/--rows" in capsys.readouterr().err


def test_png_dpi_absent(tmp_path):
    p = tmp_path / "plain.png"
    cv2.imwrite(str(p), np.zeros((4, 4), np.uint8))
    assert png_dpi(Path(p)) is None
