"""Brainsight-style text export (targets and samples) and its target reader.

The layout follows Brainsight 2.5's own files (Version 14) as kept in simnibs's test data
(``simnibs/_internal_resources/testing_files/nnav_testdata/brainsight/
niiImage_niftialigned_q_coord_v14.txt``) and read by simnibs ``simnibs/utils/nnav.py``
(``brainsight.read``): ``# Key: value`` header lines, then sections that start with their
own ``# <first column>`` line, tab-separated, missing values ``(null)``. ``mXnY`` is
component Y of coil axis X, so the pose is [[m0n0, m1n0, m2n0, X], [m0n1, ...], ...].
Rogue Research publishes no specification; where these sources are silent (the place of
the ``EMG Peak-to-peak 1`` column, what ``Creation Cause`` says for a trigger), navapp's
choice is documented in the README.

Space: millimetres, the MRI image's RAS frame, written as ``NIfTI:Q:Aligned`` for a
subject's MRI and ``NIfTI:Q:Other-Template`` for the template (MNI305). Coil axes:
Brainsight's z points out of the head and its y along the handle (``spaces.C_BRAINSIGHT``).
A target is written as its cortex point with the coil's axes on target (the trajectory
Brainsight aims along); a sample is the coil centre.
"""

from __future__ import annotations

import math
from datetime import datetime

import numpy as np

from navapp import __version__
from navapp.session.pulse_fields import pulse_extras, pulse_T_mri_coil, pulse_unix
from navapp.session.spaces import C_BRAINSIGHT, from_vendor_mm, rotation_problem, to_vendor_mm
from navapp.session.state import SessionState
from navapp.session.targets_import import PoseTarget, TargetImportError, number_cell
from navapp.targeting import Target, coil_pose

MATRIX = ("m0n0", "m0n1", "m0n2", "m1n0", "m1n1", "m1n2", "m2n0", "m2n1", "m2n2")
LOC = ("Loc. X", "Loc. Y", "Loc. Z")
TARGET_HEADER = ("Target Name", *LOC, *MATRIX)
SAMPLE_HEADER = (
    "Sample Name", "Session Name", "Index", "Assoc. Target", *LOC, *MATRIX,
    "Dist. to Target", "Target Error", "Angular Error", "Twist Error",
    "Stim. Power A", "Stim. Pulse Interval", "Stim. Power B", "Date", "Time",
    "Creation Cause", "Crosshairs Driver", "Chamber Name", "Chamber Grid Name",
    "Chamber IndexX", "Chamber IndexY", "Offset", "Comment", "EMG Channels",
    "EMG Window Start", "EMG Window End",
)  # fmt: skip
EMG_PEAK = "EMG Peak-to-peak 1"
NULL = "(null)"
SYSTEMS = {"MNI305": "NIfTI:Q:Other-Template", "subject": "NIfTI:Q:Aligned"}
# NIfTI intents (after an optional Q:/S:) and what they are here; others are refused.
INTENTS = {"aligned": "mri", "scanner": "mri", "other-template": "mri", "mni-152": "mni152"}


def _cell(v: object) -> str:
    """A cell: ``(null)`` for nothing, no tab or line break inside text."""
    if v is None:
        return NULL
    if isinstance(v, float):
        return f"{v:.6f}" if math.isfinite(v) else NULL
    return " ".join(str(v).split()) or NULL


def _pose_cells(M_mm: np.ndarray | None) -> list[object]:
    """Loc. X/Y/Z and m0n0..m2n2 of a Brainsight 4x4 (None: all ``(null)``)."""
    if M_mm is None:
        return [None] * 12
    return [float(M_mm[i, 3]) for i in range(3)] + [
        float(M_mm[row, axis]) for axis in range(3) for row in range(3)
    ]


def _line(cells: list[object]) -> str:
    return "\t".join(_cell(c) for c in cells) + "\n"


def target_pose(t: Target) -> np.ndarray:
    """A target as Brainsight stores it: its cortex point, the coil's axes on target."""
    return coil_pose(t.point_mri, t.axis_mri, t.handle_mri)


