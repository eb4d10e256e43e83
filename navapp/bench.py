"""`navapp bench tracking`: accuracy, precision, coverage and speed on simulated recordings.

Figures are computed against ``REC/truth/`` (written by ``navapp simulate``) in
the head frame, which does not depend on the choice of world frame, so runs
without extrinsics (world = cam0) compare like for like.
"""

from __future__ import annotations

import json
import os
import platform
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from navapp.geometry import rotation_error_deg, transform_points

POINT_ALONG_COIL_Z_M = np.array([0.0, 0.0, 0.020])
# The coil is "in motion" while its true +20 mm point moves faster than this in the head,
# "still" while slower than STILL_BELOW_MM_S (free-running cameras matter only in motion).
MOVING_ABOVE_MM_S = 20.0
STILL_BELOW_MM_S = 2.0
# The cost of more cameras (issue 14): a preset and its twin with fewer cameras, the same
# scene and motion; the bench prints the time per frame set of each and the ratio.
CAMERA_TWINS = {"six": "paper"}


def point_speed_mm_s(truth: dict[int, dict]) -> dict[int, float]:
    """Per frame: speed of the true +20 mm point in the head frame (central differences of
    the truth at the frame sets' times; one-sided at the ends and at gaps)."""
    frames = sorted(truth)
    p = {
        f: transform_points(np.array(truth[f]["T_head_coil"]), POINT_ALONG_COIL_Z_M)
        for f in frames
        if "T_head_coil" in truth[f] and "timestamp_s" in truth[f]
    }
    out = {}
    for f in p:
        a = f - 1 if f - 1 in p else f
        b = f + 1 if f + 1 in p else f
        dt = truth[b]["timestamp_s"] - truth[a]["timestamp_s"]
        if dt > 0:
            out[f] = 1000.0 * float(np.linalg.norm(p[b] - p[a])) / dt
    return out


def load_truth(rec: Path) -> tuple[dict[int, dict], dict[int, dict]]:
    """Per frame: true poses, and per camera tag visibility."""
    poses = {}
    for line in (rec / "truth" / "poses.jsonl").read_text().splitlines():
        d = json.loads(line)
        poses[d["frame"]] = d
    vis = {}
    vpath = rec / "truth" / "visibility.jsonl"
    if vpath.exists():
        for line in vpath.read_text().splitlines():
            d = json.loads(line)
            vis[d["frame"]] = d
    return poses, vis


def body_visible(vis_frame: dict, tag_ids: set[int]) -> bool:
    """True if at least one of the body's tags is fully visible in at least one camera."""
    for cam in vis_frame["cameras"].values():
        if cam.get("blocked"):
            continue
        for tid, t in cam["tags"].items():
            if int(tid) in tag_ids and t["state"] == "full":
                return True
    return False


def occluded(vis_frame: dict) -> bool:
    """True if some camera had a hand before it or its lens covered in this frame."""
    return any(c.get("blocked") or c.get("hand") for c in vis_frame["cameras"].values())


