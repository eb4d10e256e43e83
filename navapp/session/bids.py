"""A session's pulses as a BIDS ``events.tsv`` with its JSON sidecar.

BIDS events files (BIDS specification, *Task events*): tab-separated, ``onset`` and
``duration`` in seconds first, ``trial_type``, ``n/a`` for a missing value, and a sidecar
describing each column (``LongName``, ``Description``, ``Units``, ``Levels``). The coil
columns follow the NIBS-BIDS proposal BEP037 (nigelrogasch/nibs-bids, v5+ ``markers.tsv``
``coil_x/y/z``, ``normal_x/y/z``, ``direction_x/y/z``; v6.2 ``coil_transform``,
``target_x/y/z``, ``entry_x/y/z`` and the ``NIBSCoordinateSystem``/``Units``/``Description``
fields), a draft whose names still change; navapp puts them on each pulse's event row
rather than in a separate markers file. Rename the pair ``sub-<label>[_ses-<label>]_task-
<label>_events.tsv/.json`` when placing them in a dataset.
"""

from __future__ import annotations

import json
from typing import Any

import numpy as np

from navapp import __version__
from navapp.session.pulse_fields import pulse_extras, pulse_T_mri_coil, pulse_unix
from navapp.session.spaces import COIL_AXES_TEXT, FRAME_TEXT
from navapp.session.state import SessionState
from navapp.targeting import Target

NA = "n/a"
BIDS_SYSTEMS = {"MNI305": "fsaverage", "subject": "Other"}
_MM = "mm"
COLUMNS: dict[str, dict[str, Any]] = {
    "onset": {"Description": "Time of the pulse from the start of the session.", "Units": "s"},
    "duration": {"Description": "A TMS pulse is an impulse: 0.", "Units": "s"},
    "trial_type": {"Description": "The kind of event.", "Levels": {"tms_pulse": "one TMS pulse"}},
    "pulse_index": {"Description": "The pulse's number in navapp's pulse log, from 1."},
    "label": {"Description": "The operator's label of the pulse."},
    "pulse_source": {
        "Description": "What fired the pulse.",
        "Levels": {
            "manual": "a key or button",
            "serial": "a serial trigger box",
            "lsl": "a Lab Streaming Layer marker",
            "sim": "the simulator",
        },
    },
    "target": {"Description": "Name of the active target."},
    "on_target": {"Description": "1 when the coil was on the target, 0 when not."},
    "coil_x": {"Description": "Coil centre, MRI space.", "Units": _MM},
    "coil_y": {"Description": "Coil centre, MRI space.", "Units": _MM},
    "coil_z": {"Description": "Coil centre, MRI space.", "Units": _MM},
    "normal_x": {"Description": "Coil axis (navapp coil +z), unit vector into the head."},
    "normal_y": {"Description": "Coil axis (navapp coil +z), unit vector into the head."},
    "normal_z": {"Description": "Coil axis (navapp coil +z), unit vector into the head."},
    "direction_x": {"Description": "Coil handle direction (navapp coil +x), unit vector."},
    "direction_y": {"Description": "Coil handle direction (navapp coil +x), unit vector."},
    "direction_z": {"Description": "Coil handle direction (navapp coil +x), unit vector."},
    "coil_transform": {
        "Description": "T_mri_coil as a JSON 4x4 array, row by row: navapp's coil axes in "
        "MRI space, translation in mm."
    },
    "target_x": {"Description": "Target point on the cortex, MRI space.", "Units": _MM},
    "target_y": {"Description": "Target point on the cortex, MRI space.", "Units": _MM},
    "target_z": {"Description": "Target point on the cortex, MRI space.", "Units": _MM},
    "entry_x": {"Description": "Target entry point on the scalp, MRI space.", "Units": _MM},
    "entry_y": {"Description": "Target entry point on the scalp, MRI space.", "Units": _MM},
    "entry_z": {"Description": "Target entry point on the scalp, MRI space.", "Units": _MM},
    "stim_x": {"Description": "Stimulation point (coil axis on the cortex).", "Units": _MM},
    "stim_y": {"Description": "Stimulation point (coil axis on the cortex).", "Units": _MM},
    "stim_z": {"Description": "Stimulation point (coil axis on the cortex).", "Units": _MM},
    "distance_to_target_mm": {
        "Description": "Stimulation point to target point.",
        "Units": _MM,
    },
    "angle_error_deg": {"Description": "Coil axis against the target axis.", "Units": "deg"},
    "twist_error_deg": {"Description": "Handle turned from the planned one.", "Units": "deg"},
    "intensity_pct_mso": {"Description": "Stimulator output.", "Units": "%MSO"},
    "mep_amplitude_uv": {"Description": "MEP peak-to-peak amplitude.", "Units": "uV"},
    "mep_latency_ms": {"Description": "MEP latency after the pulse.", "Units": "ms"},
    "mep_baseline_uv": {"Description": "Pre-stimulus EMG background.", "Units": "uV"},
    "mep_rejected": {"Description": "1 when the MEP was rejected (noisy or active baseline)."},
}


