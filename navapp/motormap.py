"""The motor map of a session's pulses, as the 3D view, the guide and the API show it.

``motor.py`` measures and maps plain arrays; this takes the logged ``StimulationEvent``s:
each pulse's stimulation point in the MRI frame (each with its own registration, so a
re-registration later does not move the map), its accepted MEP (rejected pulses and pulses
without EMG are left out), the hotspot and the CoG projected back onto the cortex, the
Rossini count at the current intensity and the last MEP.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from navapp.anatomy import Anatomy
from navapp.geometry import transform_points
from navapp.motor import MotorMap, ThresholdCount, motor_map, motor_threshold
from navapp.targeting import StimulationEvent


@dataclass(frozen=True)
class PulseMotorMap:
    """``map`` in the MRI frame (m) and, per point, the index of its pulse in the log."""

    map: MotorMap
    pulse_index: tuple[int, ...]
    threshold: ThresholdCount
    last: dict | None  # the last pulse's MEP (``last_mep``)

    def to_json(self) -> dict:
        m = self.map
        return {
            "frame": "mri",
            "points_mri_mm": [[round(float(v) * 1e3, 2) for v in p] for p in m.points],
            "amplitudes_uv": [round(float(a), 1) for a in m.amplitudes_uv],
            "pulse_index": list(self.pulse_index),
            "hotspot_mri_mm": _mm(m.hotspot),
            "hotspot_uv": None if m.hotspot_uv is None else round(m.hotspot_uv, 1),
            "cog_mri_mm": _mm(m.cog),
            "cog_responses": m.responses,
            "threshold": self.threshold.to_json(),
            "last_mep": self.last,
        }


def _mm(p: np.ndarray | None) -> list[float] | None:
    return None if p is None else [round(float(v) * 1e3, 2) for v in p]


def point_mri(ev: StimulationEvent) -> np.ndarray | None:
    """The pulse's stimulation point in the MRI frame, by the registration it was logged with."""
    if ev.stim is None:
        return None
    # a general inverse: a registration may scale the template (inv_T is for rigid ones)
    T = np.eye(4) if ev.T_head_mri is None else np.linalg.inv(np.asarray(ev.T_head_mri, float))
    return transform_points(T, ev.stim.point_head)


def last_mep(pulses: Sequence[StimulationEvent]) -> dict | None:
    """The MEP of the last pulse that has one (the guide's big number), with its pulse."""
    for i in range(len(pulses) - 1, -1, -1):
        ev = pulses[i]
        if ev.mep is not None:
            return {"pulse": i + 1, "intensity_pct_mso": ev.intensity_pct_mso} | ev.mep.to_json()
    return None


def threshold_count(
    pulses: Sequence[StimulationEvent], intensity_pct_mso: float | None
) -> ThresholdCount:
    """The Rossini count at ``intensity_pct_mso`` over the pulses with an accepted MEP."""
    trials = [(ev.intensity_pct_mso, None if ev.mep is None else ev.mep.accepted_uv)
              for ev in pulses]  # fmt: skip
    return motor_threshold(trials, intensity_pct_mso)


def pulse_motor_map(
    pulses: Sequence[StimulationEvent], anatomy: Anatomy, intensity_pct_mso: float | None
) -> PulseMotorMap:
    """The map of the pulses with an accepted MEP and a stimulation point, the CoG on the
    cortex (its nearest point), the Rossini count at ``intensity_pct_mso``."""
    points, amps, index = [], [], []
    for i, ev in enumerate(pulses):
        p = point_mri(ev)
        uv = None if ev.mep is None else ev.mep.accepted_uv
        if p is not None and uv is not None:
            points.append(p)
            amps.append(uv)
            index.append(i)

    def onto_cortex(p: np.ndarray) -> np.ndarray:
        return anatomy.cortex_index.nearest(p[None, :]).point[0]

    m = motor_map(np.reshape(points, (-1, 3)), amps, project=onto_cortex)
    count = threshold_count(pulses, intensity_pct_mso)
    return PulseMotorMap(m, tuple(index), count, last_mep(pulses))