def brainsight_text(state: SessionState, mri_space: str) -> str:
    """Targets (``# Target Name``) and pulses (``# Sample Name``) as one text file."""
    out = [
        "# Version: 14\n",
        f"# Coordinate system: {SYSTEMS[mri_space]}\n",
        f"# Created by: navapp {__version__}\n",
        "# Units: millimetres, degrees, milliseconds, and microvolts\n",
        "# Encoding: UTF-8\n",
        "# Notes: Each column is delimited by a tab. Each value within a column is "
        "delimited by a semicolon.\n",
        "# " + "\t".join(TARGET_HEADER) + "\n",
    ]
    for t in state.targets.values():
        out.append(_line([t.name, *_pose_cells(to_vendor_mm(target_pose(t), C_BRAINSIGHT))]))
    extras = [pulse_extras(p.event) for p in state.pulses]
    emg = any(x["mep_amplitude_uv"] is not None for x in extras)
    out.append("# " + "\t".join(SAMPLE_HEADER + ((EMG_PEAK,) if emg else ())) + "\n")
    for i, (p, x) in enumerate(zip(state.pulses, extras, strict=True), 1):
        ev = p.event
        T = pulse_T_mri_coil(ev)
        M = None if T is None else to_vendor_mm(T, C_BRAINSIGHT)
        e = ev.errors
        to_target = None
        if T is not None and ev.target is not None:
            to_target = float(np.linalg.norm(T[:3, 3] - ev.target.point_mri)) * 1e3
        when = datetime.fromtimestamp(pulse_unix(p)).astimezone()
        manual = x["pulse_source"] in (None, "manual")
        row: list[object] = [
            f"Sample {i}", "navapp", i, None if ev.target is None else ev.target.name,
            *_pose_cells(M), to_target,
            None if e is None else float(e.distance_mm),
            None if e is None else float(e.tilt_deg),
            None if e is None else float(e.handle_deg),
            None if x["intensity_pct_mso"] is None else float(x["intensity_pct_mso"]),
            None, None, when.strftime("%Y-%m-%d"), when.strftime("%H:%M:%S.%f")[:12],
            "Button" if manual else f"Trigger ({x['pulse_source']})", "Coil",
            None, None, None, None, 0.0, ev.label or None,
            1 if x["mep_amplitude_uv"] is not None else None, None, None,
        ]  # fmt: skip
        if emg:
            amp = x["mep_amplitude_uv"]
            row.append(None if amp is None else float(amp))
        out.append(_line(row))
    return "".join(out)


# ---- reading targets --------------------------------------------------------------------
def _space(system: str | None, where: str) -> str:
    """``mri`` or ``mni152`` for a ``# Coordinate system:`` value, else one line saying why."""
    if system is None:
        raise TargetImportError(f"{where}: no '# Coordinate system:' line")
    low = system.strip().lower()
    if low.startswith("nifti:"):
        intent = low[len("nifti:") :]
        if intent[:2] in ("q:", "s:"):
            intent = intent[2:]
        if intent in INTENTS:
            return INTENTS[intent]
    if low == "brainsight":
        why = "Brainsight's own voxel space (LPS from a corner voxel) needs the image"
    else:
        why = f"coordinate system {system.strip()!r:.40} is not supported"
    raise TargetImportError(
        f"{where}: line with '# Coordinate system': {why}; export the targets from "
        "Brainsight as NIfTI:Aligned or NIfTI:Scanner"
    )


def _header(lines: list[str], where: str) -> str:
    """The space of a file's ``# Key: value`` header, its encoding and units checked."""
    header: dict[str, str] = {}
    for line in lines:
        if line.startswith(("# Target Name", "# Sample Name")) or not line.startswith("#"):
            break
        if ":" in line:
            key, value = line[1:].split(":", 1)
            header[key.strip().lower()] = value.strip()
    space = _space(header.get("coordinate system"), where)
    enc = header.get("encoding", "UTF-8")
    if enc.upper() not in ("UTF-8", "UTF8"):
        raise TargetImportError(f"{where}: encoding {enc!r:.20}: only UTF-8 is read")
    units = header.get("units", "millimetres")
    if not units.lower().startswith(("millimetres", "millimeters")):
        raise TargetImportError(f"{where}: units {units!r:.40}: expected millimetres")
    return space


