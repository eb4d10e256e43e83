"""``navapp qa REC --out DIR``: the paper's report on a clinic's own recording (no truth).

The daily check before a session: record a minute of the head and the coil (the coil
held still now and then), run this, read the verdict per camera. It measures what needs
no truth, with the same metrics as ``navapp bench paper``: the reprojection error per
camera against distance, the precision of the coil tag over the still periods it finds
itself, and the time per frame set. The stimulation-point error and every absolute
error need a known truth and are marked so. A camera whose residuals have grown since
its calibration (``rig.json``'s ``calibration.extrinsics.residual_px``) is named.
"""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from navapp.anatomy import Anatomy
from navapp.config import Rig
from navapp.evaluation import metrics
from navapp.evaluation.acquisition import acquisition_section
from navapp.evaluation.precision import StillPosition, precision_section
from navapp.evaluation.reprojection import reprojection_section
from navapp.evaluation.sections import needs_truth_section
from navapp.evaluation.tracked import TrackedRun, staged_timing, track_run
from navapp.offline import prepare_rig
from navapp.recording import Recording
from navapp.report.document import Report, machine, write_report

STILL_RADIUS_MM = 1.0  # a hand-held coil wanders a few tenths of a mm while "still"
STILL_ANGLE_DEG = 1.0
STILL_MIN_FRAMES = 20
MAX_STILL_PERIODS = 5  # the paper's 5 positions: the longest periods are kept
ACQUISITION_FRAMES = 50
FEW_VIEWS = 20  # fewer tag views than this say little about a camera
# Verdicts. With a calibration record: grown beyond both the factor and the floor. Without
# one: eq. 6 of the fused pose against fixed limits (navapp's simulated rigs: ~0.1 px).
GROWN_FACTOR = 2.0
GROWN_FLOOR_PX = 0.1
OK_PX = 0.5
CHECK_PX = 1.5


@dataclass(frozen=True)
class Verdict:
    camera: str
    verdict: str  # "ok", "check", "recalibrate", "no tags seen"
    why: str

    def to_json(self) -> dict:
        return {"camera": self.camera, "verdict": self.verdict, "why": self.why}


def calibrated_residuals(rig: Rig) -> dict[str, float]:
    """Per camera: the RMS corner residual recorded when its pose was calibrated."""
    rec = rig.extra.get("calibration", {})
    rec = rec.get("extrinsics", {}) if isinstance(rec, dict) else {}
    res = rec.get("residual_px", {}) if isinstance(rec, dict) else {}
    if not isinstance(res, dict):
        return {}
    return {k: float(v) for k, v in res.items() if isinstance(v, (int, float))}


def camera_verdicts(run: TrackedRun) -> list[Verdict]:
    """A plain verdict per camera from its fused-pose residuals (eq. 6, mean over corners).

    The record is an RMS, which is never below the mean: a mean that exceeds the record
    by ``GROWN_FACTOR`` has grown at least that much."""
    recorded = calibrated_residuals(run.rig)
    out = []
    for cam in run.rig.camera_names:
        views = [s.fused_px for s in run.samples if s.camera == cam and s.fused_px is not None]
        if not views:
            out.append(
                Verdict(
                    cam,
                    "no tags seen",
                    "no tag of a tracked body in its images: "
                    "is it covered, unplugged or pointed away?",
                )
            )
            continue
        now = float(np.median(views))
        cal = recorded.get(cam)
        few = f"; only {len(views)} tag views" if len(views) < FEW_VIEWS else ""
        if cal is not None:
            grown = now > max(GROWN_FACTOR * cal, cal + GROWN_FLOOR_PX)
            text = f"median residual {now:.3f} px against {cal:.3f} px RMS at calibration{few}"
            if grown:
                out.append(
                    Verdict(
                        cam,
                        "recalibrate",
                        "residuals grew since calibration: "
                        + text
                        + " (moved, refocused or knocked?)",
                    )
                )
            else:
                out.append(Verdict(cam, "check" if few else "ok", text))
            continue
        text = f"median residual {now:.3f} px (no calibration record in rig.json){few}"
        if now > CHECK_PX:
            out.append(Verdict(cam, "recalibrate", text + f": above {CHECK_PX:g} px"))
        elif now > OK_PX or few:
            out.append(
                Verdict(cam, "check", text + (f": above {OK_PX:g} px" if now > OK_PX else ""))
            )
        else:
            out.append(Verdict(cam, "ok", text))
    return out


