"""End to end against ground truth: render -> register (pointer) -> track -> stimulation point.

    python benchmarks/bench_e2e.py [--workdir DIR] [--coil-frames 300] [--image-scale 1]

Renders the ``registration`` preset (template scalp as the head, placed by a known
``T_head_mri_true`` with a 3 % scale; a stylus pivoted in a divot, touching nasion, LPA
and RPA, sweeping the upper head; then the coil over four targets), runs the two
commands of the chain exactly as a user would::

    navapp register REC --out registration.json
    navapp track REC --out poses.jsonl --registration registration.json

and prints the stimulation-point error against truth (the point cast with the true
``T_head_mri`` and the true ``T_head_coil`` on the template anatomy, in frames where the
coil is tracked), split into what tracking and what registration contribute; the
template registration's FRE, ICP RMS and error over the cortex; the pivot's tip error;
and the time each stage took. A workdir that already holds the recording is reused.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from navapp.anatomy import Anatomy
from navapp.cli import main
from navapp.geometry import transform_points
from navapp.sim import SimScene, simulate
from navapp.targeting import stimulation_point


def pct(x: np.ndarray) -> str:
    return f"median {np.median(x):.3f}  p95 {np.percentile(x, 95):.3f}  max {np.max(x):.3f}"


def run(workdir: Path, coil_frames: int, seed: int, image_scale: float) -> None:
    rec = workdir / "rec"
    t0 = time.perf_counter()
    if not (rec / "session.json").exists():
        with SimScene("registration", seed) as sc:
            n = sc.digitization_frames + coil_frames
        simulate(rec, "registration", n, seed, image_scale=image_scale)
        print(f"rendered {n} frames in {time.perf_counter() - t0:.0f} s")
    else:
        print(f"reusing the recording in {rec}")
    scene = json.loads((rec / "truth" / "scene.json").read_text())
    n_frames = scene["frames"]
    truth_reg = json.loads((rec / "truth" / "registration.json").read_text())
    T_true = np.array(truth_reg["T_head_mri_true"])
    tip_true = np.array(json.loads((rec / "truth" / "pointer.json").read_text())["tip_pointer"])
    steps = json.loads((rec / "session.json").read_text())["steps"]
    coil = next(s for s in steps if s["kind"] == "coil")
    print(
        f"recording: {n_frames} frames, {scene['params']['cameras'][0]['width']} px wide; "
        + ", ".join(f"{s['name']} {s['frames'][0]}-{s['frames'][1]}" for s in steps)
    )

    reg_path = workdir / "registration.json"
    t1 = time.perf_counter()
    assert main(["register", str(rec), "--out", str(reg_path)]) == 0
    t_register = time.perf_counter() - t1
    reg = json.loads(reg_path.read_text())
    T_est = np.array(reg["T_head_mri"])

    poses_path = workdir / "poses.jsonl"
    t2 = time.perf_counter()
    assert (
        main(
            [
                "track",
                str(rec),
                "--out",
                str(poses_path),
                "--quiet",
                "--registration",
                str(reg_path),
            ]
        )
        == 0
    )
    t_track = time.perf_counter() - t2

    anatomy = Anatomy.load_template()
    truth = {}
    for line in (rec / "truth" / "poses.jsonl").read_text().splitlines():
        d = json.loads(line)
        truth[d["frame"]] = np.array(d["T_head_coil"])
    err, err_track, err_reg = [], [], []
    n_coil = 0
    for line in poses_path.read_text().splitlines():
        d = json.loads(line)
        f = d["frame"]
        if not coil["frames"][0] <= f <= coil["frames"][1]:
            continue
        n_coil += 1
        if d["stim_point_head"] is None:
            continue
        T_hc = np.array(d["T_head_coil"])
        p_true = stimulation_point(anatomy, truth[f], T_true).point_head
        p_est = np.array(d["stim_point_head"])
        err.append(np.linalg.norm(p_est - p_true))
        err_track.append(
            np.linalg.norm(stimulation_point(anatomy, T_hc, T_true).point_head - p_true)
        )
        err_reg.append(
            np.linalg.norm(stimulation_point(anatomy, truth[f], T_est).point_head - p_true)
        )
    err, err_track, err_reg = (np.array(e) * 1000 for e in (err, err_track, err_reg))

    v = anatomy.cortex.vertices
    cortex = np.linalg.norm(transform_points(T_est, v) - transform_points(T_true, v), axis=1) * 1e3
    touched = truth_reg["touched_head"]
    fid_dig = {
        k: np.linalg.norm(np.array(reg["fiducials_head"][k]) - np.array(touched[k])) * 1e3
        for k in touched
    }
    print()
    print(f"stimulation point error (mm), {len(err)} of {n_coil} coil frames tracked:")
    print(f"  chain (tracked coil, registered brain)   {pct(err)}")
    print(f"  tracking alone (true registration)       {pct(err_track)}")
    print(f"  registration alone (true coil pose)      {pct(err_reg)}")
    print(
        f"  frames over 1.5 mm: {int(np.sum(err > 1.5))} (the axis grazing a fold: a tenth of a "
        "mm slides the first hit along it or onto another gyrus)"
    )
    print("registration (template to head, scaling " + reg["scaling"] + "):")
    print("  FRE (mm)             " + ", ".join(f"{k} {x:.2f}" for k, x in reg["fre_mm"].items()))
    print(
        f"  ICP RMS              {reg['icp_rms_mm']:.3f} mm over {reg['n_scalp_points']} "
        f"points, {reg['icp_outliers']} outliers"
    )
    print(
        f"  scale                {np.round(reg['scale'], 4).tolist()} (true {truth_reg['scale']})"
    )
    print(f"  error over the cortex mean {cortex.mean():.3f}  max {cortex.max():.3f} mm")
    print(
        "  digitized fiducials vs touched (mm) "
        + ", ".join(f"{k} {x:.2f}" for k, x in fid_dig.items())
    )
    tip_err = np.linalg.norm(np.array(reg["tip_pointer"]) - tip_true) * 1000
    print(
        f"pivot: tip error {tip_err:.3f} mm, RMS {reg['pivot_rms_mm']:.3f} mm over "
        f"{reg['pivot_frames']} frames"
    )
    print("timing:")
    print(f"  navapp register   {t_register:.1f} s (tracks the digitization frames)")
    print(f"  navapp track      {t_track:.1f} s, {1000 * t_track / n_frames:.0f} ms a frame")
    ok = np.median(err) <= 0.5 and np.percentile(err, 95) <= 1.5
    print(f"acceptance (median <= 0.5 mm, p95 <= 1.5 mm): {'met' if ok else 'NOT met'}")


def cli() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--workdir", default="/tmp/navapp-bench-e2e")
    ap.add_argument("--coil-frames", type=int, default=300)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--image-scale", type=float, default=1.0)
    a = ap.parse_args()
    wd = Path(a.workdir)
    wd.mkdir(parents=True, exist_ok=True)
    run(wd, a.coil_frames, a.seed, a.image_scale)


if __name__ == "__main__":
    cli()