@dataclass
class RunFigures:
    preset: str
    detector: str
    fusion: str
    frames: int
    trans_err_mm: list[float] = field(default_factory=list)
    rot_err_deg: list[float] = field(default_factory=list)
    p20_err_mm: list[float] = field(default_factory=list)
    p20_moving_err_mm: list[float] = field(default_factory=list)  # coil in motion
    p20_still_err_mm: list[float] = field(default_factory=list)  # coil still in the head
    coil_pos_head_mm: list[list[float]] = field(default_factory=list)
    # the output's own 1-sigma of the coil-in-head position, beside each translation error
    sigma_mm: list[float] = field(default_factory=list)
    coverage: dict[str, float] = field(default_factory=dict)
    # per frame with a coil pose: how many cameras it was fused from (bodies.coil.cameras),
    # and whether some camera had a hand before it or its lens covered (truth/visibility)
    coil_cameras: list[int] = field(default_factory=list)
    coil_frame_occluded: list[bool] = field(default_factory=list)
    frame_ms: list[float] = field(default_factory=list)
    frame_cpu_ms: list[float] = field(default_factory=list)  # the process's CPU, all threads
    cameras: int = 0
    extra: dict = field(default_factory=dict)

    @staticmethod
    def _stats(x: list[float]) -> tuple[float, float]:
        if not x:
            return float("nan"), float("nan")
        a = np.asarray(x)
        return float(np.median(a)), float(np.percentile(a, 95))

    def precision_mm(self) -> tuple[float, float]:
        """(largest per-axis std, 3D std = sqrt of the summed variances) of the coil position."""
        if len(self.coil_pos_head_mm) < 2:
            return float("nan"), float("nan")
        p = np.asarray(self.coil_pos_head_mm)
        sd = p.std(axis=0, ddof=1)
        return float(sd.max()), float(np.sqrt(np.sum(sd**2)))

    def overconfident(self) -> dict:
        """Poses whose error the output's own sigma does not cover: beyond 3 sigma, and the
        dangerous kind, more than 5 mm wrong while claiming under 1 mm (issue 14)."""
        err, sig = np.asarray(self.trans_err_mm), np.asarray(self.sigma_mm)
        if len(sig) != len(err):  # a pose written without its sigma
            return {"beyond_3_sigma": None, "over_5mm_at_sigma_under_1mm": None}
        return {
            "beyond_3_sigma": int(np.sum(err > 3 * sig)),
            "over_5mm_at_sigma_under_1mm": int(np.sum((err > 5) & (sig < 1))),
        }

    def coil_multi_camera_pct(self, unoccluded_only: bool = False) -> float:
        """Share of the coil's poses fused from two or more cameras (issue 14: one oblique
        view of one small tag otherwise decides the depth); ``unoccluded_only``: of the
        frames in which no camera had a hand before it or its lens covered, which tells the
        rig's and the coil's design apart from the scripted occlusions."""
        n = np.asarray(self.coil_cameras)
        if unoccluded_only:
            n = n[~np.asarray(self.coil_frame_occluded, bool)]
        return 100.0 * float(np.mean(n >= 2)) if len(n) else float("nan")

    def to_json(self) -> dict:
        t, r, p = (
            self._stats(self.trans_err_mm),
            self._stats(self.rot_err_deg),
            self._stats(self.p20_err_mm),
        )
        ms, cpu = self._stats(self.frame_ms), self._stats(self.frame_cpu_ms)
        moving, still = self._stats(self.p20_moving_err_mm), self._stats(self.p20_still_err_mm)
        return {
            "preset": self.preset,
            "detector": self.detector,
            "fusion": self.fusion,
            "frames": self.frames,
            "evaluated": len(self.p20_err_mm),
            "coil_in_head_translation_mm": {"median": t[0], "p95": t[1]},
            "coil_in_head_rotation_deg": {"median": r[0], "p95": r[1]},
            "point_20mm_along_coil_z_mm": {"median": p[0], "p95": p[1]},
            "point_20mm_moving_mm": {
                "median": moving[0],
                "p95": moving[1],
                "frames": len(self.p20_moving_err_mm),
            },
            "point_20mm_still_mm": {
                "median": still[0],
                "p95": still[1],
                "frames": len(self.p20_still_err_mm),
            },
            "precision_coil_position_mm": dict(
                zip(("max_axis_std", "std_3d"), self.precision_mm(), strict=True)
            ),
            "coverage_pct": self.coverage,
            "coil_fused_from_2_or_more_cameras_pct": {
                "all": self.coil_multi_camera_pct(),
                "unoccluded": self.coil_multi_camera_pct(unoccluded_only=True),
            },
            "overconfident": self.overconfident(),
            "cameras": self.cameras,
            "frame_set_ms": {"median": ms[0], "p95": ms[1]},
            "frame_set_cpu_ms": {"median": cpu[0], "p95": cpu[1]},
            **self.extra,
        }


def _med_p95_formatter(figures: dict):
    def f(key: str, digits: int = 3) -> str:
        return f"{figures[key]['median']:.{digits}f} / {figures[key]['p95']:.{digits}f}"

    return f


