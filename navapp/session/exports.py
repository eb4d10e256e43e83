"""Targets and pulses of a session as CSV and JSON (``navapp export-session``, the app).

The columns follow Brainsight and Localite exports: time, target, position, orientation,
distance to target, angular errors, with the unit in every column name (``_mm``, ``_deg``).
Every file states its space: a ``mri_space`` column in the CSVs (``MNI305`` for the
template brain, ``subject`` for a patient's MRI; a column, not a comment line, so pandas
and spreadsheets read the files as they are) and ``frames`` in the JSON. Coil poses are
also whole 4x4 matrices, ``T_head_coil_RC`` and ``T_mri_coil_RC`` (row R, column C;
translation in mm, navapp's coil axes), the MRI one from ``spaces.rigid_mri_pose``.
Columns are only ever appended, so readers of older files keep working.
Text cells never start a spreadsheet formula (``csv_text_cell``).
"""

from __future__ import annotations

import csv
import io
from pathlib import Path
from typing import Any

import numpy as np

from navapp import atomicio
from navapp.geometry import quat_wxyz_from_R, transform_points
from navapp.session.pulse_fields import MEP_FIELDS, pulse_extras, pulse_T_mri_coil
from navapp.session.records import SessionError, iso_time
from navapp.session.spaces import COIL_AXES_TEXT, FRAME_TEXT, TEMPLATE_SPACE
from navapp.session.state import SessionState
from navapp.targeting import OnTargetThresholds, Target, coil_pose_for_target


def _xyz(prefix: str, v: np.ndarray | None, scale: float = 1e3, unit: str = "mm") -> dict:
    """x, y, z columns: millimetres to 0.1 um, unit vectors (no unit) to 1e-7."""
    names = [f"{prefix}_{a}_{unit}" if unit else f"{prefix}_{a}" for a in "xyz"]
    if v is None:
        return dict.fromkeys(names)
    digits = 4 if unit else 7
    return {n: round(float(x) * scale, digits) for n, x in zip(names, v, strict=True)}


def matrix_cells(prefix: str, T_m: np.ndarray | None) -> dict:
    """The 16 cells ``prefix_RC`` of a pose (row R, column C): the translation in mm to
    0.1 um, the rotation to 1e-7."""
    if T_m is None:
        return dict.fromkeys(_matrix_columns(prefix))
    M = np.asarray(T_m, float)
    return {
        f"{prefix}_{r}{c}": round(float(M[r, c]) * 1e3, 4) if c == 3 and r < 3
        else round(float(M[r, c]), 7)
        for r in range(4)
        for c in range(4)
    }  # fmt: skip


def _matrix_columns(prefix: str) -> list[str]:
    return [f"{prefix}_{r}{c}" for r in range(4) for c in range(4)]


TARGET_VECTORS = ("point_mri", "entry_mri", "axis_mri", "handle_mri", "normal_mri")
# A target's own on-target limits (empty cells: the defaults), column -> (field, index).
THRESHOLD_COLUMNS = {
    "th_distance_enter_mm": ("distance_mm", 0),
    "th_distance_leave_mm": ("distance_mm", 1),
    "th_tilt_enter_deg": ("tilt_deg", 0),
    "th_tilt_leave_deg": ("tilt_deg", 1),
    "th_twist_enter_deg": ("handle_deg", 0),
    "th_twist_leave_deg": ("handle_deg", 1),
    "th_gap_on_min_mm": ("gap_on_mm", 0),
    "th_gap_on_max_mm": ("gap_on_mm", 1),
    "th_gap_off_min_mm": ("gap_off_mm", 0),
    "th_gap_off_max_mm": ("gap_off_mm", 1),
    "th_dwell_on_s": ("dwell_on_s", None),
    "th_dwell_off_s": ("dwell_off_s", None),
}


def _threshold_cells(th: OnTargetThresholds | None) -> dict:
    if th is None:
        return dict.fromkeys(THRESHOLD_COLUMNS)
    j = th.to_json()
    return {c: j[f] if i is None else j[f][i] for c, (f, i) in THRESHOLD_COLUMNS.items()}


