"""Printable sheets at true scale: tag36h11 stickers (``navapp print-tags``) and the writers
that boards share.

Why its own writers: a tag printed 3 % too large makes every distance 3 % wrong, so scale
is part of the product. A sheet is laid out in metres; the PDF is vector (exact at any
printer resolution, no heavy dependency: a small PDF writer below), the PNG is
rasterised at a stated DPI that is written into the file (``pHYs`` chunk). Cell edges
are snapped to whole pixels relative to each block's origin, so a black square of
``s`` metres is ``round(s * dpi / 0.0254)`` pixels wide: within half a pixel of true.

A body's kit (``navapp print-tags --coil multi``, ``--device rig.json``: the handhelds'
tags) puts each of its tags at its own size
beside where it goes: with several tags on one body, a sticker on the wrong mount is a
wrong layout, not a wrong id.

Tag image: OpenCV's ``DICT_APRILTAG_36h11`` marker (8x8 cells with its black border)
plus one white cell around it; ``size_m`` is the black square, 8 of the 10 cells
(docs/design.md). The label under each tag marks the bottom of the printed image.
"""

from __future__ import annotations

import re
import struct
import zlib
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from navapp import atomicio
from navapp.coilmesh import CoilSpec, figure8_coil
from navapp.config import Rig, is_device_body
from navapp.errors import UserError

INCH_M = 0.0254
PT_M = INCH_M / 72.0  # one PDF point
DEFAULT_DPI = 600
PAGE_SIZES_MM = {"a4": (210.0, 297.0), "a3": (297.0, 420.0), "letter": (215.9, 279.4)}
TAG36H11_IDS = 587
MIN_CELL_PX = 3  # fewer pixels per cell than this and the PNG is too coarse to print
CUT_GREY = 0.7  # light grey of cut guides: far from black, ignored by detectors
SCALE_BAR_M = 0.1
HELVETICA_CAP = 0.72  # cap height of Helvetica per unit of font size


class PrintError(UserError):
    """A sheet that cannot be made as asked (bad ids, does not fit the page, too coarse)."""


@dataclass(frozen=True)
class CellBlock:
    """A grid of square cells, ``cells[r, c]`` True = black; (x_m, y_m) is its top-left
    corner on the page, measured from the page's top-left, y down."""

    x_m: float
    y_m: float
    cell_m: float
    cells: np.ndarray  # (rows, cols) bool


@dataclass(frozen=True)
class Rect:
    """A filled rectangle, ``grey`` 0 = black, 1 = white."""

    x_m: float
    y_m: float
    w_m: float
    h_m: float
    grey: float = 0.0


@dataclass(frozen=True)
class Label:
    """One line of text; (x_m, y_m) is the left end of its baseline."""

    x_m: float
    y_m: float
    height_m: float
    text: str


@dataclass(frozen=True)
class Page:
    width_m: float
    height_m: float
    blocks: tuple[CellBlock, ...] = ()
    rects: tuple[Rect, ...] = ()
    labels: tuple[Label, ...] = ()


def page_size_m(name: str, landscape: bool = False) -> tuple[float, float]:
    """Page (width, height) in metres for a name in ``PAGE_SIZES_MM``."""
    if name not in PAGE_SIZES_MM:
        raise PrintError(f"page: unknown size {name!r} (known: {', '.join(PAGE_SIZES_MM)}, fit)")
    w, h = (v * 1e-3 for v in PAGE_SIZES_MM[name])
    return (h, w) if landscape else (w, h)


def parse_ids(text: str) -> list[int]:
    """``"0-4,10"`` -> [0, 1, 2, 3, 4, 10]; order kept, duplicates dropped (one body must
    never carry the same id twice)."""
    ids: list[int] = []
    for part in text.replace(" ", "").split(","):
        m = re.fullmatch(r"(\d+)(?:-(\d+))?", part)
        if not m:
            raise PrintError(f"--ids: {part!r} is not an id or a range like 0-4")
        lo = int(m.group(1))
        hi = int(m.group(2)) if m.group(2) is not None else lo
        if hi < lo:
            raise PrintError(f"--ids: range {part!r} runs backwards")
        if hi >= TAG36H11_IDS:
            raise PrintError(f"--ids: {hi} is not a tag36h11 id (0..{TAG36H11_IDS - 1})")
        ids.extend(i for i in range(lo, hi + 1) if i not in ids)
    if not ids:
        raise PrintError("--ids: no ids given")
    return ids


