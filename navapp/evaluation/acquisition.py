"""Section 4: the acquisition time per frame set, whole and per stage."""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from navapp.evaluation import metrics, published
from navapp.evaluation.sections import LABELS
from navapp.evaluation.tracked import STAGES, TrackedRun
from navapp.report import plots
from navapp.report.document import Plot, Section, Table


def acquisition_section(
    runs: Mapping[str, TrackedRun],
    staged: Mapping[str, list[dict[str, float]]],
    *,
    summary: str,
) -> Section:
    """Time per frame set: each stage alone on one thread (``staged``: per fusion, one dict
    per frame), that thread's CPU time (what it takes on a core of its own: other jobs on
    a shared machine stretch the wall time), and ``navapp track``'s own loop
    (``runs[...].frame_ms``)."""
    limit = published.ACQUISITION_LIMIT_S
    navapp: dict = {}
    times_ms: dict[str, list[float]] = {}
    stage_means: dict[str, dict[str, float]] = {}
    for fusion, frames in staged.items():
        navapp[fusion] = {
            "one_thread": metrics.timing([f["total"] / 1000.0 for f in frames], limit),
            "one_thread_cpu": metrics.timing([f["cpu"] / 1000.0 for f in frames], limit),
            "stages_ms": {st: metrics.summary([f[st] for f in frames]) for st in STAGES},
        }
        times_ms[f"{LABELS[fusion]}, one thread"] = [f["total"] for f in frames]
        times_ms[f"{LABELS[fusion]}, one thread, CPU time"] = [f["cpu"] for f in frames]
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
        for key, label in (
            ("one_thread", "one thread"),
            ("one_thread_cpu", "one thread, CPU time"),
            ("navapp_track_loop", "navapp track"),
        ):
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
