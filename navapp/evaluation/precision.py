"""Section 2: precision and accuracy of a tag held still (distance and rotation magnitude)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from navapp.evaluation import metrics, published
from navapp.evaluation.sections import LABELS, OWN_POSE, first_run
from navapp.evaluation.tracked import TrackedRun
from navapp.report import plots
from navapp.report.document import Plot, Section, Table


@dataclass
class StillPosition:
    """One still period: which frames (indices into every run) and, with truth, the true
    camera-to-tag distance (mm) and rotation magnitude (deg) per camera."""

    name: str
    indices: list[int]
    truth: dict[str, tuple[float, float]] | None = None
    note: str = ""


@dataclass
class _Measured:
    distance_mm: list[float] = field(default_factory=list)
    rotation_deg: list[float] = field(default_factory=list)

    def add(self, T_cam_tag: np.ndarray) -> None:
        self.distance_mm.append(1000.0 * float(np.linalg.norm(T_cam_tag[:3, 3])))
        self.rotation_deg.append(metrics.rotation_magnitude_deg(T_cam_tag[:3, :3]))


def coil_tag_measurements(
    runs: Mapping[str, TrackedRun], indices: Sequence[int], tag_id: int
) -> dict[str, dict[str, _Measured]]:
    """Per estimator (own pose, each fusion) and camera: the tag's distance and rotation
    magnitude in each frame of ``indices`` in which that camera detected the tag."""
    first = first_run(runs)
    wanted = {first.frames[i]: i for i in indices}
    out: dict[str, dict[str, _Measured]] = {OWN_POSE: {}}
    seen: list[tuple[int, str]] = []
    for s in first.samples:
        if s.tag_id == tag_id and s.frame in wanted:
            out[OWN_POSE].setdefault(s.camera, _Measured()).add(s.T_cam_tag_view)
            seen.append((wanted[s.frame], s.camera))
    for fusion, run in runs.items():
        out[fusion] = {}
        for i, cam in seen:
            T = run.T_cam_tag_fused(i, cam, tag_id)
            if T is not None:
                out[fusion].setdefault(cam, _Measured()).add(T)
    return out


# The four figures of a (position, camera) cell: (quantity, statistic, plot panel: title,
# axis label, the paper's band or limit).
CELL_FIGURES = (
    ("distance_mm", "sd", "distance SD", "SD of camera-to-tag distance (mm)",
     published.DISTANCE_SD_MM, None),
    ("rotation_deg", "sd", "rotation SD", "SD of rotation magnitude (deg)",
     published.ROTATION_SD_DEG, None),
    ("distance_mm", "abs_error", "distance abs. error", "|mean - true| distance (mm)", None,
     published.DISTANCE_ABS_ERROR_MAX_MM),
    ("rotation_deg", "abs_error", "rotation abs. error", "|mean - true| rotation (deg)", None,
     published.ROTATION_ABS_ERROR_MAX_DEG),
)  # fmt: skip


def _precision_figures(
    runs: Mapping[str, TrackedRun], positions: Sequence[StillPosition], tag_id: int
) -> dict:
    """estimator -> position -> camera -> {"distance_mm": precision, "rotation_deg": ...}."""
    navapp: dict = {e: {} for e in (OWN_POSE, *runs)}
    for pos in positions:
        measured = coil_tag_measurements(runs, pos.indices, tag_id)
        for est in navapp:
            navapp[est][pos.name] = {}
            for cam, m in sorted(measured.get(est, {}).items()):
                true = (pos.truth or {}).get(cam)
                navapp[est][pos.name][cam] = {
                    "distance_mm": metrics.precision(m.distance_mm, true and true[0]),
                    "rotation_deg": metrics.precision(m.rotation_deg, true and true[1]),
                }
    return navapp


def _overall(cells: list[dict]) -> dict:
    """The range of the SDs and the largest absolute errors over all cells (the paper's
    summary figures)."""

    def values(quantity: str, stat: str) -> list[float]:
        return [c[quantity][stat] for c in cells if c[quantity][stat] is not None]

    def rng(v: list[float]) -> list[float] | None:
        return [min(v), max(v)] if v else None

    return {
        "distance_sd_mm": rng(values("distance_mm", "sd")),
        "rotation_sd_deg": rng(values("rotation_deg", "sd")),
        "distance_abs_error_max_mm": max(values("distance_mm", "abs_error"), default=None),
        "rotation_abs_error_max_deg": max(values("rotation_deg", "abs_error"), default=None),
    }


def _short(x: float) -> str:
    return f"{x:.3g}" if abs(x) < 1 else f"{x:.2f}"


def _range_text(r: list[float] | None) -> str | None:
    return None if r is None else f"{_short(r[0])}-{_short(r[1])}"


def _against_paper(overall: dict, estimators: list[str]) -> Table:
    rows = [
        ["distance SD (mm)", "0.07-0.09",
         *[_range_text(overall[e]["distance_sd_mm"]) for e in estimators]],
        ["rotation SD (deg)", "0.04-0.06",
         *[_range_text(overall[e]["rotation_sd_deg"]) for e in estimators]],
        ["distance abs. error, max (mm)", "< 0.5",
         *[overall[e]["distance_abs_error_max_mm"] for e in estimators]],
        ["rotation abs. error, max (deg)", "< 0.3",
         *[overall[e]["rotation_abs_error_max_deg"] for e in estimators]],
    ]  # fmt: skip
    return Table("against the paper", ["figure", "paper", *[LABELS[e] for e in estimators]], rows)


def _per_cell(navapp: dict, positions: Sequence[StillPosition], figures: tuple) -> tuple:
    """The detail table and, per figure, the plot's series, one group per (position, camera)."""
    estimators = list(navapp)
    groups: list[str] = []
    series = [{LABELS[e]: [] for e in estimators} for _ in figures]
    rows = []
    for pos in positions:
        for cam in sorted({c for e in estimators for c in navapp[e][pos.name]}):
            groups.append(f"{pos.name} {cam}")
            row = [pos.name, cam]
            for e in estimators:
                cell = navapp[e][pos.name].get(cam)
                for k, (quantity, stat, *_) in enumerate(figures):
                    v = None if cell is None else cell[quantity][stat]
                    series[k][LABELS[e]].append(v)
                    row.append(v)
            row.append(navapp[OWN_POSE][pos.name].get(cam, {}).get("distance_mm", {}).get("n", 0))
            rows.append(row)
    columns = ["position", "camera"]
    columns += [f"{LABELS[e]}: {f[2]}" for e in estimators for f in figures]
    return Table("per position and camera", [*columns, "measurements"], rows), groups, series