def tag_cells(tag_id: int) -> np.ndarray:
    """(10, 10) bool, True = black: the printed tag36h11 image, row 0 at the top."""
    if not 0 <= tag_id < TAG36H11_IDS:
        raise PrintError(f"tag id {tag_id} is not a tag36h11 id (0..{TAG36H11_IDS - 1})")
    d = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11)
    code = cv2.aruco.generateImageMarker(d, int(tag_id), 8, borderBits=1)
    return np.pad(code < 128, 1, constant_values=False)


def outline(x_m: float, y_m: float, w_m: float, h_m: float, line_m: float) -> list[Rect]:
    """Four thin grey bars just outside the box (x, y, w, h): a cut guide that leaves the
    box itself (a tag's white border) untouched."""
    g, t = CUT_GREY, line_m
    return [
        Rect(x_m - t, y_m - t, w_m + 2 * t, t, g),
        Rect(x_m - t, y_m + h_m, w_m + 2 * t, t, g),
        Rect(x_m - t, y_m, t, h_m, g),
        Rect(x_m + w_m, y_m, t, h_m, g),
    ]


def scale_bar(x_m: float, y_m: float, length_m: float) -> tuple[list[Rect], Label]:
    """A black bar of exactly ``length_m`` with end ticks, to check the print with a ruler."""
    bar, tick = 0.6e-3, 3e-3
    rects = [
        Rect(x_m, y_m, length_m, bar),
        Rect(x_m, y_m - tick / 2, bar, tick + bar),
        Rect(x_m + length_m - bar, y_m - tick / 2, bar, tick + bar),
    ]
    label = Label(
        x_m + length_m + 2e-3, y_m + 1.2e-3, 2.5e-3, f"<- {length_m * 1e3:.0f} mm when printed"
    )
    return rects, label