@dataclass
class BenchReport:
    runs: list[RunFigures]
    machine: str = field(
        default_factory=lambda: (
            f"{platform.machine()}, {platform.processor() or 'cpu'}, "
            f"{os.cpu_count()} cores, Python {platform.python_version()}"
        )
    )

    def table(self) -> str:
        head = (
            "| preset | detector | fusion | coil-in-head trans mm (med/p95) | rot deg (med/p95) "
            "| +20 mm point mm (med/p95) | precision mm (axis/3D) | coverage % (head/coil) "
            "| coil from >= 2 cameras % (all / unoccluded) "
            "| errors > 3 sigma (> 5 mm at sigma < 1 mm) | ms per frame set (med/p95) |"
        )
        rows = [head, "|" + "---|" * 11]
        for r in self.runs:
            j = r.to_json()
            f = _med_p95_formatter(j)
            prec = r.precision_mm()
            prec_s = f"{prec[0]:.4f} / {prec[1]:.4f}" if r.preset == "static" else "-"
            cov = " / ".join(f"{r.coverage.get(b, float('nan')):.1f}" for b in ("head", "coil"))
            o = j["overconfident"]
            multi = j["coil_fused_from_2_or_more_cameras_pct"]
            over = f"{o['beyond_3_sigma']} of {j['evaluated']} ({o['over_5mm_at_sigma_under_1mm']})"
            rows.append(
                f"| {r.preset} | {r.detector} | {r.fusion} | {f('coil_in_head_translation_mm')} "
                f"| {f('coil_in_head_rotation_deg')} | {f('point_20mm_along_coil_z_mm')} "
                f"| {prec_s} | {cov} | {multi['all']:.1f} / {multi['unoccluded']:.1f} | {over} "
                f"| {f('frame_set_ms', 1)} |"
            )
        cost = self.cost_table()
        tables = [self.motion_table(), *([cost] if cost else [])]
        return (
            "\n".join(rows) + "".join(f"\n\n{t}" for t in tables) + f"\n\nmachine: {self.machine}"
        )

    def cost_pairs(self) -> list[tuple[RunFigures, RunFigures]]:
        """(fewer cameras, more cameras) runs of ``CAMERA_TWINS``, same detector and fusion."""
        by_key = {(r.preset, r.detector, r.fusion): r for r in self.runs}
        pairs = []
        for r in self.runs:
            twin = by_key.get((CAMERA_TWINS.get(r.preset), r.detector, r.fusion))
            if twin is not None:
                pairs.append((twin, r))
        return pairs

    def cost_table(self) -> str:
        """Time per frame set with more cameras, wall and CPU, and the ratio of the medians
        (issue 14: at most 2.2x from 3 to 6 cameras with ROI tracking); '' without a pair."""
        pairs = self.cost_pairs()
        if not pairs:
            return ""
        rows = [
            "| presets | detector | fusion | cameras | ms per frame set (med/p95) "
            "| CPU ms per frame set (med/p95) | ratio of medians (wall / CPU) |",
            "|" + "---|" * 7,
        ]
        for few, many in pairs:
            a, b = few.to_json(), many.to_json()
            fa, fb = _med_p95_formatter(a), _med_p95_formatter(b)
            wall = b["frame_set_ms"]["median"] / a["frame_set_ms"]["median"]
            cpu = b["frame_set_cpu_ms"]["median"] / a["frame_set_cpu_ms"]["median"]
            rows.append(
                f"| {few.preset} -> {many.preset} | {many.detector} | {many.fusion} "
                f"| {few.cameras} -> {many.cameras} "
                f"| {fa('frame_set_ms', 1)} -> {fb('frame_set_ms', 1)} "
                f"| {fa('frame_set_cpu_ms', 1)} -> {fb('frame_set_cpu_ms', 1)} "
                f"| {wall:.2f}x / {cpu:.2f}x |"
            )
        return "\n".join(rows)

    def motion_table(self) -> str:
        """The +20 mm point while the coil moves and while it is still (free-running
        cameras are judged in motion against their synchronized twin)."""
        rows = [
            f"| preset | detector | fusion | +20 mm point in motion (> {MOVING_ABOVE_MM_S:g} mm/s) "
            f"mm (med/p95) | frames | still (< {STILL_BELOW_MM_S:g} mm/s) mm (med/p95) | frames |",
            "|" + "---|" * 7,
        ]
        for r in self.runs:
            j = r.to_json()
            f = _med_p95_formatter(j)
            mv, st = j["point_20mm_moving_mm"], j["point_20mm_still_mm"]
            rows.append(
                f"| {r.preset} | {r.detector} | {r.fusion} | {f('point_20mm_moving_mm')} "
                f"| {mv['frames']} | {f('point_20mm_still_mm')} | {st['frames']} |"
            )
        return "\n".join(rows)

    def to_json(self) -> dict:
        return {"machine": self.machine, "runs": [r.to_json() for r in self.runs]}


