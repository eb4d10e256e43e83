"""``navapp bench paper``: the four experiments, one report, and the README's table.

Each experiment's wall and CPU time is kept in ``report.json`` (``meta.timings``) with
the load average before and after: on a shared machine the wall time says little, and
the CPU time is what extrapolates to another machine.
"""

from __future__ import annotations

import os
import shutil
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

from navapp.anatomy import Anatomy
from navapp.evaluation import published
from navapp.paperbench import experiments, scenes, stimulation
from navapp.report.document import Report, Section, cell, machine, write_report


def _timed(timings: dict, name: str, fn: Callable, *args):
    t0, c0 = time.perf_counter(), time.process_time()
    out = fn(*args)
    timings[name] = {
        "wall_s": round(time.perf_counter() - t0, 1),
        "cpu_s": round(time.process_time() - c0, 1),
    }
    print(
        f"{name}: {timings[name]['wall_s']:.0f} s (CPU {timings[name]['cpu_s']:.0f} s)",
        file=sys.stderr,
        flush=True,
    )
    return out


def run_paper_bench(
    out_dir: str | Path,
    *,
    quick: bool = False,
    seed: int = 0,
    workdir: str | Path | None = None,
    sizes: scenes.Sizes | None = None,
    command: str = "",
) -> Report:
    """Render, track and measure the four experiments; write the report into ``out_dir``.

    ``workdir`` keeps the rendered recordings (reused by a later run with the same sizes
    and seed); without it they go to a temporary folder removed at the end.
    """
    sizes = sizes or (scenes.QUICK if quick else scenes.FULL)
    own_tmp = workdir is None
    work = Path(tempfile.mkdtemp(prefix="navapp-paper-")) if own_tmp else Path(workdir)
    work.mkdir(parents=True, exist_ok=True)
    timings: dict = {}
    load_before = os.getloadavg()
    t0, c0 = time.perf_counter(), time.process_time()
    try:
        anatomy = _timed(timings, "load the template brain", Anatomy.load_template)
        sections = [
            _timed(
                timings, "1. reprojection", experiments.reprojection, work, anatomy, sizes, seed
            ),
            _timed(timings, "2. precision", experiments.precision, work, anatomy, sizes, seed),
        ]
        stim = _timed(
            timings, "3. stimulation", stimulation.stimulation, work, anatomy, sizes, seed
        )
        sections.append(stim.section)
        sections.append(
            _timed(timings, "4. acquisition", experiments.acquisition, stim, anatomy, sizes)
        )
    finally:
        if own_tmp:
            shutil.rmtree(work, ignore_errors=True)
    timings["total"] = {
        "wall_s": round(time.perf_counter() - t0, 1),
        "cpu_s": round(time.process_time() - c0, 1),
    }
    report = Report(
        title="navapp against the paper: its four experiments on simulated rigs",
        kind="navapp-bench-paper/1",
        sections=sections,
        intro=(
            f"Reference: {published.SOURCE} ({published.RIG}). Simulated rigs (navapp's "
            "renderer: three 1920x1080 webcams, lens distortion, blur, noise, uneven light), "
            "truth known. Each experiment is measured with the paper's own metric, for "
            "navapp's default joint fusion and for --fusion paper (the paper's "
            "inverse-variance fusion), beside the paper's published figures."
        ),
        meta={
            "command": command or "navapp bench paper",
            "quick": quick,
            "seed": seed,
            "machine": machine(),
            "load_average_before": [round(x, 1) for x in load_before],
            "load_average_after": [round(x, 1) for x in os.getloadavg()],
            "timings": timings,
        },
    )
    write_report(report, out_dir)
    return report


def _get(section: Section, *path):
    d = section.data
    for p in path:
        if d is None:
            return None
        d = d.get(p) if isinstance(d, dict) else None
    return d


def readme_table(report: Report) -> str:
    """The paper-versus-navapp table of the README, from a report's figures."""
    rep, pre, stim, acq = (
        report.section(k) for k in ("reprojection", "precision", "stimulation", "acquisition")
    )

    def means(section: Section, est: str) -> str:
        vals = [_get(section, "navapp", est, c, "mean") for c in ("cam0", "cam1", "cam2")]
        return " / ".join(cell(v) for v in vals)

    def rng(est: str, key: str) -> str:
        r = _get(pre, "overall", est, key)
        return "-" if r is None else f"{cell(r[0])}-{cell(r[1])}"

    def stim_cell(est: str) -> str:
        m = _get(stim, "navapp", est, "mean")
        bins = _get(stim, "navapp", est, "bins") or []
        counts = "/".join(str(b["count"]) for b in bins)
        return f"{cell(m)} (bins {counts})"

    def acq_cell(est: str, key: str = "one_thread") -> str:
        t = _get(acq, "navapp", est, key)
        return (
            "-"
            if not t
            else f"{cell(t['mean'])} ± {cell(t['sd'])} ({cell(t['min'])}-{cell(t['max'])})"
        )

    own = "own pose"
    rows = [
        "| experiment (metric) | paper | navapp, own tag pose | navapp joint "
        "| navapp --fusion paper |",
        "|---|---|---|---|---|",
        f"| 1. reprojection, eq. 6 (px, cam0 / cam1 / cam2) | 0.063 / 0.064 / 0.069 "
        f"| {means(rep, own)} | {means(rep, 'joint')} | {means(rep, 'paper')} |",
        f"| 2. distance SD over the still positions (mm) | 0.07-0.09 "
        f"| {rng(own, 'distance_sd_mm')} | {rng('joint', 'distance_sd_mm')} "
        f"| {rng('paper', 'distance_sd_mm')} |",
        f"| 2. rotation SD (deg) | 0.04-0.06 | {rng(own, 'rotation_sd_deg')} "
        f"| {rng('joint', 'rotation_sd_deg')} | {rng('paper', 'rotation_sd_deg')} |",
        "| 2. distance / rotation abs. error, max (mm / deg) | < 0.5 / < 0.3 "
        + "".join(f"| {cell(_get(pre, 'overall', e, 'distance_abs_error_max_mm'))} / "
                  f"{cell(_get(pre, 'overall', e, 'rotation_abs_error_max_deg'))} "
                  for e in (own, "joint", "paper")) + "|",
        f"| 3. stimulation-point error, mean of 15 targets (mm; targets < 4 / 4-6 / > 6 mm) "
        f"| 4.94 | - | {stim_cell('joint')} | {stim_cell('paper')} |",
        f"| 4. time per frame set, one thread (s; mean ± SD (min-max)) | 0.59 ± 0.09 "
        f"(0.34-0.88) | - | {acq_cell('joint')} | {acq_cell('paper')} |",
        f"| 4. the same, that thread's CPU time (s) | - | - "
        f"| {acq_cell('joint', 'one_thread_cpu')} | {acq_cell('paper', 'one_thread_cpu')} |",
    ]  # fmt: skip
    return "\n".join(rows)