def _section(lines: list[str], first: str, where: str) -> tuple[int, list[str], list]:
    """The ``# <first> ...`` section: its header's line number, its columns, and its rows
    as (line number, {column: cell})."""
    k = next((k for k, ln in enumerate(lines) if ln.startswith(f"# {first}")), None)
    if k is None:
        raise TargetImportError(f"{where}: no '# {first}' section")
    cols = [c.strip() for c in lines[k][2:].split("\t")]
    missing = [c for c in (*LOC, *MATRIX) if c not in cols]
    if missing:
        raise TargetImportError(
            f"{where}: line {k + 1}: missing column(s) {', '.join(missing)} in '# {first}'"
        )
    rows = []
    for n, line in enumerate(lines[k + 1 :], k + 2):
        if line.startswith("#"):
            break
        if line.strip():
            rows.append((n, dict(zip(cols, line.split("\t"), strict=False))))
    return k + 1, cols, rows


def _row_pose(row: dict[str, str], n: int, where: str) -> np.ndarray | None:
    """The navapp pose (metres) of a row's Loc. and m columns; None when all are null."""
    cells = [(row.get(c) or "").strip() for c in (*LOC, *MATRIX)]
    if all(c in ("", NULL) for c in cells):
        return None

    def num(c: str) -> float:
        return number_cell(row.get(c) or "", f"{where}: line {n}, column {c}")

    M = np.eye(4)
    M[:3, 3] = [num(c) for c in LOC]
    for axis in range(3):
        for comp in range(3):
            M[comp, axis] = num(f"m{axis}n{comp}")
    problem = rotation_problem(M[:3, :3])
    if problem:
        raise TargetImportError(f"{where}: line {n}, columns m0n0..m2n2: {problem}")
    return from_vendor_mm(M, C_BRAINSIGHT)


def read_brainsight_targets(text: str, where: str) -> tuple[str, list[PoseTarget]]:
    """The ``# Target Name`` section of a Brainsight text export: its space (``mri`` for
    the NIfTI image's RAS frame, ``mni152``) and one ``PoseTarget`` per row (its ``Loc.``
    as the origin on the line). Other sections are skipped."""
    lines = text.lstrip("\ufeff").splitlines()
    if not any(ln.startswith("# Target Name") for ln in lines):
        raise TargetImportError(f"{where}: no '# Target Name' section (not a target list?)")
    space = _header(lines, where)
    start, _, rows = _section(lines, "Target Name", where)
    poses = []
    for n, row in rows:
        name = " ".join(row.get("Target Name", "").split())
        if not name:
            raise TargetImportError(f"{where}: line {n}, column Target Name: empty")
        T = _row_pose(row, n, where)
        if T is None:
            raise TargetImportError(f"{where}: line {n}, column Loc. X: no value")
        poses.append(PoseTarget(name, T[:3, 3], T[:3, 2], T[:3, 0], f"{where}: line {n}"))
    if not poses:
        raise TargetImportError(f"{where}: line {start}: the '# Target Name' section is empty")
    return space, poses


def read_brainsight_samples(
    text: str, where: str
) -> tuple[str, list[tuple[str, np.ndarray | None]]]:
    """The ``# Sample Name`` section: its space and each sample's name and coil pose
    (``T_mri_coil`` in metres, navapp's axes; None for an untracked one)."""
    lines = text.lstrip("\ufeff").splitlines()
    space = _header(lines, where)
    _, _, rows = _section(lines, "Sample Name", where)
    return space, [(row.get("Sample Name", ""), _row_pose(row, n, where)) for n, row in rows]