def evaluate(rec: Path, poses_jsonl: Path, figures: RunFigures, rig) -> None:
    truth, vis = load_truth(rec)
    speed = point_speed_mm_s(truth)
    tag_ids = {b: {t.id for t in spec.tags} for b, spec in rig.bodies.items()}
    visible = dict.fromkeys(rig.bodies, 0)
    tracked_when_visible = dict.fromkeys(rig.bodies, 0)
    for line in poses_jsonl.read_text().splitlines():
        est = json.loads(line)
        fr = est["frame"]
        tr = truth.get(fr)
        if tr is None:
            continue
        coil = (est.get("bodies") or {}).get("coil")
        if coil is not None:
            figures.coil_cameras.append(len(coil["cameras"]))
            figures.coil_frame_occluded.append(fr in vis and occluded(vis[fr]))
        if fr in vis:
            for b in rig.bodies:
                if body_visible(vis[fr], tag_ids[b]):
                    visible[b] += 1
                    tracked_when_visible[b] += est.get(f"T_world_{b}") is not None
        if est.get("T_head_coil") is None:
            continue
        T_est = np.array(est["T_head_coil"])
        T_true = np.array(tr["T_head_coil"])
        figures.trans_err_mm.append(1000 * float(np.linalg.norm(T_est[:3, 3] - T_true[:3, 3])))
        figures.rot_err_deg.append(rotation_error_deg(T_est[:3, :3], T_true[:3, :3]))
        p_est = transform_points(T_est, POINT_ALONG_COIL_Z_M)
        p_true = transform_points(T_true, POINT_ALONG_COIL_Z_M)
        err_mm = 1000 * float(np.linalg.norm(p_est - p_true))
        figures.p20_err_mm.append(err_mm)
        v = speed.get(fr)
        if v is not None and v > MOVING_ABOVE_MM_S:
            figures.p20_moving_err_mm.append(err_mm)
        elif v is not None and v < STILL_BELOW_MM_S:
            figures.p20_still_err_mm.append(err_mm)
        figures.coil_pos_head_mm.append((1000 * T_est[:3, 3]).tolist())
        sigma = est.get("T_head_coil_sigma")
        if sigma is not None:
            figures.sigma_mm.append(float(sigma["translation_mm"]))
    figures.coverage = {
        b: 100.0 * tracked_when_visible[b] / visible[b] if visible[b] else float("nan")
        for b in rig.bodies
    }


# (label, fusion, stillness filter): the default, the same without the filter, the paper's
VARIANTS = (("joint", "joint", True), ("joint-raw", "joint", False), ("paper", "paper", False))


def run_tracking_bench(
    workdir: Path,
    presets: list[str],
    frames: int,
    seed: int,
    detectors: list[str],
    variants: tuple[tuple[str, str, bool], ...] = VARIANTS,
) -> BenchReport:
    from navapp.offline import offline_pipeline, prepare_rig, track_to_file
    from navapp.progress import Bar
    from navapp.sim import simulate

    workdir.mkdir(parents=True, exist_ok=True)
    runs = []
    for preset in presets:
        rec = workdir / f"{preset}-s{seed}-f{frames}"
        if not (rec / "truth" / "poses.jsonl").exists():
            with Bar(frames, f"render {preset}") as bar:
                simulate(rec, preset, frames, seed, on_frame=lambda _f: bar.update())
        for detector in detectors:
            rig = prepare_rig(rec, detector)
            for label, fusion, still in variants:
                out = workdir / f"{rec.name}-{detector}-{label}.jsonl"
                pipeline = offline_pipeline(
                    rig, detector=detector, fusion=fusion, filter_still=still
                )
                summary = track_to_file(rec, out, pipeline, progress=False)
                fig = RunFigures(preset, detector, label, summary.frames, cameras=len(rig.cameras))
                fig.frame_ms = summary.per_frame_ms
                fig.frame_cpu_ms = summary.per_frame_cpu_ms
                evaluate(rec, out, fig, rig)
                runs.append(fig)
                print(
                    f"{preset:>12} {detector:>8} {label:>9}: +20mm point median "
                    f"{fig.to_json()['point_20mm_along_coil_z_mm']['median']:.3f} mm",
                    flush=True,
                )
    return BenchReport(runs)