def precision_section(
    runs: Mapping[str, TrackedRun],
    positions: Sequence[StillPosition],
    tag_id: int,
    *,
    summary: str,
    plot_name: str = "precision",
) -> Section:
    """Distance and rotation magnitude per still position and camera: mean, SD and, with
    truth, the absolute error of the mean; side by side per estimator."""
    has_truth = bool(positions) and all(p.truth is not None for p in positions)
    figures = CELL_FIGURES if has_truth else CELL_FIGURES[:2]
    navapp = _precision_figures(runs, positions, tag_id)
    estimators = list(navapp)
    overall = {e: _overall([c for p in navapp[e].values() for c in p.values()]) for e in estimators}
    detail, groups, series = _per_cell(navapp, positions, figures)
    section = Section(
        "precision",
        "2. Precision and accuracy of the coil tag",
        summary=summary,
        data={
            "published": published.as_json()["precision"],
            "navapp": navapp,
            "overall": overall,
            "positions": {
                p.name: {"frames": len(p.indices), "note": p.note, "truth": p.truth}
                for p in positions
            },
        },
        tables=[_against_paper(overall, estimators), detail],
    )
    if not has_truth:
        section.notes.append(
            "absolute errors: needs ground truth (the true camera-to-tag pose); only the "
            "spread of repeated measurements is measured here."
        )
    if groups:
        panels = [(f[2], f[3], s, f[4], f[5]) for f, s in zip(figures, series, strict=True)]
        section.plots.append(
            Plot(
                plot_name,
                "precision per still position and camera (log scale); red: the paper's figures",
                plots.precision_panels(groups, panels, "coil tag held still"),
            )
        )
    return section
