"""Target import from any file navapp reads, the format told from the content.

navapp's own targets CSV (``targets_import``), a CSV of MNI coordinates (``name,x,y,z``,
MNI152 millimetres, as published TMS coordinates mostly are), a Brainsight text export
(``brainsight``) and a Localite ``InstrumentMarkerList`` (``localite``). MNI coordinates
reach the subject through the MRI frame: the template's MRI frame is MNI305 (MNI152 is
mapped by FreeSurfer's matrix, ``targeting.MNI305_TO_MNI152_MM``) and ``T_head_mri``, the
registration, carries it into the head; a subject's own MRI has no MNI transform here, so
an MNI file then gets a one-line error. Every error names the file and the line (or
element) and field, and the file is read whole before any target is returned, so a bad
file adds nothing.
"""

from __future__ import annotations

import csv
import io
from collections.abc import Callable
from dataclasses import replace

import numpy as np

from navapp.anatomy.errors import AnatomyError
from navapp.geometry import transform_points
from navapp.session.brainsight import read_brainsight_targets
from navapp.session.localite import read_instrument_markers
from navapp.session.spaces import TEMPLATE_SPACE
from navapp.session.targets_import import (
    PoseTarget,
    TargetImportError,
    csv_text_value,
    number_cell,
    read_targets_csv,
)
from navapp.targeting import MNI152_TO_MNI305_MM, Target, text_problem

FORMATS = ("navapp", "mni", "brainsight", "localite")
MNI_COLUMNS = ("name", "x", "y", "z")
UNKNOWN = (
    "unknown target file format (expected a navapp targets CSV, an MNI CSV name,x,y,z, "
    "a Brainsight text export or a Localite InstrumentMarker XML)"
)

Complete = Callable[[str, np.ndarray], Target]  # (name, point_mri in m) -> Target
Place = Callable[[PoseTarget], Target]  # a line and a handle in the MRI frame -> Target
Check = Callable[[np.ndarray], str | None]


def detect_format(text: str, where: str) -> str:
    """``navapp``, ``mni``, ``brainsight`` or ``localite``, from the first lines."""
    head = text.lstrip("\ufeff").lstrip()
    if head.startswith("<"):
        return "localite"
    first = head.splitlines()[0] if head else ""
    if first.startswith("#"):
        lines = head.splitlines()
        if any(ln.startswith(("# Version:", "# Target Name")) for ln in lines[:50]):
            return "brainsight"
        raise TargetImportError(f"{where}: {UNKNOWN}")
    if not first.strip():
        raise TargetImportError(f"{where}: empty file (expected a header line)")
    cells = [c.strip().strip('"').strip().lower() for c in first.split(",")]
    if "point_mri_x_mm" in cells:
        return "navapp"
    if all(c in cells for c in MNI_COLUMNS):
        return "mni"
    if len(cells) > 1:
        have = ", ".join(cells)
        have = have if len(have) <= 80 else have[:77] + "..."
        raise TargetImportError(
            f"{where}: line 1: missing column(s): navapp's point_mri_x_mm, point_mri_y_mm, "
            f"point_mri_z_mm or MNI name, x, y, z (have: {have})"
        )
    raise TargetImportError(f"{where}: {UNKNOWN}")


def read_target_file(
    text: str,
    where: str,
    complete: Complete,
    place: Place,
    check: Check | None = None,
    mri_space: str = TEMPLATE_SPACE,
    max_rows: int | None = None,
) -> list[Target]:
    """The targets of a file of any format above. ``complete`` makes a target at a cortex
    point (a navapp CSV without orientation, an MNI CSV); ``place`` one from another
    navigator's line and handle; ``check`` says why a point is implausible."""
    fmt = detect_format(text, where)
    if fmt == "navapp":
        return read_targets_csv(text, where, complete, check, max_rows)
    if fmt == "mni":
        return _read_mni_csv(text, where, complete, check, mri_space, max_rows)
    read = read_brainsight_targets if fmt == "brainsight" else read_instrument_markers
    space, poses = read(text, where)
    if max_rows is not None and len(poses) > max_rows:
        raise TargetImportError(f"{where}: more than {max_rows} targets in one file")
    if space == "mni152":
        _need_template(mri_space, where)
        poses = [_mni152_to_mri(p) for p in poses]
    out = []
    for p in poses:
        problem = text_problem(p.name, "name")
        if problem:
            raise TargetImportError(f"{p.where}: {problem}")
        try:
            out.append(place(p))
        except (AnatomyError, ValueError, ArithmeticError) as e:
            raise TargetImportError(f"{p.where}: cannot place {p.name!r}: {e}") from None
    return out


def _need_template(mri_space: str, where: str) -> None:
    if mri_space != TEMPLATE_SPACE:
        raise TargetImportError(
            f"{where}: MNI coordinates need the template brain (this subject's MRI has no "
            "MNI transform)"
        )


def _mni305_from_mni152_mm(p_mm: np.ndarray) -> np.ndarray:
    return transform_points(MNI152_TO_MNI305_MM, p_mm)


def _mni152_to_mri(p: PoseTarget) -> PoseTarget:
    """A pose in MNI152 as one in the template's MRI frame (MNI305)."""
    L = MNI152_TO_MNI305_MM[:3, :3]
    origin = _mni305_from_mni152_mm(p.origin * 1e3) * 1e-3
    axis = L @ p.axis
    return PoseTarget(p.name, origin, axis / np.linalg.norm(axis), L @ p.handle, p.where)


def _read_mni_csv(
    text: str,
    where: str,
    complete: Complete,
    check: Check | None,
    mri_space: str,
    max_rows: int | None,
) -> list[Target]:
    """``name,x,y,z`` rows (MNI152 mm): each a target at the nearest cortex point."""
    _need_template(mri_space, where)
    reader = csv.reader(io.StringIO(text.lstrip("\ufeff")))
    try:
        header = [c.strip().lower() for c in next(reader)]
        rows = [(reader.line_num, r) for r in reader]
    except csv.Error as e:
        raise TargetImportError(f"{where}: line {reader.line_num}: not CSV ({e})") from None
    col = {c: header.index(c) for c in MNI_COLUMNS}
    out = []
    for n, row in rows:
        if not any(c.strip() for c in row):
            continue
        if max_rows is not None and len(out) >= max_rows:
            raise TargetImportError(f"{where}: line {n}: more than {max_rows} targets in one file")

        def cell(c: str, row: list[str] = row) -> str:
            i = col[c]
            return row[i].strip() if i < len(row) else ""

        name = csv_text_value(cell("name"))
        if not name:
            raise TargetImportError(f"{where}: line {n}, column name: empty")
        problem = text_problem(name, "name")
        if problem:
            raise TargetImportError(f"{where}: line {n}, column {problem}")
        xyz = [
            number_cell(cell(c), f"{where}: line {n}, column {c}", "a number (MNI mm)")
            for c in "xyz"
        ]
        point = _mni305_from_mni152_mm(np.array(xyz)) * 1e-3
        problem = check(point) if check is not None else None
        if problem:
            raise TargetImportError(f"{where}: line {n}, columns x..z: {problem}")
        try:
            t = complete(name, point)
        except (AnatomyError, ValueError, ArithmeticError) as e:
            raise TargetImportError(f"{where}: line {n}: cannot place {name!r}: {e}") from None
        out.append(replace(t, source="mni152"))
    return out
