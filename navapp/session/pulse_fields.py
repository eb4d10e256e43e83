"""What every export reads off a logged pulse: its MRI-space coil pose, its time, and the
fields newer pulses carry (what fired it, the device's time, the MEP, the intensity).

A journal written before those fields existed decodes with their defaults (None,
``manual``), so it exports with empty cells, not an error.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from navapp.session.spaces import rigid_mri_pose
from navapp.session.state import PulseRecord
from navapp.targeting import StimulationEvent

MEP_FIELDS = ("amplitude_uv", "latency_ms", "baseline_uv", "rejected")


def pulse_T_mri_coil(ev: StimulationEvent) -> np.ndarray | None:
    """The coil pose in the MRI frame (metres), None when the coil was not tracked. Without
    a registration ``T_head_mri`` is the identity, as navigation uses it."""
    if ev.T_head_coil is None:
        return None
    return rigid_mri_pose(ev.T_head_coil, ev.T_head_mri)


def pulse_unix(p: PulseRecord) -> float:
    """The pulse's own time (Unix s): the pose's time, else when it was journalled."""
    t = p.event.time_unix
    return p.wall_s if t is None else float(t)


def pulse_extras(ev: StimulationEvent) -> dict[str, Any]:
    """``pulse_source`` (what fired it), ``trigger_time_s``, ``intensity_pct_mso`` and the
    ``mep_*`` values of a pulse; None where the pulse has none."""
    mep = ev.mep
    out: dict[str, Any] = {
        "pulse_source": ev.source,
        "trigger_time_s": ev.trigger_time_s,
        "intensity_pct_mso": ev.intensity_pct_mso,
    }
    for k in MEP_FIELDS:
        out[f"mep_{k}"] = None if mep is None else getattr(mep, k)
    if mep is not None:  # ``MepResult.rejected`` is the reason (None: accepted): a flag here
        out["mep_rejected"] = mep.rejected is not None
    return out
