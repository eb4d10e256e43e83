"""The recordings of the experiments: rendered once into the work folder, tracked both ways."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

from navapp.evaluation.tracked import TrackedRun, track_run
from navapp.progress import Bar
from navapp.recording import Recording
from navapp.sim import SimParams, simulate

FUSIONS = ("joint", "paper")


def render(workdir: Path, params: SimParams, frames: int, seed: int, scale: float) -> Path:
    """The recording of ``params`` (kept from an earlier run when complete)."""
    rec = workdir / f"{params.name}-s{seed}-f{frames}-x{scale:g}"
    if not (rec / "truth" / "scene.json").exists():
        if rec.exists():  # an interrupted render: start it again
            shutil.rmtree(rec)
        with Bar(frames, f"render {params.name}") as bar:
            simulate(rec, params, frames, seed, image_scale=scale, on_frame=lambda _f: bar.update())
    return rec


def truth_lines(rec: Path, name: str) -> list[dict]:
    return [json.loads(line) for line in (rec / "truth" / name).read_text().splitlines()]


def track_both(rec: Path, desc: str, **kw) -> dict[str, TrackedRun]:
    rig = Recording.open(rec).rig
    return {f: track_run(rec, rig, f, desc=f"{desc} ({f})", **kw) for f in FUSIONS}
