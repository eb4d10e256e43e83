"""Section 4: the acquisition time per frame set, whole and per stage."""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from navapp.evaluation import metrics, published
from navapp.evaluation.sections import LABELS
from navapp.evaluation.tracked import STAGES, TrackedRun
from navapp.report import plots
from navapp.report.document import Plot, Section, Table


def _on_cpu(frame: dict[str, float]) -> dict[str, float]:
    """A frame's stages scaled to sum to its thread's CPU time. On a shared machine the
    wall time of a stage includes the time the thread waited for a core; scaling assumes
    the wait fell on the stages in proportion, which is what an estimate can do."""
    factor = min(frame["cpu"] / frame["total"], 1.0) if frame["total"] > 0 else 1.0
    return {st: frame[st] * factor for st in STAGES}


def _timing_row(label: str, t: dict) -> list:
    return [label, t["mean"], t["sd"], t["min"], t["max"], t["share_under_limit"], t["n"]]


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
    wall_means: dict[str, dict[str, float]] = {}
    cpu_means: dict[str, dict[str, float]] = {}
    for fusion, frames in staged.items():
        navapp[fusion] = {
            "one_thread": metrics.timing([f["total"] / 1000.0 for f in frames], limit),
            "one_thread_cpu": metrics.timing([f["cpu"] / 1000.0 for f in frames], limit),
            "stages_ms": {st: metrics.summary([f[st] for f in frames]) for st in STAGES},
            "stages_cpu_ms": {
                st: metrics.summary([_on_cpu(f)[st] for f in frames]) for st in STAGES
            },
        }
        if fusion == "joint":
            times_ms[f"{LABELS[fusion]}, one thread"] = [f["total"] for f in frames]
        times_ms[f"{LABELS[fusion]}, one thread, CPU time"] = [f["cpu"] for f in frames]
        wall_means[fusion] = {st: float(np.mean([f[st] for f in frames])) for st in STAGES}
        cpu_means[fusion] = {st: float(np.mean([_on_cpu(f)[st] for f in frames])) for st in STAGES}
    for fusion, run in runs.items():
        if run.frame_ms:
            navapp.setdefault(fusion, {})["navapp_track_loop"] = metrics.timing(
                [t / 1000.0 for t in run.frame_ms], limit
            )
    if "joint" in runs and runs["joint"].frame_ms:
        times_ms[f"{LABELS['joint']}, navapp track (threads, prefetch)"] = runs["joint"].frame_ms
    rows = [_timing_row("paper", {
        "mean": published.ACQUISITION_MEAN_S, "sd": published.ACQUISITION_SD_S,
        "min": published.ACQUISITION_RANGE_S[0], "max": published.ACQUISITION_RANGE_S[1],
        "share_under_limit": None, "n": published.ACQUISITION_FRAMES})]  # fmt: skip
    kinds = (("one_thread", "one thread"), ("one_thread_cpu", "one thread, CPU time"),
             ("navapp_track_loop", "navapp track"))  # fmt: skip
    for fusion, d in navapp.items():
        rows += [_timing_row(f"{LABELS[fusion]}, {label}", d[k]) for k, label in kinds if d.get(k)]
    stage_rows = [
        [f"{LABELS[f]}, {how}", *[m[f][st] for st in STAGES], sum(m[f].values())]
        for how, m in (("wall", wall_means), ("on CPU", cpu_means))
        for f in m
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
            Table(
                "mean per stage, one thread (ms); 'on CPU': each frame's stages scaled to "
                "its thread's CPU time",
                ["run", *STAGES, "total"],
                stage_rows,
            ),
        ],
    )
    if times_ms:
        section.plots.append(
            Plot(
                "acquisition_time",
                "time per frame set: histogram and per-stage breakdown (on CPU); red: the paper's",
                plots.timing(
                    times_ms,
                    {LABELS[f]: v for f, v in cpu_means.items()},
                    paper_mean_s=published.ACQUISITION_MEAN_S,
                    paper_range_s=published.ACQUISITION_RANGE_S,
                    limit_s=limit,
                    title="acquisition time per frame set",
                ),
            )
        )
    return section
