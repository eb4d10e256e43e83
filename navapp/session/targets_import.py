"""Targets from a CSV file: the columns ``session.exports`` writes, or only names and points.

Every problem is one ``TargetImportError`` naming the file, the line and the column.
``PoseTarget`` is a target as other navigators store one (a line and a handle), read by
``brainsight.py`` and ``localite.py`` and placed on the anatomy by ``target_files.py``.
"""

from __future__ import annotations

import csv
import io
import math
from collections.abc import Callable, Iterable
from dataclasses import dataclass

import numpy as np

from navapp.session.exports import (
    TARGET_COLUMNS,
    TARGET_VECTORS,
    THRESHOLD_COLUMNS,
    csv_text_value,
)
from navapp.session.records import SessionError
from navapp.targeting import OnTargetThresholds, Target, ThresholdsError, text_problem


class TargetImportError(SessionError):
    """A targets file that cannot be imported; the message names the line and column."""


@dataclass(frozen=True, eq=False)
class PoseTarget:
    """A target read from another tool's file, in its file's space (metres, navapp's coil
    axes): ``origin`` on its line (a coil centre or a target point), ``axis`` into the head,
    ``handle`` the coil's +x; ``where`` names its line or element for error messages."""

    name: str
    origin: np.ndarray
    axis: np.ndarray
    handle: np.ndarray
    where: str


def _csv_rows(
    reader: csv.DictReader, where: str, lines: list[str], cols: list[str]
) -> Iterable[dict]:
    """The reader's rows; a cell over the csv module's size limit is one line naming it."""
    it = iter(reader)
    while True:
        try:
            row = next(it)
        except StopIteration:
            return
        except csv.Error as e:
            raise TargetImportError(_csv_error(e, reader.line_num, where, lines, cols)) from None
        yield row


def _csv_error(e: csv.Error, n: int, where: str, lines: list[str], cols: list[str]) -> str:
    """One line for a csv.Error; a cell over the size limit is found and named (the
    reader's line count may lag behind the line that holds it)."""
    limit = csv.field_size_limit()
    if "field limit" not in str(e):
        return f"{where}: line {n}: not CSV ({e})"
    for k in range(max(n, 1) - 1, len(lines)):
        cells = lines[k].split(",")
        i = next((i for i, c in enumerate(cells) if len(c) > limit), None)
        if i is not None:
            col = f", column {cols[i]}" if i < len(cols) else ""
            return f"{where}: line {k + 1}{col}: a cell longer than {limit} characters"
    return f"{where}: line {n}: a cell longer than {limit} characters"


