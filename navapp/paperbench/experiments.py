"""The paper's four experiments on simulated rigs: render, track both ways, measure.

Each experiment renders its own recordings (``scenes.py``) into the work folder (kept
ones are reused), tracks them as ``navapp track`` does with ``--fusion joint`` and
``--fusion paper``, and measures them with the paper's metric against the simulator's
truth (``truth/``, which no tracker reads).
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from navapp.anatomy import Anatomy
from navapp.anatomy.digitize import load_digitization_log, register_digitization
from navapp.config import load_rig
from navapp.evaluation import metrics, published
from navapp.evaluation.sections import (
    LABELS,
    StillPosition,
    acquisition_section,
    precision_section,
    reprojection_section,
)
from navapp.evaluation.tracked import FRAME_OFFSET, TrackedRun, concat, staged_timing, track_run
from navapp.geometry import inv_T
from navapp.paperbench import scenes
from navapp.progress import Bar
from navapp.recording import Recording
from navapp.report import plots
from navapp.report.document import Plot, Section, Table, cell
from navapp.sim import SimParams, SimScene, simulate
from navapp.targeting import stimulation_point

FUSIONS = ("joint", "paper")


def render(workdir: Path, params: SimParams, frames: int, seed: int, scale: float) -> Path:
    """The recording of ``params`` (kept from an earlier run when complete)."""
    rec = workdir / f"{params.name}-s{seed}-f{frames}-x{scale:g}"
    if not (rec / "truth" / "scene.json").exists():
        if rec.exists():  # an interrupted render: start it again
            import shutil

            shutil.rmtree(rec)
        with Bar(frames, f"render {params.name}") as bar:
            simulate(rec, params, frames, seed, image_scale=scale, on_frame=lambda _f: bar.update())
    return rec


def _truth_lines(rec: Path, name: str) -> list[dict]:
    return [json.loads(line) for line in (rec / "truth" / name).read_text().splitlines()]


def _track_both(rec: Path, desc: str, **kw) -> dict[str, TrackedRun]:
    rig = Recording.open(rec).rig
    return {f: track_run(rec, rig, f, desc=f"{desc} ({f})", **kw) for f in FUSIONS}


# ------------------------------------------------------------------ 1. reprojection


def reprojection(workdir: Path, anatomy: Anatomy, sizes: scenes.Sizes, seed: int) -> Section:
    """The cameras at each distance in turn, eq. 6 per camera and distance."""
    per_fusion: dict[str, list[TrackedRun]] = {f: [] for f in FUSIONS}
    truth: dict[tuple[int, str, int], np.ndarray] = {}
    for k, d in enumerate(sizes.distances_m):
        rec = render(
            workdir,
            scenes.reprojection_scene(anatomy, d),
            sizes.frames_per_distance,
            seed,
            sizes.image_scale,
        )
        for f, run in _track_both(rec, f"reprojection {1000 * d:.0f} mm").items():
            per_fusion[f].append(run)
        for line in _truth_lines(rec, "visibility.jsonl"):
            for cam, ct in line["cameras"].items():
                for tid, t in ct["tags"].items():
                    if "corners_px" in t:
                        key = (line["frame"] + k * FRAME_OFFSET, cam, int(tid))
                        truth[key] = np.asarray(t["corners_px"], float)
    runs = {f: concat(rs)[0] for f, rs in per_fusion.items()}
    section = reprojection_section(runs, truth)
    section.summary += (
        f" Simulated: the three cameras moved together to {len(sizes.distances_m)} distances "
        f"from {1000 * min(sizes.distances_m):.0f} to {1000 * max(sizes.distances_m):.0f} mm, "
        f"{sizes.frames_per_distance} frames each, the head swaying; every tag a camera "
        "detected (four 24 mm head tags, the 30 mm coil tag) is a tag view."
    )
    return section


# ------------------------------------------------------------------ 2. precision


def _true_tag_in_cameras(rec: Path, tag_id: int) -> dict[str, tuple[float, float]]:
    """Per camera: true distance (mm) and rotation magnitude (deg) of the tag, frame 0."""
    rig = load_rig(rec / "truth" / "rig.json")
    body, tag = rig.tag_index()[tag_id]
    T_world_body = np.array(_truth_lines(rec, "poses.jsonl")[0][f"T_world_{body}"])
    out = {}
    for cam in rig.cameras:
        T = inv_T(cam.T_world_cam) @ T_world_body @ tag.T_body_tag
        out[cam.name] = (
            1000.0 * float(np.linalg.norm(T[:3, 3])),
            metrics.rotation_magnitude_deg(T[:3, :3]),
        )
    return out


def precision(workdir: Path, anatomy: Anatomy, sizes: scenes.Sizes, seed: int) -> Section:
    """The coil still at 5 positions, ``precision_frames`` measurements each."""
    per_fusion: dict[str, list[TrackedRun]] = {f: [] for f in FUSIONS}
    truths = []
    for name, label in scenes.PRECISION_POSITIONS:
        rec = render(
            workdir,
            scenes.precision_scene(anatomy, name, label),
            sizes.precision_frames,
            seed,
            sizes.image_scale,
        )
        for f, run in _track_both(rec, f"precision {name}").items():
            per_fusion[f].append(run)
        truths.append(_true_tag_in_cameras(rec, scenes.COIL_TAG_ID))
    joined = {f: concat(rs) for f, rs in per_fusion.items()}
    runs = {f: j[0] for f, j in joined.items()}
    starts = joined["joint"][1] + [len(runs["joint"].frames)]
    positions = [
        StillPosition(name, list(range(starts[k], starts[k + 1])), truths[k], f"coil on {label}")
        for k, (name, label) in enumerate(scenes.PRECISION_POSITIONS)
    ]
    return precision_section(
        runs,
        positions,
        scenes.COIL_TAG_ID,
        summary=(
            f"The coil held still (head still too) at {len(positions)} positions "
            f"({', '.join(f'{n} on {lab}' for n, lab in scenes.PRECISION_POSITIONS)}), "
            f"{sizes.precision_frames} frames each: the camera-to-tag distance and rotation "
            "magnitude of the coil tag per camera that sees it, as each tag's own pose "
            "gives them (the paper's per-camera measurement) and as each fusion's coil "
            "pose does; the absolute error is that of the mean against the truth."
        ),
    )


# ------------------------------------------------------------------ 3. stimulation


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
    truth = {d["frame"]: np.array(d["T_head_coil"]) for d in _truth_lines(rec, "poses.jsonl")}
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


# ------------------------------------------------------------------ 4. acquisition


def acquisition(stim: StimulationResult, anatomy: Anatomy, sizes: scenes.Sizes) -> Section:
    """50 consecutive frame sets of the coil session, with the registered brain."""
    frames = stim.coil_frames[: sizes.acquisition_frames]
    rig = Recording.open(stim.coil_rec).rig
    staged = {
        f: staged_timing(
            stim.coil_rec, rig, f, frames, anatomy=anatomy, T_head_mri=stim.T_head_mri[f]
        )
        for f in FUSIONS
    }
    loops = {}
    for f, run in stim.runs.items():
        loop = TrackedRun(f, rig)
        loop.frame_ms = run.frame_ms[: len(frames)]
        loops[f] = loop
    return acquisition_section(
        loops,
        staged,
        summary=(
            f"{len(frames)} consecutive frame sets of three 1920x1080 cameras (the coil "
            "session of experiment 3, brain registered): each stage timed alone on one "
            "thread (decode the three JPEGs, detect the tags, per-tag pose with edge "
            "refinement, fuse the bodies, filter and cast the stimulation point), and the "
            "time per frame set of navapp track's own loop, which decodes ahead and spreads "
            "cameras over three threads. The paper's figure is its time per acquisition."
        ),
    )