def _num(v: object, digits: int = 4) -> str:
    if v is None:
        return NA
    if isinstance(v, bool):
        return "1" if v else "0"
    f = float(v)  # type: ignore[arg-type]
    return f"{round(f, digits)!r}" if np.isfinite(f) else NA


def _text(v: object) -> str:
    s = " ".join(str(v).split()) if v is not None else ""
    return s or NA


def _xyz(prefix: str, p_m: np.ndarray | None, scale: float = 1e3, digits: int = 4) -> dict:
    if p_m is None:
        return {f"{prefix}_{a}": NA for a in "xyz"}
    return {
        f"{prefix}_{a}": _num(float(v) * scale, digits) for a, v in zip("xyz", p_m, strict=True)
    }


def _stim_mri(ev: Any) -> np.ndarray | None:
    if ev.stim is None:
        return None
    p = ev.stim.point_head
    if ev.T_head_mri is None:
        return np.asarray(p, float)
    A = np.linalg.inv(np.asarray(ev.T_head_mri, float))
    return A[:3, :3] @ p + A[:3, 3]


def event_rows(state: SessionState) -> list[dict[str, str]]:
    """One row per pulse, every cell text (``n/a`` where nothing), ordered by onset."""
    t0 = state.created_s
    if t0 is None:
        t0 = min((pulse_unix(p) for p in state.pulses), default=0.0)
    rows = []
    for i, p in enumerate(state.pulses, 1):
        ev = p.event
        x = pulse_extras(ev)
        T = pulse_T_mri_coil(ev)
        tgt: Target | None = ev.target
        e = ev.errors
        row = {
            "onset": _num(pulse_unix(p) - t0, 4),
            "duration": "0",
            "trial_type": "tms_pulse",
            "pulse_index": str(i),
            "label": _text(ev.label),
            "pulse_source": _text(x["pulse_source"]),
            "target": _text(None if tgt is None else tgt.name),
            "on_target": _num(ev.on_target),
        }
        row |= _xyz("coil", None if T is None else T[:3, 3])
        row |= _xyz("normal", None if T is None else T[:3, 2], 1.0, 7)
        row |= _xyz("direction", None if T is None else T[:3, 0], 1.0, 7)
        if T is None:
            row["coil_transform"] = NA
        else:
            M = np.asarray(T, float).copy()
            M[:3, 3] *= 1e3
            row["coil_transform"] = json.dumps(np.round(M, 7).tolist(), separators=(",", ":"))
        row |= _xyz("target", None if tgt is None else tgt.point_mri)
        row |= _xyz("entry", None if tgt is None else tgt.entry_mri)
        row |= _xyz("stim", _stim_mri(ev))
        row |= {
            "distance_to_target_mm": _num(None if e is None else e.distance_mm, 3),
            "angle_error_deg": _num(None if e is None else e.tilt_deg, 3),
            "twist_error_deg": _num(None if e is None else e.handle_deg, 3),
            "intensity_pct_mso": _num(x["intensity_pct_mso"], 3),
            "mep_amplitude_uv": _num(x["mep_amplitude_uv"], 3),
            "mep_latency_ms": _num(x["mep_latency_ms"], 3),
            "mep_baseline_uv": _num(x["mep_baseline_uv"], 3),
            "mep_rejected": _num(x["mep_rejected"]),
        }
        rows.append(row)
    return sorted(rows, key=lambda r: float(r["onset"]))


def events_tsv(state: SessionState) -> str:
    """The events file: a header line, one tab-separated line per pulse."""
    lines = ["\t".join(COLUMNS)]
    lines += ["\t".join(r[c] for c in COLUMNS) for r in event_rows(state)]
    return "\n".join(lines) + "\n"


def events_json(mri_space: str) -> dict:
    """The sidecar: every column described, and the space of the coordinates."""
    return {
        **{c: {"LongName": c.replace("_", " "), **d} for c, d in COLUMNS.items()},
        "NIBSCoordinateSystem": BIDS_SYSTEMS[mri_space],
        "NIBSCoordinateUnits": "mm",
        "NIBSCoordinateSystemDescription": f"{FRAME_TEXT[mri_space]}; {COIL_AXES_TEXT}.",
        "NavigationSystem": {"Manufacturer": "navapp", "SoftwareVersion": __version__},
    }
