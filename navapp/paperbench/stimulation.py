"""Experiment 3: the stimulation-point error over 15 targets, with the full chain.

A simulated pointer session registers the template brain (pivot, fiducials, a scalp
sweep), then the coil rests on each target in turn; the stimulation point navapp shows
is compared with the true one, per target, for both fusions.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from navapp.anatomy import Anatomy
from navapp.anatomy.digitize import load_digitization_log, register_digitization
from navapp.evaluation import metrics, published
from navapp.evaluation.sections import LABELS
from navapp.evaluation.tracked import TrackedRun, track_run
from navapp.paperbench import scenes
from navapp.paperbench.recordings import FUSIONS, render, truth_lines
from navapp.recording import Recording
from navapp.report import plots
from navapp.report.document import Plot, Section, Table, cell
from navapp.sim import SimParams, SimScene
from navapp.targeting import stimulation_point


@dataclass
class StimulationResult:
    section: Section
    coil_rec: Path
    coil_frames: list[int]
    runs: dict[str, TrackedRun]  # the coil part, per fusion
    T_head_mri: dict[str, np.ndarray]


def _coil_schedule(
    params: SimParams, seed: int, sizes: scenes.Sizes
) -> tuple[int, int, dict[int, int]]:
    """First coil frame, frames in all (the session, then one dwell per target), and
    frame -> index of the target the coil rests on (dwells only)."""
    n_targets = len(params.coil_targets)
    with SimScene(params, seed) as sc:
        c0 = sc.digitization_frames
        n = c0 + n_targets * sizes.dwell_frames + (n_targets - 1) * sizes.move_frames + 1
        on = {}
        for f in range(c0, n):
            seg = sc.coil_trajectory.segment_at(f - c0)
            if seg.src == seg.dst:
                on[f] = seg.src
    return c0, n, on


def _distance_mm(a: np.ndarray | None, b: np.ndarray | None) -> float | None:
    return None if a is None or b is None else 1000.0 * float(np.linalg.norm(a - b))


def _mean(v: list[float]) -> float | None:
    return float(np.mean(v)) if v else None


def _per_target(
    run: TrackedRun,
    on_target: dict[int, int],
    true_point: dict,
    dwell: dict[int, int],
    registration_only: Callable,
) -> list[dict]:
    """Per target, over the frames the coil rests on it: the error of navapp's cortex
    stimulation point and of its scalp entry point against the truth, and of the point
    the true coil pose gives through navapp's registration (the registration's share)."""
    cortex: dict[int, list[float]] = {}
    scalp: dict[int, list[float]] = {}
    reg: dict[int, list[float]] = {}
    for i, fr in enumerate(run.frames):
        k, p_true = on_target.get(fr), true_point[fr]
        if k is None or p_true is None:
            continue
        p = run.stim[i]
        if p is not None:
            cortex.setdefault(k, []).append(_distance_mm(p.point_head, p_true.point_head))
            e = _distance_mm(p.scalp_point_head, p_true.scalp_point_head)
            if e is not None:
                scalp.setdefault(k, []).append(e)
        p_reg = registration_only(fr)
        if p_reg is not None:
            reg.setdefault(k, []).append(_distance_mm(p_reg.point_head, p_true.point_head))
    return [
        {
            "target": name,
            "label": label,
            "error_mm": _mean(cortex.get(k, [])),
            "scalp_error_mm": _mean(scalp.get(k, [])),
            "registration_only_mm": _mean(reg.get(k, [])),
            "frames_tracked": len(cortex.get(k, [])),
            "frames": dwell[k],
        }
        for k, (name, label) in enumerate(scenes.STIMULATION_TARGETS)
    ]


def _register(rec: Path, run: TrackedRun, anatomy: Anatomy):
    return register_digitization(
        run.pose_table(), load_digitization_log(rec / "session.json"), anatomy, tool="pointer"
    )


def stimulation(
    workdir: Path, anatomy: Anatomy, sizes: scenes.Sizes, seed: int
) -> StimulationResult:
    """Registration from the pointer session, then the coil on each of the 15 targets."""
    params = scenes.stimulation_scene(anatomy, sizes)
    n_targets = len(scenes.STIMULATION_TARGETS)
    c0, n, on_target = _coil_schedule(params, seed, sizes)
    rec = render(workdir, params, n, seed, sizes.image_scale)
    T_true = np.array(
        json.loads((rec / "truth" / "registration.json").read_text())["T_head_mri_true"]
    )
    truth = {d["frame"]: np.array(d["T_head_coil"]) for d in truth_lines(rec, "poses.jsonl")}
    rig = Recording.open(rec).rig
    digitization = list(range(c0))
    coil = list(range(c0, n))
    regs, runs, T_est = {}, {}, {}
    for f in FUSIONS:
        dig = track_run(rec, rig, f, frames=digitization, desc=f"pointer session ({f})")
        regs[f] = _register(rec, dig, anatomy)
        T_est[f] = regs[f].T_head_mri
        runs[f] = track_run(
            rec,
            rig,
            f,
            anatomy=anatomy,
            T_head_mri=T_est[f],
            frames=coil,
            desc=f"coil on the targets ({f})",
        )
    true_point = {fr: stimulation_point(anatomy, truth[fr], T_true) for fr in coil}
    dwell = {k: sum(1 for v in on_target.values() if v == k) for k in range(n_targets)}
    per_target = {
        f: _per_target(
            runs[f],
            on_target,
            true_point,
            dwell,
            lambda fr, f=f: stimulation_point(anatomy, truth[fr], T_est[f]),
        )
        for f in FUSIONS
    }
    section = _stimulation_section(per_target, regs, sizes)
    return StimulationResult(section, rec, coil, runs, T_est)


def _errors_summary(targets: list[dict], key: str) -> dict:
    e = [t[key] for t in targets if t[key] is not None]
    s = metrics.summary(e)
    return {
        **{k: s[k] for k in ("n", "mean", "sd", "median", "max")},
        "bins": metrics.error_bins(e, published.STIMULATION_BINS_MM),
    }


POINTS = (("error_mm", "cortex stimulation point"), ("scalp_error_mm", "scalp entry point"))


def _stimulation_section(per_target: dict[str, list[dict]], regs: dict, sizes) -> Section:
    bins = published.STIMULATION_BINS_MM
    fus = list(per_target)
    navapp = {}
    for f, targets in per_target.items():
        r = regs[f]
        navapp[f] = {
            "targets": targets,
            **_errors_summary(targets, "error_mm"),
            "scalp": _errors_summary(targets, "scalp_error_mm"),
            "targets_not_tracked": [t["target"] for t in targets if t["error_mm"] is None],
            "registration": {
                "fre_mm": r.fre_mm,
                "icp_rms_mm": None if r.icp is None else r.icp.rms_mm,
                "scale": [float(s) for s in r.scale],
                "scalp_points": len(r.scalp_points_head),
            },
        }
    summary_rows = []
    for key, what in POINTS:
        figs = [navapp[f] if key == "error_mm" else navapp[f]["scalp"] for f in fus]
        paper_mean = published.STIMULATION_MEAN_MM if key == "error_mm" else None
        summary_rows += [
            [f"{what}: mean (mm)", paper_mean, *[g["mean"] for g in figs]],
            [
                f"{what}: median / max (mm)",
                None,
                *[f"{cell(g['median'])} / {cell(g['max'])}" for g in figs],
            ],
            [
                f"{what}: targets " + " / ".join(b["bin"] for b in figs[0]["bins"]),
                None,
                *[" / ".join(str(b["count"]) for b in g["bins"]) for g in figs],
            ],
        ]
    target_rows = []
    for k, t in enumerate(per_target[fus[0]]):
        row = [t["target"], t["label"]]
        for f in fus:
            pt = per_target[f][k]
            row += [pt["error_mm"], pt["scalp_error_mm"], pt["registration_only_mm"]]
        row.append(t["frames"])
        target_rows.append(row)
    cols = ["target", "10-10"]
    for f in fus:
        cols += [f"{LABELS[f]}: cortex (mm)", "scalp (mm)", "registration alone (mm)"]
    cols.append("frames on target")
    reg_rows = [
        [
            LABELS[f],
            navapp[f]["registration"]["icp_rms_mm"],
            *[navapp[f]["registration"]["fre_mm"].get(k) for k in ("nasion", "lpa", "rpa")],
            navapp[f]["registration"]["scale"][0],
            navapp[f]["registration"]["scalp_points"],
        ]
        for f in fus
    ]
    names = [t["target"] for t in per_target[fus[0]]]
    panels = [
        (what, {LABELS[f]: [t[key] for t in per_target[f]] for f in fus}) for key, what in POINTS
    ]
    section = Section(
        "stimulation",
        "3. Stimulation-point error over 15 targets",
        summary=(
            "The full chain: the template brain registered from a simulated pointer session "
            "(pivot, nasion, LPA, RPA, a scalp sweep; the head is the template scalp scaled "
            "by 1.03 and turned), then the coil resting on each target "
            f"({sizes.dwell_frames} frames each) while the head sways. Error: the "
            "stimulation point navapp shows (its tracked coil, its registration) against "
            "the true one (true coil pose, true registration) in the head frame, averaged "
            "over the frames on the target; for the first hit of the coil axis on the "
            "cortex (navapp's stimulation point) and for where the axis enters the scalp "
            "(the point a phantom study marks). 'Registration alone' casts the true coil "
            "pose through navapp's registration."
        ),
        data={"published": published.as_json()["stimulation"], "navapp": navapp},
        tables=[
            Table(
                "against the paper", ["figure", "paper", *[LABELS[f] for f in fus]], summary_rows
            ),
            Table("per target", cols, target_rows),
            Table(
                "registration",
                [
                    "run",
                    "ICP RMS (mm)",
                    "FRE nasion (mm)",
                    "FRE LPA (mm)",
                    "FRE RPA (mm)",
                    "scale",
                    "scalp points",
                ],
                reg_rows,
            ),
        ],
        plots=[
            Plot(
                "stimulation_targets",
                "stimulation-point error per target (cortex point, scalp entry); lines: the "
                "paper's 4 and 6 mm bins, red: its mean",
                plots.target_errors(
                    names,
                    panels,
                    bins_mm=bins,
                    paper_mean_mm=published.STIMULATION_MEAN_MM,
                    title="stimulation-point error per target",
                ),
            )
        ],
    )
    for f in fus:
        if navapp[f]["targets_not_tracked"]:
            section.notes.append(
                f"{LABELS[f]}: no tracked frame on "
                f"{', '.join(navapp[f]['targets_not_tracked'])} (left out of the mean)."
            )
    return section
