"""Speed and accuracy of the anatomy core: stimulation-point query, registration, pivot.

    python benchmarks/bench_anatomy.py [--repeats 5000]

Prints median and p95 times, and the accuracy figures of seeded synthetic runs (same
simulation as tests/test_registration.py: 1 mm fiducial noise, 0.5 mm scalp-point noise,
10 % outliers lifted or pressed 5 to 30 mm).
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable

import numpy as np
import trimesh

from navapp.anatomy import TEMPLATE_DIR, Anatomy, SurfaceIndex, refine_icp, register_fiducials
from navapp.calibration.pivot import pivot_calibration
from navapp.geometry import make_T, so3_exp, transform_points
from navapp.targeting import (
    OnTargetMonitor,
    coil_pose_for_target,
    guidance_errors,
    stimulation_point,
    stimulation_uncertainty,
    target_from_label,
)

FIDS = ("nasion", "lpa", "rpa")


def timeit(fn: Callable[[int], object], n: int) -> np.ndarray:
    for i in range(min(50, n)):
        fn(i)
    out = np.empty(n)
    for i in range(n):
        t0 = time.perf_counter()
        fn(i)
        out[i] = time.perf_counter() - t0
    return out


def report(name: str, seconds: np.ndarray, unit: str = "us") -> None:
    k = 1e6 if unit == "us" else 1e3
    print(
        f"  {name:<44s} median {np.median(seconds) * k:8.1f} {unit}   "
        f"p95 {np.percentile(seconds, 95) * k:8.1f} {unit}   (n={len(seconds)})"
    )


def jittered_poses(anatomy: Anatomy, n: int, seed: int) -> list[np.ndarray]:
    """Coil poses scattered over the 10-10 positions with a few mm / degrees of jitter."""
    rng = np.random.default_rng(seed)
    labels = ["F3", "C3", "C4", "Cz", "FC3", "P4", "Fp1", "O2", "F4", "CP3", "T7", "AF4"]
    bases = [coil_pose_for_target(target_from_label(anatomy, k), gap_m=0.004) for k in labels]
    poses = []
    for i in range(n):
        d = np.concatenate(
            [rng.normal(scale=np.radians(5), size=3), rng.normal(scale=0.003, size=3)]
        )
        poses.append(bases[i % len(bases)] @ make_T(so3_exp(d[:3]), d[3:]))
    return poses


def bench_assets() -> None:
    print("assets/brain")
    for name in ("lh.pial.ply", "rh.pial.ply", "scalp.ply", "landmarks.json"):
        p = TEMPLATE_DIR / name
        line = f"  {name:<16s} {p.stat().st_size / 1e6:5.2f} MB"
        if p.suffix == ".ply":
            m = trimesh.load(p, process=False)
            line += f"  {len(m.vertices)} vertices, {len(m.faces)} faces"
        print(line)
    report("Anatomy.load_template()", timeit(lambda i: Anatomy.load_template(), 5), "ms")


def bench_query(anatomy: Anatomy, repeats: int) -> None:
    print(
        f"stimulation point (ray backend: {anatomy.ray_backend}, "
        f"{len(anatomy.cortex.faces)} cortex faces)"
    )
    poses = jittered_poses(anatomy, repeats, 1)
    hits = sum(stimulation_point(anatomy, T).hit for T in poses[:500])
    report(
        "stimulation_point, T_head_mri=None",
        timeit(lambda i: stimulation_point(anatomy, poses[i]), repeats),
    )
    eye = np.eye(4)
    report(
        "stimulation_point, T_head_mri=eye(4)",
        timeit(lambda i: stimulation_point(anatomy, poses[i], eye), repeats),
    )
    T_hm = make_T(so3_exp([0.1, 0.2, 0.3]) * 1.05, [0.01, 0.02, 0.03])
    moved = [T_hm @ T for T in poses]
    for T in moved:
        T[:3, :3] /= 1.05
    report(
        "stimulation_point, scaled T_head_mri",
        timeit(lambda i: stimulation_point(anatomy, moved[i], T_hm), repeats),
    )
    away = [T @ make_T(so3_exp([np.pi, 0, 0]), np.zeros(3)) for T in poses]
    report(
        "stimulation_point, axis misses (fallback)",
        timeit(lambda i: stimulation_point(anatomy, away[i]), repeats // 5),
    )
    print(f"  ({hits} of 500 jittered poses hit the cortex along the axis)")
    target = target_from_label(anatomy, "C3")
    stims = [stimulation_point(anatomy, T) for T in poses[:1000]]
    cov = np.diag([np.radians(0.3) ** 2] * 3 + [0.3e-3**2] * 3)
    report(
        "stimulation_uncertainty",
        timeit(lambda i: stimulation_uncertainty(stims[i % 1000], poses[i % 1000], cov), repeats),
    )
    monitor = OnTargetMonitor()
    report(
        "guidance_errors + OnTargetMonitor.update",
        timeit(
            lambda i: monitor.update(
                guidance_errors(target, poses[i % 1000], stims[i % 1000]), i / 30
            ),
            repeats,
        ),
    )
    slow = Anatomy(anatomy.surfaces, anatomy.scalp.copy(), use_embree=False)
    report(
        "stimulation_point, numpy fallback backend",
        timeit(lambda i: stimulation_point(slow, poses[i]), 30),
        "ms",
    )


def bench_registration(anatomy: Anatomy, seeds: int) -> None:
    print(f"registration ({seeds} seeded runs each)")
    pts_all, _ = trimesh.sample.sample_surface(anatomy.scalp, 30000, seed=11)
    pts_all = pts_all[pts_all[:, 2] > -0.045]
    fm = np.array([anatomy.fiducials_mri[k] for k in FIDS])
    v = anatomy.cortex.vertices
    index = SurfaceIndex(anatomy.scalp, use_embree=False)
    for n in (100, 300):
        fre, rms, err_fid, err_mean, err_max, t_fid, t_icp, outl = ([] for _ in range(8))
        for seed in range(seeds):
            rng = np.random.default_rng(seed)
            T_true = make_T(so3_exp(rng.normal(scale=0.6, size=3)), rng.normal(scale=0.2, size=3))
            fh = transform_points(T_true, fm) + rng.normal(scale=1e-3, size=(3, 3))
            head = transform_points(T_true, pts_all[rng.choice(len(pts_all), n, replace=False)])
            head += rng.normal(scale=0.5e-3, size=head.shape)
            k = n // 10
            out = rng.choice(n, k, replace=False)
            dirs = rng.normal(size=(k, 3))
            head[out] += (
                dirs
                / np.linalg.norm(dirs, axis=1, keepdims=True)
                * rng.uniform(0.005, 0.03, size=(k, 1))
            )
            t0 = time.perf_counter()
            reg = register_fiducials(fm, fh)
            t1 = time.perf_counter()
            icp = refine_icp(index, head, reg, landmarks=(fm, fh))
            t2 = time.perf_counter()
            t_fid.append(t1 - t0)
            t_icp.append(t2 - t1)
            fre.append(reg.fre_mm)
            rms.append(icp.rms_mm)
            outl.append(np.count_nonzero(~icp.inliers[out]) / k)
            e0 = (
                np.linalg.norm(
                    transform_points(reg.T_head_mri, v) - transform_points(T_true, v), axis=1
                )
                * 1e3
            )
            e = (
                np.linalg.norm(
                    transform_points(icp.T_head_mri, v) - transform_points(T_true, v), axis=1
                )
                * 1e3
            )
            err_fid.append(e0.mean())
            err_mean.append(e.mean())
            err_max.append(e.max())
        fre = np.array(fre)
        print(
            f"  {n} scalp points: FRE per point (nasion, lpa, rpa) mean "
            f"{np.round(fre.mean(axis=0), 2)} mm; ICP inlier RMS {np.mean(rms):.2f} mm; "
            f"outliers flagged {np.mean(outl) * 100:.0f} %"
        )
        print(
            f"    cortex error: fiducials only {np.mean(err_fid):.2f} mm mean; after ICP "
            f"{np.mean(err_mean):.2f} mm mean, {np.median(err_max):.2f} mm median of max, "
            f"{np.max(err_max):.2f} mm worst max"
        )
        report(f"register_fiducials ({n})", np.array(t_fid), "ms")
        report(f"refine_icp, {n} points", np.array(t_icp), "ms")


def bench_pivot(seeds: int) -> None:
    print(f"pivot calibration (60 poses, 20 deg cone, 0.2 mm + 0.1 deg noise; {seeds} runs)")
    tip = np.array([0.004, -0.012, 0.135])
    pivot = np.array([0.10, -0.05, 0.60])
    errs, rms, times = [], [], []
    for seed in range(seeds):
        rng = np.random.default_rng(seed)
        poses = []
        for _ in range(60):
            tilt = rng.normal(size=2) * np.radians(20)
            R = so3_exp([np.pi, 0, 0]) @ so3_exp([tilt[0], tilt[1], rng.uniform(-np.pi, np.pi)])
            R = R @ so3_exp(rng.normal(scale=np.radians(0.1), size=3))
            poses.append(make_T(R, pivot - R @ tip + rng.normal(scale=0.2e-3, size=3)))
        t0 = time.perf_counter()
        res = pivot_calibration(poses)
        times.append(time.perf_counter() - t0)
        errs.append(np.linalg.norm(res.tip_pointer - tip) * 1e3)
        rms.append(res.rms_mm)
    print(
        f"  tip error median {np.median(errs):.3f} mm, max {np.max(errs):.3f} mm; "
        f"calibration RMS {np.mean(rms):.3f} mm"
    )
    report("pivot_calibration", np.array(times), "ms")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=5000)
    ap.add_argument("--seeds", type=int, default=10)
    args = ap.parse_args()
    bench_assets()
    anatomy = Anatomy.load_template()
    bench_query(anatomy, args.repeats)
    bench_registration(anatomy, args.seeds)
    bench_pivot(args.seeds)


if __name__ == "__main__":
    main()