def target_rows(
    targets: dict[str, Target], active_id: str | None, mri_space: str = TEMPLATE_SPACE
) -> list[dict]:
    """One row per target, MRI frame: points in mm, directions as unit vectors, and the
    coil on target (centre at the entry point) as ``T_mri_coil_RC``."""
    rows = []
    for tid, t in targets.items():
        row: dict[str, Any] = {"id": tid, "name": t.name, "active": tid == active_id}
        for k in TARGET_VECTORS:
            is_point = k in ("point_mri", "entry_mri")
            row |= _xyz(k, getattr(t, k), 1e3 if is_point else 1.0, "mm" if is_point else "")
        row["source"] = t.source
        row |= _threshold_cells(t.thresholds)
        row["mri_space"] = mri_space
        row |= matrix_cells("T_mri_coil", coil_pose_for_target(t))
        rows.append(row)
    return rows


def pulse_rows(state: SessionState, mri_space: str = TEMPLATE_SPACE) -> list[dict]:
    """One row per pulse, Brainsight/Localite-like: time, target, coil position (head
    frame, mm) and orientation (quaternion w,x,y,z), stimulation point, distance to target
    and angular errors (deg); then the coil pose as 4x4 matrices in the head and MRI
    frames, the MRI space, what fired the pulse and its MEP (empty where none)."""
    t0 = state.created_s
    rows = []
    for i, p in enumerate(state.pulses, 1):
        ev = p.event
        T = ev.T_head_coil
        q = None if T is None else quat_wxyz_from_R(np.asarray(T)[:3, :3])
        stim_head = None if ev.stim is None else ev.stim.point_head
        stim_mri = None
        if stim_head is not None and ev.T_head_mri is not None:
            stim_mri = transform_points(np.linalg.inv(ev.T_head_mri), stim_head)
        e = ev.errors
        row: dict[str, Any] = {
            "index": i,
            "time": iso_time(p.wall_s),
            "session_time_s": None if t0 is None else round(p.wall_s - t0, 3),
            "label": ev.label,
            "target": "" if ev.target is None else ev.target.name,
        }
        row |= _xyz("coil_head", None if T is None else np.asarray(T)[:3, 3])
        row |= dict(
            zip(
                ("coil_head_qw", "coil_head_qx", "coil_head_qy", "coil_head_qz"), _q(q), strict=True
            )
        )
        row |= _xyz("stim_head", stim_head) | _xyz("stim_mri", stim_mri)
        row |= {
            "distance_to_target_mm": None if e is None else round(e.distance_mm, 3),
            "angle_error_deg": None if e is None else round(e.tilt_deg, 3),
            "twist_error_deg": None if e is None else round(e.handle_deg, 3),
            "depth_error_mm": None if e is None else round(e.gap_mm, 3),
            "coil_offset_mm": None if e is None else round(e.coil_offset_mm, 3),
            "on_target": ev.on_target,
            "axis_hit": None if ev.stim is None else ev.stim.hit,
            "sigma_mm": None if ev.uncertainty is None else round(ev.uncertainty.sigma_mm, 3),
            "mri_space": mri_space,
        }
        row |= matrix_cells("T_head_coil", T) | matrix_cells("T_mri_coil", pulse_T_mri_coil(ev))
        row |= pulse_extras(ev)
        rows.append(row)
    return rows


def _q(q: np.ndarray | None) -> list[float | None]:
    return [None] * 4 if q is None else [round(float(x), 6) for x in q]


FORMULA_START = ("=", "+", "-", "@", "\t", "\r")


def csv_text_cell(text: str) -> str:
    """A text cell a spreadsheet shows as text, never runs as a formula: one that starts
    with ``= + - @`` (after any quotes) gets a leading ``'``, which ``csv_text_value``
    removes again (numbers are written as numbers, so ``-12.5`` stays a number)."""
    return "'" + text if text.lstrip("'").startswith(FORMULA_START) else text


def csv_text_value(cell: str) -> str:
    """The text a ``csv_text_cell`` was made from."""
    return cell[1:] if cell.startswith("'") and cell.lstrip("'").startswith(FORMULA_START) else cell