def tag_sheet(
    ids: Sequence[int],
    size_m: float,
    *,
    page: str = "a4",
    margin_m: float = 0.010,
    labels: bool = True,
) -> list[Page]:
    """Lay tags of black-square edge ``size_m`` on as many pages as needed."""
    if not 0.003 <= size_m <= 0.5:
        raise PrintError(f"--size-mm: {size_m * 1e3:g} mm is not a plausible tag size (3..500)")
    width, height = page_size_m(page)
    cell = size_m / 8.0
    tag_w = 10 * cell
    gap = max(4e-3, 2 * cell)
    label_h = min(max(0.1 * size_m, 2.0e-3), 4.0e-3) if labels else 0.0
    pitch_x = tag_w + gap
    pitch_y = tag_w + gap + (label_h * 1.6 if labels else 0.0)
    header_h = 12e-3
    usable_w = width - 2 * margin_m
    usable_h = height - 2 * margin_m - header_h
    n_cols = int((usable_w + gap) // pitch_x)
    n_rows = int((usable_h + gap) // pitch_y)
    if n_cols < 1 or n_rows < 1:
        raise PrintError(
            f"--size-mm: a {size_m * 1e3:g} mm tag ({tag_w * 1e3:.1f} mm with its white border) "
            f"does not fit on {page} with {margin_m * 1e3:g} mm margins"
        )
    per_page = n_cols * n_rows
    pages = []
    for p0 in range(0, len(ids), per_page):
        blocks: list[CellBlock] = []
        rects: list[Rect] = []
        texts: list[Label] = []
        title = (
            f"navapp tag36h11, black square {size_m * 1e3:g} mm (8 of 10 cells). "
            "Print at 100 % / actual size, no fit-to-page."
        )
        texts.append(Label(margin_m, margin_m + 3e-3, 3e-3, title))
        bar_len = min(SCALE_BAR_M, usable_w - 45e-3)
        bar_rects, bar_label = scale_bar(margin_m, margin_m + 7e-3, bar_len)
        rects += bar_rects
        texts.append(bar_label)
        for k, tag_id in enumerate(ids[p0 : p0 + per_page]):
            r, c = divmod(k, n_cols)
            x = margin_m + c * pitch_x
            y = margin_m + header_h + r * pitch_y
            blocks.append(CellBlock(x, y, cell, tag_cells(tag_id)))
            rects += outline(x, y, tag_w, tag_w, 0.15e-3)
            if labels:
                texts.append(
                    Label(
                        x, y + tag_w + 1.35 * label_h, label_h, f"id {tag_id}  {size_m * 1e3:g} mm"
                    )
                )
        pages.append(Page(width, height, tuple(blocks), tuple(rects), tuple(texts)))
    return pages


@dataclass(frozen=True)
class PlacedTag:
    """A tag of a body's kit: its id, black-square edge and where it goes (lines of text)."""

    id: int
    size_m: float
    where: tuple[str, ...]


def _kit_header(title: str, margin_m: float) -> tuple[list[Rect], list[Label]]:
    note = "Print at 100 % / actual size, no fit-to-page; black square = the size given."
    bar_rects, bar_label = scale_bar(margin_m, margin_m + 12e-3, SCALE_BAR_M)
    labels = [
        Label(margin_m, margin_m + 3e-3, 3e-3, title),
        Label(margin_m, margin_m + 7.5e-3, 2.5e-3, note),
        bar_label,
    ]
    return bar_rects, labels


def kit_sheet(
    title: str, tags: Sequence[PlacedTag], *, page: str = "a4", margin_m: float = 0.010
) -> list[Page]:
    """One row per tag: the tag at its own size, its id, size and placement to its right."""
    width, height = page_size_m(page)
    top, text_h, gap = margin_m + 16e-3, 3.0e-3, 6e-3
    rows: list[list[tuple[PlacedTag, float]]] = [[]]  # per page: (tag, y of its row)
    y = top
    for tag in tags:
        if not 0.003 <= tag.size_m <= 0.5:
            raise PrintError(f"tag {tag.id}: {tag.size_m * 1e3:g} mm is not a plausible size")
        row_h = max(1.25 * tag.size_m, (len(tag.where) + 1) * 1.6 * text_h)
        if y + row_h > height - margin_m and rows[-1]:
            rows.append([])
            y = top
        if y + row_h > height - margin_m or 1.25 * tag.size_m + gap > width - 2 * margin_m:
            raise PrintError(f"tag {tag.id}: {tag.size_m * 1e3:g} mm does not fit on {page}")
        rows[-1].append((tag, y))
        y += row_h + gap
    pages = []
    for page_rows in rows:
        rects, texts = _kit_header(title, margin_m)
        blocks = []
        for tag, y in page_rows:
            cell = tag.size_m / 8.0
            blocks.append(CellBlock(margin_m, y, cell, tag_cells(tag.id)))
            rects += outline(margin_m, y, 10 * cell, 10 * cell, 0.15e-3)
            x_text = margin_m + 10 * cell + gap
            lines = (f"id {tag.id}  {tag.size_m * 1e3:g} mm", *tag.where)
            texts += [
                Label(x_text, y + (k + 1) * 1.6 * text_h, text_h, line)
                for k, line in enumerate(lines)
            ]
        pages.append(Page(width, height, tuple(blocks), tuple(rects), tuple(texts)))
    return pages


def coil_kit(spec: CoilSpec) -> list[PlacedTag]:
    """The coil's tags (``coilmesh.figure8_coil``) with where each goes, in words and in the
    coil frame that rig.json declares."""
    _, tags = figure8_coil(spec)
    frame = "(coil frame: origin at the scalp-facing centre, +x along the handle, +z into the head)"
    return [
        PlacedTag(t.id, t.size_m, (t.where, placement(t.T_coil_tag, "coil frame"), frame))
        for t in tags
    ]


def placement(T_body_tag: np.ndarray, frame: str) -> str:
    """Where a tag sits on its body, in words: its centre (mm) and where its face looks."""
    c_mm, n = 1000.0 * T_body_tag[:3, 3], T_body_tag[:3, 2]
    return (
        f"centre at x {c_mm[0]:+.1f}, y {c_mm[1]:+.1f}, z {c_mm[2]:+.1f} mm, face "
        f"towards ({n[0]:+.2f}, {n[1]:+.2f}, {n[2]:+.2f}), {frame}"
    )


def print_kit(
    kit: Sequence[PlacedTag],
    name: str,
    note: str,
    out: str | Path,
    *,
    dpi: float = DEFAULT_DPI,
    page: str = "a4",
) -> list[Path]:
    """Write a body's kit page (every tag at its size and where it goes), titled with its
    ``name``, the ids and a ``note``; returns the files."""
    ids = ",".join(str(t.id) for t in kit)
    title = f"navapp {name}: tag36h11 ids {ids}, {note}"
    return write_pages(kit_sheet(title, kit, page=page), out, dpi=dpi, title=title)


def print_coil_kit(
    spec: CoilSpec, out: str | Path, *, dpi: float = DEFAULT_DPI, page: str = "a4"
) -> list[Path]:
    """Write the coil's kit page (every tag at its size and where it goes); returns the files."""
    kit = coil_kit(spec)
    return print_kit(kit, "coil kit", "each on its own mount", out, dpi=dpi, page=page)


def device_kit(rig: Rig) -> list[PlacedTag]:
    """The handhelds' tags (rig.json's ``device`` bodies) with where each goes, in the
    device body's frame."""
    out = []
    for body in rig.bodies.values():
        if not is_device_body(body.name):
            continue
        where = (
            f"on the handheld of body '{body.name}', facing away from the head "
            "(the screen's side), towards a rig camera behind the handheld"
        )
        rigid = "flat and rigid on the case: the camera's offset is learned once"
        out += [
            PlacedTag(t.id, t.size_m, (where, placement(t.T_body_tag, "body frame"), rigid))
            for t in body.tags
        ]
    if not out:
        raise PrintError("--device: the rig has no 'device' or 'device:<name>' body to print")
    return out


def print_device_kit(
    rig: Rig, out: str | Path, *, dpi: float = DEFAULT_DPI, page: str = "a4"
) -> list[Path]:
    """Write the handhelds' kit page (each device tag at its rig size); returns the files."""
    kit = device_kit(rig)
    return print_kit(kit, "handheld kit", "on the tablet or phone", out, dpi=dpi, page=page)


# ---------------------------------------------------------------- raster (PNG)


def rasterize(page: Page, dpi: float) -> np.ndarray:
    """The page as a grey uint8 image at ``dpi``; cells snapped to whole pixels."""
    ppm = dpi / INCH_M
    w_px, h_px = round(page.width_m * ppm), round(page.height_m * ppm)
    img = np.full((h_px, w_px), 255, np.uint8)
    for r in page.rects:
        x0, y0 = round(r.x_m * ppm), round(r.y_m * ppm)
        x1, y1 = round((r.x_m + r.w_m) * ppm), round((r.y_m + r.h_m) * ppm)
        x1, y1 = max(x1, x0 + 1), max(y1, y0 + 1)  # hairlines stay visible
        img[max(y0, 0) : max(y1, 0), max(x0, 0) : max(x1, 0)] = round(255 * r.grey)
    for b in page.blocks:
        ox, oy = round(b.x_m * ppm), round(b.y_m * ppm)
        rows, cols = b.cells.shape
        xs = ox + np.round(np.arange(cols + 1) * b.cell_m * ppm).astype(int)
        ys = oy + np.round(np.arange(rows + 1) * b.cell_m * ppm).astype(int)
        if np.min(np.diff(xs)) < MIN_CELL_PX:
            raise PrintError(
                f"--dpi: {dpi:g} dpi gives {b.cell_m * ppm:.1f} px cells "
                f"({b.cell_m * 1e3:.2f} mm); use a higher --dpi or PDF output"
            )
        for i in range(rows):
            for j in range(cols):
                img[ys[i] : ys[i + 1], xs[j] : xs[j + 1]] = 0 if b.cells[i, j] else 255
    for t in page.labels:
        h_px = max(t.height_m * ppm, 6.0)
        (_, th), _ = cv2.getTextSize("H", cv2.FONT_HERSHEY_SIMPLEX, 1.0, 1)
        scale = HELVETICA_CAP * h_px / th  # same cap height as the PDF's Helvetica
        thick = max(1, round(h_px / 10))
        org = (round(t.x_m * ppm), round(t.y_m * ppm))
        cv2.putText(img, t.text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, 0, thick, cv2.LINE_AA)
    return img


def _png_chunk(kind: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + kind + data + struct.pack(">I", zlib.crc32(kind + data))


def png_bytes(img: np.ndarray, dpi: float, comment: str = "") -> bytes:
    """PNG of ``img`` with its resolution (``pHYs``, pixels per metre) and a comment."""
    ok, buf = cv2.imencode(".png", img)
    if not ok:
        raise PrintError("png: encoding failed")
    raw = buf.tobytes()
    ppm = round(dpi / INCH_M)
    extra = _png_chunk(b"pHYs", struct.pack(">IIB", ppm, ppm, 1))
    if comment:
        extra += _png_chunk(b"tEXt", b"Comment\x00" + comment.encode("latin-1", "replace"))
    ihdr_end = 8 + 4 + 4 + 13 + 4
    return raw[:ihdr_end] + extra + raw[ihdr_end:]


def png_dpi(path: str | Path) -> float | None:
    """The DPI stored in a PNG's ``pHYs`` chunk, or None if it has none."""
    data = Path(path).read_bytes()
    pos = 8
    while pos + 8 <= len(data):
        (length,) = struct.unpack(">I", data[pos : pos + 4])
        kind = data[pos + 4 : pos + 8]
        if kind == b"pHYs":
            ppx, _, unit = struct.unpack(">IIB", data[pos + 8 : pos + 17])
            return ppx * INCH_M if unit == 1 else None
        if kind == b"IDAT":
            return None
        pos += 12 + length
    return None


# ---------------------------------------------------------------- vector (PDF)


def _pdf_escape(text: str) -> str:
    ascii_text = text.encode("ascii", "replace").decode("ascii")
    return ascii_text.replace("\\", "\\\\").replace("(", "\\(").replace(")", "\\)")


def _page_content(page: Page) -> bytes:
    """PDF drawing operators, in points, y up from the bottom-left of the page."""
    H = page.height_m
    out: list[str] = []

    def rect(x: float, y: float, w: float, h: float) -> None:
        out.append(f"{x / PT_M:.4f} {(H - y - h) / PT_M:.4f} {w / PT_M:.4f} {h / PT_M:.4f} re")

    for r in page.rects:
        out.append(f"{r.grey:.3f} g")
        rect(r.x_m, r.y_m, r.w_m, r.h_m)
        out.append("f")
    out.append("0 g")
    for b in page.blocks:
        for i, row in enumerate(b.cells):
            j = 0
            while j < len(row):
                if not row[j]:
                    j += 1
                    continue
                k = j
                while k < len(row) and row[k]:
                    k += 1
                rect(b.x_m + j * b.cell_m, b.y_m + i * b.cell_m, (k - j) * b.cell_m, b.cell_m)
                j = k
        out.append("f")
    for t in page.labels:
        size = t.height_m / PT_M
        x, y = t.x_m / PT_M, (H - t.y_m) / PT_M
        out.append(f"BT /F1 {size:.2f} Tf {x:.3f} {y:.3f} Td ({_pdf_escape(t.text)}) Tj ET")
    return "\n".join(out).encode("ascii")


def pdf_bytes(pages: Sequence[Page], title: str) -> bytes:
    """A vector PDF: one page per ``Page``, MediaBox at the page's true size."""
    objs: list[bytes] = []

    def add(body: bytes) -> int:
        objs.append(body)
        return len(objs)

    catalog = add(b"")  # filled in once the page tree's number is known
    pages_id = add(b"")
    font = add(b"<< /Type /Font /Subtype /Type1 /BaseFont /Helvetica >>")
    kids = []
    for page in pages:
        content = zlib.compress(_page_content(page))
        cid = add(
            f"<< /Length {len(content)} /Filter /FlateDecode >>\nstream\n".encode()
            + content
            + b"\nendstream"
        )
        box = f"[0 0 {page.width_m / PT_M:.4f} {page.height_m / PT_M:.4f}]"
        kids.append(
            add(
                f"<< /Type /Page /Parent {pages_id} 0 R /MediaBox {box} "
                f"/Resources << /Font << /F1 {font} 0 R >> >> /Contents {cid} 0 R >>".encode()
            )
        )
    # PrintScaling /None: viewers default to 100 % instead of "fit to page"
    objs[catalog - 1] = (
        f"<< /Type /Catalog /Pages {pages_id} 0 R "
        "/ViewerPreferences << /PrintScaling /None >> >>".encode()
    )
    kid_refs = " ".join(f"{k} 0 R" for k in kids)
    objs[pages_id - 1] = f"<< /Type /Pages /Kids [{kid_refs}] /Count {len(kids)} >>".encode()
    info = add(
        f"<< /Title ({_pdf_escape(title)}) /Creator (navapp) "
        "/Subject (vector, true scale: print at 100 %) >>".encode()
    )
    out = bytearray(b"%PDF-1.6\n%\xe2\xe3\xcf\xd3\n")
    offsets = []
    for n, body in enumerate(objs, start=1):
        offsets.append(len(out))
        out += f"{n} 0 obj\n".encode() + body + b"\nendobj\n"
    xref = len(out)
    out += f"xref\n0 {len(objs) + 1}\n0000000000 65535 f \n".encode()
    for off in offsets:
        out += f"{off:010d} 00000 n \n".encode()
    out += (
        f"trailer\n<< /Size {len(objs) + 1} /Root {catalog} 0 R /Info {info} 0 R >>\n"
        f"startxref\n{xref}\n%%EOF\n"
    ).encode()
    return bytes(out)


# ---------------------------------------------------------------- output


def write_pages(pages: Sequence[Page], out: str | Path, *, dpi: float, title: str) -> list[Path]:
    """Write ``pages`` as one PDF, or as PNGs (``name.png``, or ``name-1.png``... for
    several pages). Returns the files written."""
    out = Path(out)
    if not out.parent.is_dir():
        raise PrintError(f"{out}: folder {out.parent} does not exist")
    suffix = out.suffix.lower()
    if suffix == ".pdf":
        atomicio.write_bytes(out, pdf_bytes(pages, title))
        return [out]
    if suffix != ".png":
        raise PrintError(f"{out}: output must end in .pdf or .png")
    if not 72 <= dpi <= 4800:
        raise PrintError(f"--dpi: {dpi:g} is outside 72..4800")
    paths = (
        [out]
        if len(pages) == 1
        else [out.with_name(f"{out.stem}-{i + 1}{out.suffix}") for i in range(len(pages))]
    )
    for page, path in zip(pages, paths, strict=True):
        atomicio.write_bytes(path, png_bytes(rasterize(page, dpi), dpi, f"{title}; {dpi:g} dpi"))
    return paths


def print_tags(
    ids: Sequence[int],
    size_m: float,
    out: str | Path,
    *,
    dpi: float = DEFAULT_DPI,
    page: str = "a4",
    labels: bool = True,
) -> list[Path]:
    """Write a sheet of tag36h11 tags with black squares of ``size_m``; returns the files."""
    pages = tag_sheet(ids, size_m, page=page, labels=labels)
    title = f"navapp tag36h11 ids {','.join(map(str, ids))} black square {size_m * 1e3:g} mm"
    return write_pages(pages, out, dpi=dpi, title=title)
