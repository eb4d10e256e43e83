"""Section 1: the 2D reprojection error (the paper's eq. 6) per camera against distance."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from navapp.evaluation import metrics, published
from navapp.evaluation.sections import LABELS, OWN_POSE, camera_names, first_run
from navapp.evaluation.tracked import TrackedRun
from navapp.report import plots
from navapp.report.document import Plot, Section, Table

DISTANCE_BIN_MM = 50.0


def _reprojection_stats(
    values: Sequence[float], dist_mm: Sequence[float], edges: np.ndarray
) -> dict:
    s = metrics.summary(values)
    s["trend_px_per_m"] = metrics.trend_per_m(dist_mm, values)
    s["bins"] = [
        {"from_mm": float(lo), "to_mm": float(hi), **metrics.summary(b)}
        for lo, hi, b in zip(
            edges[:-1], edges[1:], metrics.bin_by(values, dist_mm, edges), strict=True
        )
    ]
    return s


def _distance_edges(samples: Sequence) -> np.ndarray:
    """50 mm bins over the paper's 300-750 mm, widened to every sample's distance."""
    lo_mm, hi_mm = published.REPROJECTION_RANGE_MM
    d = [s.distance_mm for s in samples]
    if d:
        lo_mm = min(lo_mm, DISTANCE_BIN_MM * np.floor(min(d) / DISTANCE_BIN_MM))
        hi_mm = max(hi_mm, DISTANCE_BIN_MM * np.ceil(max(d) / DISTANCE_BIN_MM))
    return metrics.distance_bin_edges(lo_mm, hi_mm, DISTANCE_BIN_MM)


@dataclass
class _Series:
    """One estimator's eq. 6 figures per camera: statistics and the values per bin."""

    stats: dict = field(default_factory=dict)
    boxes: dict = field(default_factory=dict)

    def add(self, cam: str, values: list[float], dist_mm: list[float], edges) -> None:
        self.stats[cam] = _reprojection_stats(values, dist_mm, edges)
        self.boxes[cam] = metrics.bin_by(values, dist_mm, edges)


def _reprojection_series(runs: Mapping[str, TrackedRun], truth_corners, edges) -> dict:
    """Own pose, each fusion and (with truth) the corners against the truth, per camera."""
    first = first_run(runs)
    out = {OWN_POSE: _Series(), **{f: _Series() for f in runs}}
    if truth_corners is not None:
        out["truth"] = _Series()
    for cam in camera_names(runs):
        own = [s for s in first.samples if s.camera == cam]
        out[OWN_POSE].add(cam, [s.view_px for s in own], [s.distance_mm for s in own], edges)
        for fusion, run in runs.items():
            fs = [s for s in run.samples if s.camera == cam and s.fused_px is not None]
            out[fusion].add(cam, [s.fused_px for s in fs], [s.distance_mm for s in fs], edges)
        if truth_corners is not None:
            seen = [
                (s, truth_corners[k])
                for s in own
                if (k := (s.frame, s.camera, s.tag_id)) in truth_corners
            ]
            out["truth"].add(
                cam,
                [metrics.corner_residual_px(s.corners_px, t) for s, t in seen],
                [s.distance_mm for s, _ in seen],
                edges,
            )
    return out


def reprojection_section(
    runs: Mapping[str, TrackedRun],
    truth_corners: Mapping[tuple[int, str, int], np.ndarray] | None = None,
) -> Section:
    """Eq. 6 per camera against distance: with each tag's own pose (the paper's
    definition), with each fusion's body pose, and (with truth) the detected corners
    against the rendered ones. ``truth_corners[(frame, camera, tag)]`` is (4, 2)."""
    cams = camera_names(runs)
    first = first_run(runs)
    edges = _distance_edges(first.samples)
    series = _reprojection_series(runs, truth_corners, edges)
    images = {c: len({s.frame for s in first.samples if s.camera == c}) for c in cams}
    estimators = [OWN_POSE, *runs]
    own = series[OWN_POSE].stats
    truth = series.get("truth")
    rows = [
        [cam, published.REPROJECTION_PX.get(cam), *[series[e].stats[cam]["mean"]
                                                    for e in estimators],
         None if truth is None else truth.stats[cam]["mean"], own[cam]["trend_px_per_m"],
         images[cam], own[cam]["n"]]
        for cam in cams
    ]  # fmt: skip
    columns = [
        "camera",
        "paper (px)",
        *[f"{LABELS[e]} (px)" for e in estimators],
        "corners vs truth (px)",
        "own-pose trend (px/m)",
        "images",
        "tag views",
    ]
    section = Section(
        "reprojection",
        "1. 2D reprojection error against distance",
        summary=(
            "The paper's eq. 6: the mean norm of the four corner residuals of a tag, between "
            "the corners the detector found and those its pose projects. 'Own tag pose' is "
            "each tag's own IPPE pose from its four corners (the paper's measurement: 6 "
            "parameters fitted to 8 coordinates, so it is small by construction); the fused "
            "rows reproject each body's fused pose, which must explain every tag in every "
            "camera at once."
        ),
        data={
            "published": published.as_json()["reprojection"],
            "navapp": {e: series[e].stats for e in estimators},
            "bin_edges_mm": edges.tolist(),
            "images_per_camera": images,
        },
        tables=[Table("mean reprojection error per camera (eq. 6)", columns, rows)],
    )
    boxes = {c: {LABELS[e]: series[e].boxes[c] for e in estimators} for c in cams}
    section.plots.append(
        Plot(
            "reprojection_by_distance",
            "reprojection error (eq. 6) per camera and distance; red: the paper's mean",
            plots.box_by_distance(
                boxes,
                edges,
                title="2D reprojection error (eq. 6)",
                ylabel="mean corner residual (px)",
                reference=published.REPROJECTION_PX,
            ),
        )
    )
    if truth is None:
        section.notes.append(
            "corners vs truth: needs ground truth (a simulated recording's truth/)."
        )
        return section
    section.data["corner_error_vs_truth"] = truth.stats
    section.plots.append(
        Plot(
            "reprojection_corners_vs_truth",
            "detected corners against the rendered truth, per camera and distance",
            plots.box_by_distance(
                {c: {"detected - rendered corners": truth.boxes[c]} for c in cams},
                edges,
                title="corner error against the truth",
                ylabel="mean corner error (px)",
            ),
        )
    )
    return section
