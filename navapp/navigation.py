"""From a frame's tracking result to the quantities of a TMS session.

One stage used by ``navapp track`` and by the live app alike, so a recording
re-tracked offline gives exactly what was shown live: the (filtered) pose of
the coil in the head, the stimulation point on the cortex and how far to
trust it.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from navapp.anatomy import Anatomy
from navapp.errors import UserError
from navapp.geometry import as_list
from navapp.jsonio import read_json
from navapp.targeting import (
    StimulationPoint,
    StimulationUncertainty,
    stimulation_point,
    stimulation_uncertainty,
)
from navapp.tracking.filter import StillnessFilter
from navapp.tracking.tracker import FrameResult


class RegistrationFileError(UserError):
    """A registration file that cannot be used; the message names the file and field."""


def load_registration(path: str | Path) -> np.ndarray:
    """``T_head_mri`` from a JSON file ``{"T_head_mri": 4x4}`` (row-major, metres; may scale)."""
    path = Path(path)
    data = read_json(path, RegistrationFileError)
    if not isinstance(data, dict) or "T_head_mri" not in data:
        raise RegistrationFileError(f"{path}: T_head_mri: missing")
    try:
        T = np.array(data["T_head_mri"], dtype=float)
    except (TypeError, ValueError):
        raise RegistrationFileError(f"{path}: T_head_mri: expected 4x4 numbers") from None
    if T.shape != (4, 4) or not np.all(np.isfinite(T)):
        raise RegistrationFileError(f"{path}: T_head_mri: expected shape (4, 4), got {T.shape}")
    if not np.allclose(T[3], [0, 0, 0, 1]) or abs(np.linalg.det(T[:3, :3])) < 1e-9:
        raise RegistrationFileError(f"{path}: T_head_mri: not an invertible affine transform")
    return T


@dataclass(frozen=True)
class NavFrame:
    """Navigation quantities of one frame; None where the coil or head is not tracked."""

    T_head_coil: np.ndarray | None  # filtered
    cov_head_coil: np.ndarray | None
    frames_averaged: int
    stim: StimulationPoint | None
    stim_uncertainty: StimulationUncertainty | None

    def to_json(self) -> dict:
        u = self.stim_uncertainty
        return {
            "stim_point_head": None if self.stim is None else as_list(self.stim.point_head),
            "stim": None if self.stim is None else self.stim.to_json(),
            "stim_sigma_mm": None if u is None else float(u.sigma_mm),
            "frames_averaged": self.frames_averaged,
        }


class Navigator:
    """Stateful: filters the coil-in-head pose over frames and casts it onto the cortex."""

    def __init__(
        self,
        anatomy: Anatomy | None,
        T_head_mri: np.ndarray | None = None,
        filter_still: bool = True,
    ):
        self.anatomy = anatomy
        self.T_head_mri = np.eye(4) if T_head_mri is None else T_head_mri
        self.filter = StillnessFilter() if filter_still else None

    def update(self, r: FrameResult) -> NavFrame:
        T, cov, n = r.T_head_coil, r.cov_head_coil, 1
        if self.filter is not None:
            f = self.filter.update(T, cov, r.timestamp_s)
            if f is not None:
                T, cov, n = f.T, f.cov, f.frames_averaged
        if T is None:
            return NavFrame(None, None, 0, None, None)
        stim = unc = None
        if self.anatomy is not None:
            stim = stimulation_point(self.anatomy, T, self.T_head_mri)
            if stim is not None and cov is not None:
                unc = stimulation_uncertainty(stim, T, cov)
        return NavFrame(T, cov, n, stim, unc)


def frame_json(r: FrameResult, nav: NavFrame) -> dict:
    """The navigation keys of a poses.jsonl line (they override the raw coil poses)."""
    out = nav.to_json()
    out["T_head_coil_raw"] = as_list(r.T_head_coil)
    if nav.T_head_coil is not None:
        out["T_head_coil"] = as_list(nav.T_head_coil)
        T_world_head = r.T_world("head")
        out["T_world_coil_raw"] = as_list(r.T_world("coil"))
        out["T_world_coil"] = as_list(T_world_head @ nav.T_head_coil)
        c = nav.cov_head_coil
        out["T_head_coil_sigma"] = {
            "translation_mm": float(1000 * np.sqrt(max(np.trace(c[3:, 3:]), 0.0))),
            "rotation_deg": float(np.degrees(np.sqrt(max(np.trace(c[:3, :3]), 0.0)))),
        }
    return out