def _csv_cell(v: Any) -> Any:
    if v is None:
        return ""
    if isinstance(v, bool):
        return int(v)
    return csv_text_cell(v) if isinstance(v, str) else v


def rows_csv(rows: list[dict], header: list[str]) -> str:
    """CSV text; ``None`` is an empty cell, booleans are 1/0, text cells never formulas."""
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=header, lineterminator="\n")
    w.writeheader()
    for r in rows:
        w.writerow({k: _csv_cell(v) for k, v in r.items()})
    return buf.getvalue()


def targets_csv(
    targets: dict[str, Target], active_id: str | None, mri_space: str = TEMPLATE_SPACE
) -> str:
    return rows_csv(target_rows(targets, active_id, mri_space), TARGET_COLUMNS)


def frames_json(mri_space: str, head: bool) -> dict:
    """What the ``_mri`` (and ``_head``) names of a JSON export mean."""
    frames = {"mri": FRAME_TEXT[mri_space], "coil": COIL_AXES_TEXT}
    return frames | ({"head": FRAME_TEXT["head"]} if head else {})


def _document(kind: str, frame: str, mri_space: str, rows: list[dict], **more: object) -> dict:
    """A JSON export: its format and frame, what its frames mean, then its rows."""
    head = {"format": f"navapp-{kind}/1", "frame": frame, "mri_space": mri_space}
    frames = frames_json(mri_space, head=frame == "head")
    return head | {"frames": frames} | more | {kind: rows}


def targets_json(
    targets: dict[str, Target], active_id: str | None, mri_space: str = TEMPLATE_SPACE
) -> dict:
    rows = target_rows(targets, active_id, mri_space)
    return _document("targets", "mri", mri_space, rows, active=active_id)


def pulses_csv(state: SessionState, mri_space: str = TEMPLATE_SPACE) -> str:
    return rows_csv(pulse_rows(state, mri_space), PULSE_COLUMNS)


def pulses_json(state: SessionState, mri_space: str = TEMPLATE_SPACE) -> dict:
    """The table's rows, each with the full recorded event (poses, covariance, target)."""
    rows = pulse_rows(state, mri_space)
    for r, p in zip(rows, state.pulses, strict=True):
        r["event"] = p.event.to_json()
    return _document("pulses", "head", mri_space, rows)


def write_files(files: dict[str, str], folder: Path) -> list[Path]:
    """Export files, each written atomically (a reader never sees half a file)."""
    try:
        folder.mkdir(parents=True, exist_ok=True)
        return [atomicio.write_text(folder / name, text) for name, text in files.items()]
    except OSError as e:
        raise SessionError(f"{e.filename}: cannot write ({e.strerror})") from None


TARGET_COLUMNS = [
    "id",
    "name",
    "active",
    *(f"{k}_{a}_mm" for k in TARGET_VECTORS[:2] for a in "xyz"),
    *(f"{k}_{a}" for k in TARGET_VECTORS[2:] for a in "xyz"),
    "source",
    *THRESHOLD_COLUMNS,
    "mri_space",
    *_matrix_columns("T_mri_coil"),
]
PULSE_COLUMNS = [
    "index",
    "time",
    "session_time_s",
    "label",
    "target",
    *(f"coil_head_{a}_mm" for a in "xyz"),
    *(f"coil_head_q{a}" for a in "wxyz"),
    *(f"stim_head_{a}_mm" for a in "xyz"),
    *(f"stim_mri_{a}_mm" for a in "xyz"),
    "distance_to_target_mm",
    "angle_error_deg",
    "twist_error_deg",
    "depth_error_mm",
    "coil_offset_mm",
    "on_target",
    "axis_hit",
    "sigma_mm",
    "mri_space",
    *_matrix_columns("T_head_coil"),
    *_matrix_columns("T_mri_coil"),
    "pulse_source",
    "trigger_time_s",
    "intensity_pct_mso",
    *(f"mep_{k}" for k in MEP_FIELDS),
]
