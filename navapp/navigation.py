"""From a frame's tracking result to the quantities of a TMS session: the coil in the
head, filtered, and the stimulation point on the cortex with how far to trust it.

The stages after tracking in ``navapp.pipeline.NavigationPipeline``, the one pipeline that
``navapp track`` and the live app both run, so a recording re-tracked offline gives exactly
what was shown live.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from navapp.anatomy import Anatomy
from navapp.errors import UserError
from navapp.jsonio import read_json
from navapp.targeting import (
    StimulationPoint,
    StimulationUncertainty,
    stimulation_point,
    stimulation_uncertainty,
)
from navapp.tracking.body_pose import relative_pose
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


def coil_in_head(r: FrameResult) -> tuple[np.ndarray | None, np.ndarray | None]:
    """``T_head_coil`` and its 6x6 covariance from this frame's head and coil poses;
    ``(None, None)`` unless both are tracked."""
    head, coil = r.bodies.get("head"), r.bodies.get("coil")
    if head is None or coil is None:
        return None, None
    return relative_pose(head, coil)


@dataclass(frozen=True)
class NavFrame:
    """Navigation quantities of one frame; None where the coil or head is not tracked."""

    T_head_coil: np.ndarray | None  # filtered
    cov_head_coil: np.ndarray | None
    frames_averaged: int  # measurements in the filter's fit: 1 in motion, 0 when not tracked
    stim: StimulationPoint | None
    stim_uncertainty: StimulationUncertainty | None


class Navigator:
    """Stateful: filters the coil-in-head pose over frames and casts it onto the cortex."""

    def __init__(
        self,
        anatomy: Anatomy | None,
        T_head_mri: np.ndarray | None = None,
        filter_still: bool = True,
    ):
        self.anatomy = anatomy
        self.T_head_mri = np.eye(4) if T_head_mri is None else np.asarray(T_head_mri, float)
        self.filter = StillnessFilter() if filter_still else None

    def update(
        self, T_head_coil: np.ndarray | None, cov_head_coil: np.ndarray | None, timestamp_s: float
    ) -> NavFrame:
        """One frame's raw coil-in-head pose (captured at ``timestamp_s``) in, filtered out."""
        T, cov, n = T_head_coil, cov_head_coil, 1
        if self.filter is not None:
            f = self.filter.update(T, cov, timestamp_s)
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
