"""Experiments 1, 2 and 4 of the paper on simulated rigs: render, track both ways, measure.

Each renders its own recordings (``scenes.py``) into the work folder (kept ones are
reused; experiment 4 times the coil session of experiment 3, ``stimulation.py``), tracks
them as ``navapp track`` does with ``--fusion joint`` and ``--fusion paper``, and measures
them with the paper's metric against the simulator's truth (``truth/``, which no tracker
reads).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from navapp.anatomy import Anatomy
from navapp.config import load_rig
from navapp.evaluation import metrics
from navapp.evaluation.acquisition import acquisition_section
from navapp.evaluation.precision import StillPosition, precision_section
from navapp.evaluation.reprojection import reprojection_section
from navapp.evaluation.tracked import FRAME_OFFSET, TrackedRun, concat, staged_timing
from navapp.geometry import inv_T
from navapp.paperbench import scenes
from navapp.paperbench.recordings import FUSIONS, render, track_both, truth_lines
from navapp.paperbench.stimulation import StimulationResult
from navapp.recording import Recording
from navapp.report.document import Section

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
        for f, run in track_both(rec, f"reprojection {1000 * d:.0f} mm").items():
            per_fusion[f].append(run)
        for line in truth_lines(rec, "visibility.jsonl"):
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
    T_world_body = np.array(truth_lines(rec, "poses.jsonl")[0][f"T_world_{body}"])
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
        for f, run in track_both(rec, f"precision {name}").items():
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
