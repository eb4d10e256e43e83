"""The report sections both ``navapp bench paper`` and ``navapp qa`` write.

Each section carries navapp's figures beside the paper's (``published``) in its JSON,
one comparison table, detail tables and plots. Truth, where a caller has it (the
simulator's), adds the columns that need it; without it they say so.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from navapp.evaluation import metrics, published
from navapp.evaluation.tracked import STAGES, TrackedRun
from navapp.report import plots
from navapp.report.document import NEEDS_TRUTH, Plot, Section, Table

OWN_POSE = "own pose"  # each tag's own IPPE pose from its detected corners (the paper's eq. 6)
DISTANCE_BIN_MM = 50.0

# Labels of the estimators, as tables and plots name them.
LABELS = {OWN_POSE: "own tag pose", "joint": "navapp joint", "paper": "navapp --fusion paper"}


def _camera_names(runs: Mapping[str, TrackedRun]) -> list[str]:
    return next(iter(runs.values())).rig.camera_names


# ------------------------------------------------------------------ 1. reprojection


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


def reprojection_section(
    runs: Mapping[str, TrackedRun],
    truth_corners: Mapping[tuple[int, str, int], np.ndarray] | None = None,
    *,
    plot_prefix: str = "reprojection",
) -> Section:
    """Eq. 6 per camera against distance: with each tag's own pose (the paper's
    definition), with each fusion's body pose, and (with truth) the detected corners
    against the rendered ones. ``truth_corners[(frame, camera, tag)]`` is (4, 2)."""
    cams = _camera_names(runs)
    first = runs["joint"] if "joint" in runs else next(iter(runs.values()))
    lo_mm, hi_mm = published.REPROJECTION_RANGE_MM
    all_d = [s.distance_mm for s in first.samples]
    if all_d:
        lo_mm = min(lo_mm, DISTANCE_BIN_MM * np.floor(min(all_d) / DISTANCE_BIN_MM))
        hi_mm = max(hi_mm, DISTANCE_BIN_MM * np.ceil(max(all_d) / DISTANCE_BIN_MM))
    edges = metrics.distance_bin_edges(lo_mm, hi_mm, DISTANCE_BIN_MM)
    navapp: dict = {OWN_POSE: {}}
    boxes: dict[str, dict[str, list[list[float]]]] = {c: {} for c in cams}
    truth_stats: dict = {}
    truth_boxes: dict[str, dict[str, list[list[float]]]] = {c: {} for c in cams}
    images: dict[str, int] = {}
    for cam in cams:
        own = [s for s in first.samples if s.camera == cam]
        images[cam] = len({s.frame for s in own})
        d = [s.distance_mm for s in own]
        navapp[OWN_POSE][cam] = _reprojection_stats([s.view_px for s in own], d, edges)
        boxes[cam][LABELS[OWN_POSE]] = metrics.bin_by([s.view_px for s in own], d, edges)
        if truth_corners is not None:
            pairs = [
                (metrics.corner_residual_px(s.corners_px, truth_corners[k]), s.distance_mm)
                for s in own
                if (k := (s.frame, s.camera, s.tag_id)) in truth_corners
            ]
            e = [p[0] for p in pairs]
            dd = [p[1] for p in pairs]
            truth_stats[cam] = _reprojection_stats(e, dd, edges)
            truth_boxes[cam]["detected - rendered corners"] = metrics.bin_by(e, dd, edges)
    for fusion, run in runs.items():
        navapp[fusion] = {}
        for cam in cams:
            fs = [s for s in run.samples if s.camera == cam and s.fused_px is not None]
            d = [s.distance_mm for s in fs]
            navapp[fusion][cam] = _reprojection_stats([s.fused_px for s in fs], d, edges)
            boxes[cam][LABELS[fusion]] = metrics.bin_by([s.fused_px for s in fs], d, edges)
    rows = []
    for cam in cams:
        row = [cam, published.REPROJECTION_PX.get(cam), navapp[OWN_POSE][cam]["mean"]]
        row += [navapp[f][cam]["mean"] for f in runs]
        row += [
            truth_stats.get(cam, {}).get("mean") if truth_corners is not None else None,
            navapp[OWN_POSE][cam]["trend_px_per_m"],
            images[cam],
            navapp[OWN_POSE][cam]["n"],
        ]
        rows.append(row)
    columns = ["camera", "paper (px)", f"{LABELS[OWN_POSE]} (px)"]
    columns += [f"{LABELS[f]} (px)" for f in runs]
    columns += ["corners vs truth (px)", "own-pose trend (px/m)", "images", "tag views"]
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
            "navapp": navapp,
            "bin_edges_mm": edges.tolist(),
            "images_per_camera": images,
        },
        tables=[Table("mean reprojection error per camera (eq. 6)", columns, rows)],
    )
    if truth_corners is not None:
        section.data["corner_error_vs_truth"] = truth_stats
    else:
        section.notes.append(
            "corners vs truth: needs ground truth (a simulated recording's truth/)."
        )
    section.plots.append(
        Plot(
            f"{plot_prefix}_by_distance",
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
    if truth_corners is not None:
        section.plots.append(
            Plot(
                f"{plot_prefix}_corners_vs_truth",
                "detected corners against the rendered truth, per camera and distance",
                plots.box_by_distance(
                    truth_boxes,
                    edges,
                    title="corner error against the truth",
                    ylabel="mean corner error (px)",
                ),
            )
        )
    return section


# ------------------------------------------------------------------ 2. precision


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
    first = runs["joint"] if "joint" in runs else next(iter(runs.values()))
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


def _range(values: list[float | None]) -> list[float] | None:
    v = [x for x in values if x is not None]
    return [min(v), max(v)] if v else None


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
    estimators = [OWN_POSE, *runs]
    navapp: dict = {e: {} for e in estimators}
    for pos in positions:
        measured = coil_tag_measurements(runs, pos.indices, tag_id)
        for est in estimators:
            navapp[est][pos.name] = {}
            for cam, m in sorted(measured.get(est, {}).items()):
                true = (pos.truth or {}).get(cam)
                navapp[est][pos.name][cam] = {
                    "distance_mm": metrics.precision(
                        m.distance_mm, None if true is None else true[0]
                    ),
                    "rotation_deg": metrics.precision(
                        m.rotation_deg, None if true is None else true[1]
                    ),
                }
    overall = {}
    for est in estimators:
        cells = [c for p in navapp[est].values() for c in p.values()]
        overall[est] = {
            "distance_sd_mm": _range([c["distance_mm"]["sd"] for c in cells]),
            "rotation_sd_deg": _range([c["rotation_deg"]["sd"] for c in cells]),
            "distance_abs_error_max_mm": max(
                [
                    c["distance_mm"]["abs_error"]
                    for c in cells
                    if c["distance_mm"]["abs_error"] is not None
                ],
                default=None,
            ),
            "rotation_abs_error_max_deg": max(
                [
                    c["rotation_deg"]["abs_error"]
                    for c in cells
                    if c["rotation_deg"]["abs_error"] is not None
                ],
                default=None,
            ),
        }

    def fmt_range(r: list[float] | None) -> str | None:
        return None if r is None else f"{metrics_fmt(r[0])}-{metrics_fmt(r[1])}"

    rows = [
        [
            "distance SD (mm)",
            "0.07-0.09",
            *[fmt_range(overall[e]["distance_sd_mm"]) for e in estimators],
        ],
        [
            "rotation SD (deg)",
            "0.04-0.06",
            *[fmt_range(overall[e]["rotation_sd_deg"]) for e in estimators],
        ],
        [
            "distance abs. error, max (mm)",
            "< 0.5",
            *[overall[e]["distance_abs_error_max_mm"] for e in estimators],
        ],
        [
            "rotation abs. error, max (deg)",
            "< 0.3",
            *[overall[e]["rotation_abs_error_max_deg"] for e in estimators],
        ],
    ]
    detail = []
    groups: list[str] = []
    series: dict[str, dict[str, list]] = {
        k: {LABELS[e]: [] for e in estimators} for k in ("dsd", "rsd", "dae", "rae")
    }
    for pos in positions:
        cams = sorted({c for e in estimators for c in navapp[e][pos.name]})
        for cam in cams:
            groups.append(f"{pos.name} {cam}")
            row = [pos.name, cam]
            for e in estimators:
                c = navapp[e][pos.name].get(cam)
                vals = (
                    (None,) * 4
                    if c is None
                    else (
                        c["distance_mm"]["sd"],
                        c["rotation_deg"]["sd"],
                        c["distance_mm"]["abs_error"],
                        c["rotation_deg"]["abs_error"],
                    )
                )
                for key, v in zip(("dsd", "rsd", "dae", "rae"), vals, strict=True):
                    series[key][LABELS[e]].append(v)
                row += list(vals[:2]) + (list(vals[2:]) if has_truth else [])
            n = navapp[OWN_POSE][pos.name].get(cam, {}).get("distance_mm", {}).get("n", 0)
            row.append(n)
            detail.append(row)
    per = ["distance SD (mm)", "rotation SD (deg)"] + (
        ["distance abs. error (mm)", "rotation abs. error (deg)"] if has_truth else []
    )
    detail_cols = (
        ["position", "camera"]
        + [f"{LABELS[e]}: {p}" for e in estimators for p in per]
        + ["measurements"]
    )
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
        tables=[
            Table("against the paper", ["figure", "paper", *[LABELS[e] for e in estimators]], rows),
            Table("per position and camera", detail_cols, detail),
        ],
    )
    if not has_truth:
        section.notes.append(
            "absolute errors: needs ground truth (the true camera-to-tag pose); only the "
            "spread of repeated measurements is measured here."
        )
    if groups:
        panels = [
            (
                "distance SD",
                "SD of camera-to-tag distance (mm)",
                series["dsd"],
                published.DISTANCE_SD_MM,
                None,
            ),
            (
                "rotation SD",
                "SD of rotation magnitude (deg)",
                series["rsd"],
                published.ROTATION_SD_DEG,
                None,
            ),
        ]
        if has_truth:
            panels += [
                (
                    "distance abs. error",
                    "|mean - true| distance (mm)",
                    series["dae"],
                    None,
                    published.DISTANCE_ABS_ERROR_MAX_MM,
                ),
                (
                    "rotation abs. error",
                    "|mean - true| rotation (deg)",
                    series["rae"],
                    None,
                    published.ROTATION_ABS_ERROR_MAX_DEG,
                ),
            ]
        section.plots.append(
            Plot(
                plot_name,
                "precision per still position and camera (log scale); red: the paper's figures",
                plots.precision_panels(groups, panels, "coil tag held still"),
            )
        )
    return section


def metrics_fmt(x: float) -> str:
    return f"{x:.3g}" if abs(x) < 1 else f"{x:.2f}"


# ------------------------------------------------------------------ 4. acquisition


def acquisition_section(
    runs: Mapping[str, TrackedRun],
    staged: Mapping[str, list[dict[str, float]]],
    *,
    summary: str,
) -> Section:
    """Time per frame set: each stage alone on one thread (``staged``: per fusion, one dict
    per frame) and ``navapp track``'s own loop (``runs[...].frame_ms``)."""
    limit = published.ACQUISITION_LIMIT_S
    navapp: dict = {}
    times_ms: dict[str, list[float]] = {}
    stage_means: dict[str, dict[str, float]] = {}
    for fusion, frames in staged.items():
        totals_s = [f["total"] / 1000.0 for f in frames]
        navapp[fusion] = {
            "one_thread": metrics.timing(totals_s, limit),
            "stages_ms": {st: metrics.summary([f[st] for f in frames]) for st in STAGES},
        }
        times_ms[f"{LABELS[fusion]}, one thread"] = [f["total"] for f in frames]
        stage_means[fusion] = {st: float(np.mean([f[st] for f in frames])) for st in STAGES}
    for fusion, run in runs.items():
        if run.frame_ms:
            navapp.setdefault(fusion, {})["navapp_track_loop"] = metrics.timing(
                [t / 1000.0 for t in run.frame_ms], limit
            )
    if "joint" in runs and runs["joint"].frame_ms:
        times_ms[f"{LABELS['joint']}, navapp track (threads, prefetch)"] = runs["joint"].frame_ms
    rows = [
        [
            "paper",
            published.ACQUISITION_MEAN_S,
            published.ACQUISITION_SD_S,
            published.ACQUISITION_RANGE_S[0],
            published.ACQUISITION_RANGE_S[1],
            None,
            published.ACQUISITION_FRAMES,
        ]
    ]
    for fusion, d in navapp.items():
        for key, label in (("one_thread", "one thread"), ("navapp_track_loop", "navapp track")):
            t = d.get(key)
            if t:
                rows.append(
                    [
                        f"{LABELS[fusion]}, {label}",
                        t["mean"],
                        t["sd"],
                        t["min"],
                        t["max"],
                        t["share_under_limit"],
                        t["n"],
                    ]
                )
    stage_rows = [
        [LABELS[f], *[stage_means[f][st] for st in STAGES], sum(stage_means[f].values())]
        for f in stage_means
    ]
    section = Section(
        "acquisition",
        "4. Acquisition time",
        summary=summary,
        data={"published": published.as_json()["acquisition"], "navapp": navapp},
        tables=[
            Table(
                "time per frame set (s)",
                ["run", "mean", "SD", "min", "max", f"share < {limit:g} s", "frames"],
                rows,
            ),
            Table("mean per stage, one thread (ms)", ["run", *STAGES, "total"], stage_rows),
        ],
    )
    if times_ms:
        section.plots.append(
            Plot(
                "acquisition_time",
                "time per frame set: histogram and per-stage breakdown; red: the paper's",
                plots.timing(
                    times_ms,
                    {LABELS[f]: v for f, v in stage_means.items()},
                    paper_mean_s=published.ACQUISITION_MEAN_S,
                    paper_range_s=published.ACQUISITION_RANGE_S,
                    limit_s=limit,
                    title="acquisition time per frame set",
                ),
            )
        )
    return section


def needs_truth_section(key: str, title: str, why: str) -> Section:
    """A section a recording without truth cannot fill, with the paper's figures kept."""
    return Section(
        key,
        title,
        status=NEEDS_TRUTH,
        summary=why,
        data={"published": published.as_json()[key], "navapp": None},
    )