def read_targets_csv(
    text: str,
    where: str = "targets.csv",
    complete: Callable[[str, np.ndarray], Target] | None = None,
    check: Callable[[np.ndarray], str | None] | None = None,
    max_rows: int | None = None,
) -> list[Target]:
    """Targets from CSV: ``name`` and ``point_mri_{x,y,z}_mm`` are required (MRI frame, mm);
    ``entry_mri_*_mm``, ``axis_mri_*``, ``handle_mri_*``, ``normal_mri_*`` and ``source``
    are optional (all of the orientation or none). Without them, ``complete(name, point_m)``
    makes the target (entry, axis and handle from the anatomy). ``check(point_m)`` says why
    a point is implausible (or None). Errors name line and column.
    """
    text = text.lstrip("\ufeff")
    lines = text.splitlines()
    reader = csv.DictReader(io.StringIO(text))
    try:
        header = reader.fieldnames
    except csv.Error as e:
        raise TargetImportError(_csv_error(e, reader.line_num, where, lines, [])) from None
    cols = [c.strip() for c in (header or [])]
    if not cols:
        raise TargetImportError(f"{where}: empty file (expected a header line)")
    reader.fieldnames = cols
    need = ["name", "point_mri_x_mm", "point_mri_y_mm", "point_mri_z_mm"]
    missing = [c for c in need if c not in cols]
    if missing:
        raise TargetImportError(
            f"{where}: line 1: missing column(s) {', '.join(missing)} (have: {', '.join(cols)})"
        )
    orient = [c for c in TARGET_COLUMNS if c.startswith(TARGET_VECTORS[1:])]
    has = [c for c in orient if c in cols]
    if has and len(has) != len(orient):
        lack = [c for c in orient if c not in cols]
        raise TargetImportError(
            f"{where}: line 1: orientation columns incomplete: missing {', '.join(lack)}"
        )
    if not has and complete is None:
        raise TargetImportError(
            f"{where}: line 1: no orientation columns and no anatomy to derive them from"
        )
    out = []
    for row in _csv_rows(reader, where, lines, cols):
        n = reader.line_num

        def num(c: str, row: dict = row, n: int = n) -> float:
            return number_cell(row.get(c) or "", f"{where}: line {n}, column {c}")

        if not any((v or "").strip() for v in row.values() if isinstance(v, str)):
            continue
        if max_rows is not None and len(out) >= max_rows:
            raise TargetImportError(f"{where}: line {n}: more than {max_rows} targets in one file")
        name = csv_text_value((row.get("name") or "").strip())
        if not name:
            raise TargetImportError(f"{where}: line {n}, column name: empty")
        for problem in (
            text_problem(name, "name"),
            text_problem(row.get("source") or "", "source"),
        ):
            if problem:
                raise TargetImportError(f"{where}: line {n}, column {problem}")
        vec = {
            k: np.array(
                [
                    num(f"{k}_{a}_mm" if k in ("point_mri", "entry_mri") else f"{k}_{a}")
                    for a in "xyz"
                ]
            )
            for k in (TARGET_VECTORS if has else TARGET_VECTORS[:1])
        }
        point = vec["point_mri"] * 1e-3
        problem = check(point) if check is not None else None
        if problem:
            raise TargetImportError(f"{where}: line {n}, columns point_mri_x..z_mm: {problem}")
        given = [c for c in THRESHOLD_COLUMNS if (row.get(c) or "").strip()]
        try:
            th = _row_thresholds({c: num(c) for c in given})
        except ThresholdsError as e:
            raise TargetImportError(f"{where}: line {n}: {e}") from None
        if not has:
            try:
                placed = complete(name, point)  # type: ignore[misc]
            except (ValueError, ArithmeticError) as e:
                raise TargetImportError(f"{where}: line {n}: cannot place {name!r}: {e}") from None
            out.append(placed.with_thresholds(th))
            continue
        dirs = {}
        for k in ("axis_mri", "handle_mri", "normal_mri"):
            norm = float(np.linalg.norm(vec[k]))
            if not 0.9 < norm < 1.1:
                raise TargetImportError(
                    f"{where}: line {n}, columns {k}_x..z: expected a unit vector, "
                    f"length {norm:.3g}"
                )
            dirs[k] = vec[k] / norm
        source = csv_text_value((row.get("source") or "").strip()) or "import"
        out.append(
            Target(
                name,
                point,
                vec["entry_mri"] * 1e-3,
                dirs["axis_mri"],
                dirs["handle_mri"],
                dirs["normal_mri"],
                source,
                th,
            )
        )
    return out


def number_cell(raw: str, at: str, what: str = "a number") -> float:
    """A cell as a finite number, else one line ``<at>: expected <what>, got ...``
    (Brainsight's ``(null)``: no value)."""
    raw = raw.strip()
    try:
        v = float(raw)
    except ValueError:
        got = "no value" if raw == "(null)" else f"got {raw!r:.40}"
        raise TargetImportError(f"{at}: expected {what}, {got}") from None
    if not math.isfinite(v):
        raise TargetImportError(f"{at}: not finite ({_cut(raw)})")
    return v


def _cut(text: str, n: int = 40) -> str:
    """A cell for an error message: a 1000-digit number is shown by its length."""
    return text if len(text) <= n else f"a number of {len(text)} characters"


def _row_thresholds(cells: dict[str, float]) -> OnTargetThresholds | None:
    """A row's own limits from its ``th_*`` cells (missing ones: the defaults), or None."""
    if not cells:
        return None
    values = OnTargetThresholds().to_json()
    for c, v in cells.items():
        f, i = THRESHOLD_COLUMNS[c]
        if i is None:
            values[f] = v
        else:
            values[f][i] = v
    return OnTargetThresholds.from_json(values)
