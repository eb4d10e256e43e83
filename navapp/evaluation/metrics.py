"""The paper's metrics, as plain functions of arrays (no files, no tracking).

Why apart from the experiments: the same metric must give the same number on a
simulated rig (``navapp bench paper``) and on a clinic's recording (``navapp qa``), and
each is checked on inputs with a known answer (tests/test_evaluation_metrics.py).
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from navapp.geometry import rotation_angle_rad, so3_log


def corner_residual_px(observed_px: np.ndarray, predicted_px: np.ndarray) -> float:
    """The paper's eq. 6: the mean over the corners of the norm of observed - predicted."""
    d = np.asarray(observed_px, float).reshape(-1, 2) - np.asarray(predicted_px, float).reshape(
        -1, 2
    )
    return float(np.mean(np.linalg.norm(d, axis=1)))


def rotation_magnitude_deg(R: np.ndarray) -> float:
    """The angle of a rotation (the paper's "rotation magnitude" of the camera-to-tag pose).

    From the rotation vector, not ``arccos`` of the trace: a tag facing a camera is turned
    by nearly 180 deg, where ``arccos`` loses the digits an SD of 0.05 deg needs."""
    return float(np.degrees(np.linalg.norm(so3_log(np.asarray(R, float)))))


def summary(values: Sequence[float]) -> dict:
    """Mean, SD (n - 1), median, p95, min, max and count; NaN-free input expected."""
    a = np.asarray(values, float)
    if a.size == 0:
        return {
            "n": 0,
            "mean": None,
            "sd": None,
            "median": None,
            "p95": None,
            "min": None,
            "max": None,
        }
    return {
        "n": int(a.size),
        "mean": float(a.mean()),
        "sd": float(a.std(ddof=1)) if a.size > 1 else 0.0,
        "median": float(np.median(a)),
        "p95": float(np.percentile(a, 95)),
        "min": float(a.min()),
        "max": float(a.max()),
    }


def precision(values: Sequence[float], true_value: float | None = None) -> dict:
    """Repeated measurements of one still quantity: mean, SD and, with the truth, the
    absolute error of the mean (the paper's "absolute error")."""
    a = np.asarray(values, float)
    out = {
        "n": int(a.size),
        "mean": float(a.mean()) if a.size else None,
        "sd": float(a.std(ddof=1)) if a.size > 1 else None,
        "true": true_value,
        "abs_error": None,
    }
    if true_value is not None and a.size:
        out["abs_error"] = float(abs(a.mean() - true_value))
    return out


def error_bins(errors_mm: Sequence[float], edges_mm: Sequence[float] = (4.0, 6.0)) -> list[dict]:
    """Counts and shares in the bins ``< e0``, ``e0-e1``, ..., ``> e_last`` (a value on an
    edge goes to the bin above it, as "4-6 mm" holds 4.0)."""
    a = np.asarray(errors_mm, float)
    edges = list(edges_mm)
    labels = (
        [f"< {edges[0]:g} mm"]
        + [f"{lo:g}-{hi:g} mm" for lo, hi in itertools.pairwise(edges)]
        + [f"> {edges[-1]:g} mm"]
    )
    index = np.searchsorted(np.asarray(edges), a, side="right")
    out = []
    for k, label in enumerate(labels):
        n = int(np.sum(index == k))
        out.append({"bin": label, "count": n, "share": n / a.size if a.size else None})
    return out


def timing(times_s: Sequence[float], limit_s: float) -> dict:
    """Mean, SD, min, max and the share of times under ``limit_s`` (seconds)."""
    out = summary(times_s)
    a = np.asarray(times_s, float)
    out["limit_s"] = limit_s
    out["share_under_limit"] = float(np.mean(a < limit_s)) if a.size else None
    return out


def distance_bin_edges(lo_mm: float, hi_mm: float, width_mm: float) -> np.ndarray:
    """Bin edges from ``lo_mm`` to at least ``hi_mm`` in steps of ``width_mm``."""
    n = max(1, int(np.ceil((hi_mm - lo_mm) / width_mm - 1e-9)))
    return lo_mm + width_mm * np.arange(n + 1)


def bin_by(values: Sequence[float], keys: Sequence[float], edges: np.ndarray) -> list[list[float]]:
    """``values`` grouped by the bin of their ``key`` (keys outside the edges are dropped)."""
    k = np.asarray(keys, float)
    v = np.asarray(values, float)
    idx = np.searchsorted(edges, k, side="right") - 1
    inside = (idx >= 0) & (idx < len(edges) - 1)
    return [v[inside & (idx == b)].tolist() for b in range(len(edges) - 1)]


def trend_per_m(distances_mm: Sequence[float], values: Sequence[float]) -> float | None:
    """Least-squares slope of ``values`` per metre of distance (the paper saw none)."""
    d = np.asarray(distances_mm, float) / 1000.0
    v = np.asarray(values, float)
    if d.size < 3 or np.ptp(d) < 1e-6:
        return None
    return float(np.polyfit(d, v, 1)[0])


@dataclass(frozen=True)
class StillPeriod:
    """Frames ``start``..``stop - 1`` (indices into the series) in which a pose stayed put."""

    start: int
    stop: int

    @property
    def frames(self) -> int:
        return self.stop - self.start


def find_still_periods(
    positions_m: np.ndarray,
    rotations: np.ndarray,
    *,
    radius_mm: float = 0.5,
    angle_deg: float = 0.5,
    min_frames: int = 20,
) -> list[StillPeriod]:
    """Runs of at least ``min_frames`` poses within ``radius_mm`` and ``angle_deg`` of the
    run's first pose; a missing pose (NaN position) ends a run.

    Why the first pose and not a running mean: a slow drift must end a period (its SD
    would be the drift, not the precision), and a run anchored at its start cannot creep.
    Runs are greedy and do not overlap.
    """
    p = np.asarray(positions_m, float).reshape(-1, 3)
    R = np.asarray(rotations, float).reshape(-1, 3, 3)
    n = len(p)
    out: list[StillPeriod] = []
    i = 0
    while i < n:
        if not np.all(np.isfinite(p[i])):
            i += 1
            continue
        j = i + 1
        while j < n and np.all(np.isfinite(p[j])):
            moved_mm = 1000.0 * float(np.linalg.norm(p[j] - p[i]))
            turned_deg = float(np.degrees(rotation_angle_rad(R[i].T @ R[j])))
            if moved_mm > radius_mm or turned_deg > angle_deg:
                break
            j += 1
        if j - i >= min_frames:
            out.append(StillPeriod(i, j))
            i = j
        else:
            i += 1
    return out