def still_positions(run: TrackedRun, body: str) -> list[StillPosition]:
    """The longest still periods of ``body`` in the world, as the precision's positions."""
    n = len(run.frames)
    p = np.full((n, 3), np.nan)
    R = np.tile(np.eye(3), (n, 1, 1))
    for i, T in enumerate(run.T_world[body]):
        if T is not None:
            p[i], R[i] = T[:3, 3], T[:3, :3]
    periods = metrics.find_still_periods(
        p, R, radius_mm=STILL_RADIUS_MM, angle_deg=STILL_ANGLE_DEG, min_frames=STILL_MIN_FRAMES
    )
    periods = sorted(
        sorted(periods, key=lambda s: -s.frames)[:MAX_STILL_PERIODS], key=lambda s: s.start
    )
    return [
        StillPosition(
            f"S{k + 1}",
            list(range(s.start, s.stop)),
            None,
            f"frames {run.frames[s.start]}-{run.frames[s.stop - 1]} "
            f"({run.timestamps_s[s.start]:.1f}-{run.timestamps_s[s.stop - 1]:.1f} s)",
        )
        for k, s in enumerate(periods)
    ]


def _acquisition_frames(run: TrackedRun, body: str) -> list[int]:
    """50 consecutive frames from the first in which ``body`` is tracked."""
    first = next((i for i, T in enumerate(run.T_world[body]) if T is not None), 0)
    return run.frames[first : first + ACQUISITION_FRAMES]


def run_qa(
    rec_path: str | Path,
    out_dir: str | Path,
    *,
    fusion: str = "joint",
    detector: str = "apriltag",
    T_head_mri: np.ndarray | None = None,
    command: str = "",
) -> Report:
    """Track the recording, measure what needs no truth, write the report into ``out_dir``."""
    rec = Recording.open(rec_path)
    rig = prepare_rig(rec_path, detector)
    body = "coil" if "coil" in rig.bodies else next(iter(rig.bodies))
    tag_id = rig.bodies[body].tags[0].id
    run = track_run(rec_path, rig, fusion, detector=detector, desc="qa: track")
    runs = {fusion: run}
    positions = still_positions(run, body)
    anatomy = Anatomy.load_template() if "coil" in rig.bodies and "head" in rig.bodies else None
    frames = _acquisition_frames(run, body)
    staged = {
        fusion: staged_timing(
            rec_path, rig, fusion, frames, anatomy=anatomy, T_head_mri=T_head_mri, detector=detector
        )
    }
    loop = TrackedRun(fusion, rig)
    first = run.frames.index(frames[0]) if frames else 0
    loop.frame_ms = run.frame_ms[first : first + len(frames)]
    sections = [
        reprojection_section(runs),
        precision_section(
            runs,
            positions,
            tag_id,
            summary=(
                f"Still periods of the {body} found in the recording (its fused pose within "
                f"{STILL_RADIUS_MM:g} mm and {STILL_ANGLE_DEG:g} deg of the period's first "
                f"for at least {STILL_MIN_FRAMES} frames; the {MAX_STILL_PERIODS} longest): "
                f"the camera-to-tag distance and rotation magnitude of tag {tag_id} per "
                "camera, their mean and SD. "
                + (
                    ""
                    if positions
                    else "None found: hold the coil still for a second or two "
                    "now and then while recording."
                )
            ),
        ),
        needs_truth_section(
            "stimulation",
            "3. Stimulation-point error",
            "Needs ground truth: the true stimulation point of each target (a phantom with "
            "known targets, or a simulated recording: navapp bench paper).",
        ),
        acquisition_section(
            {fusion: loop},
            staged,
            summary=(
                f"{len(frames)} consecutive frame sets from the first with the {body} "
                "tracked: each stage timed alone on one thread, and the time per frame set "
                "of navapp track's own loop."
            ),
        ),
    ]
    verdicts = camera_verdicts(run)
    report = Report(
        title=f"navapp quality check: {Path(rec_path).name}",
        kind="navapp-qa/1",
        sections=sections,
        verdicts=[v.to_json() for v in verdicts],
        intro=(
            f"Recording {rec.path} ({len(rec.frames)} frame sets, cameras "
            f"{', '.join(rig.camera_names)}), tracked with --fusion {fusion}. No truth: the "
            "figures that need it are marked. The paper's published figures are shown "
            "beside navapp's for scale."
        ),
        meta={
            "command": command or "navapp qa",
            "recording": str(rec.path),
            "fusion": fusion,
            "machine": machine(),
            "load_average": [round(x, 1) for x in os.getloadavg()],
        },
    )
    write_report(report, out_dir)
    return report
