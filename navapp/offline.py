"""Track a recording folder: prefetching decode, per-camera detection in threads, JSON lines out.

Throughput comes from overlap: while frame k is being detected and fused, the
JPEGs of the next frames are already being decoded in the worker threads.
"""

from __future__ import annotations

import json
import sys
import time
from collections import deque
from collections.abc import Callable, Iterator
from concurrent.futures import Future
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from navapp import atomicio
from navapp.config import Rig
from navapp.geometry import as_list
from navapp.navigation import Navigator, frame_json
from navapp.recording import FrameError, FrameInfo, Recording, decode_gray
from navapp.tracking.tracker import FrameResult, Tracker
from navapp.workers import shared_pool

PREFETCH_FRAMES = 3


@dataclass
class TrackSummary:
    frames: int = 0
    frames_with: dict[str, int] = field(default_factory=dict)
    skipped_images: int = 0
    warnings: list[str] = field(default_factory=list)
    wall_s: float = 0.0
    per_frame_ms: list[float] = field(default_factory=list)

    def lines(self) -> list[str]:
        out = [f"frames: {self.frames}"]
        for body, n in self.frames_with.items():
            pct = 100.0 * n / max(self.frames, 1)
            out.append(f"  {body}: tracked in {n} frames ({pct:.1f} %)")
        if self.per_frame_ms:
            ms = np.array(self.per_frame_ms)
            out.append(
                f"time per frame set: median {np.median(ms):.1f} ms, p95 "
                f"{np.percentile(ms, 95):.1f} ms; throughput {self.frames / self.wall_s:.1f} fps"
            )
        if self.skipped_images:
            out.append(f"unusable images skipped: {self.skipped_images}")
        return out


def _decode(rec: Recording, info: FrameInfo, cam: str) -> tuple[np.ndarray | None, str | None]:
    try:
        path, data = rec.read_bytes(info.index, cam)
        return decode_gray(data, str(path), rec.rig.camera(cam)), None
    except FrameError as e:
        return None, str(e)


def iter_track(
    rec: Recording,
    rig: Rig | None = None,
    detector: str = "apriltag",
    fusion: str = "joint",
    use_roi: bool = True,
    workers: int = 3,
    on_warning: Callable[[str], None] | None = None,
) -> Iterator[FrameResult]:
    """Yield one FrameResult per listed frame, in order; unusable images are warned and skipped.

    Work runs on the process-wide pool (``navapp.workers``): the detectors live in
    its threads.
    """
    rig = rig or rec.rig
    cams = rig.camera_names
    pool = shared_pool(workers)
    tracker = Tracker(rig, detector=detector, fusion=fusion, use_roi=use_roi, executor=pool)
    pending: deque[tuple[FrameInfo, list[Future]]] = deque()
    frames = iter(rec.frames)

    def submit_next() -> None:
        info = next(frames, None)
        if info is not None:
            pending.append((info, [pool.submit(_decode, rec, info, c) for c in cams]))

    for _ in range(PREFETCH_FRAMES):
        submit_next()
    while pending:
        info, futs = pending.popleft()
        submit_next()
        decoded = [f.result() for f in futs]
        images = {c: d[0] for c, d in zip(cams, decoded, strict=True)}
        errors = {c: d[1] for c, d in zip(cams, decoded, strict=True) if d[1]}
        if on_warning:
            for msg in errors.values():
                on_warning(msg)
        yield tracker.process(images, info.index, info.timestamp_s, errors)


def prepare_rig(rec_path: str | Path, detector: str = "apriltag") -> Rig:
    """The recording's rig, with camera poses estimated from the tags when rig.json has none."""
    rec = Recording.open(rec_path)
    if rec.rig.has_extrinsics:
        return rec.rig
    from navapp.calibration.extrinsics import estimate_extrinsics

    print("rig.json has no camera poses: estimating them from the tags...", file=sys.stderr)
    res = estimate_extrinsics(rec, rec.rig, detector=detector)
    for line in res.summary_lines():
        print(line, file=sys.stderr)
    for w in res.warnings:
        print(f"warning: {w}", file=sys.stderr)
    return res.rig


def result_to_json(r: FrameResult) -> dict:
    """One line of poses.jsonl (docs/design.md), with uncertainty and provenance."""
    out: dict = {"frame": r.frame, "timestamp_s": r.timestamp_s}
    for name, pose in r.bodies.items():
        out[f"T_world_{name}"] = None if pose is None else as_list(pose.T_world_body)
    out["T_head_coil"] = as_list(r.T_head_coil)
    if r.cov_head_coil is not None:
        c = r.cov_head_coil
        out["T_head_coil_sigma"] = {
            "translation_mm": float(1000 * np.sqrt(max(np.trace(c[3:, 3:]), 0.0))),
            "rotation_deg": float(np.degrees(np.sqrt(max(np.trace(c[:3, :3]), 0.0)))),
        }
    else:
        out["T_head_coil_sigma"] = None
    out["bodies"] = {
        name: None
        if p is None
        else {
            "sigma_translation_mm": p.sigma_translation_mm,
            "sigma_rotation_deg": p.sigma_rotation_deg,
            "residual_px": p.residual_px,
            "cameras": list(p.cameras),
            "tags": list(p.tags),
            "rejected": [{"camera": c, "tag": t, "reason": why} for c, t, why in p.rejected],
            "method": p.method,
        }
        for name, p in r.bodies.items()
    }
    out["cameras"] = {
        name: {
            "tags": [d.tag_id for d in c.detections],
            "search": c.search,
            "error": c.error,
            "detect_ms": round(c.detect_ms, 2),
        }
        for name, c in r.cameras.items()
    }
    return out


def track_to_file(
    rec_path: str | Path,
    out_path: str | Path,
    detector: str = "apriltag",
    fusion: str = "joint",
    use_roi: bool = True,
    progress: bool = True,
    rig: Rig | None = None,
    navigator: Navigator | None = None,
) -> TrackSummary:
    """Track a recording into a JSON-lines file; returns the summary."""
    rec = Recording.open(rec_path)
    summary = TrackSummary(frames_with={b: 0 for b in (rig or rec.rig).bodies})
    summary.warnings.extend(rec.warnings)
    for w in rec.warnings:
        print(f"warning: {w}", file=sys.stderr)

    def warn(msg: str) -> None:
        summary.skipped_images += 1
        summary.warnings.append(msg)
        print(f"\rwarning: {msg}", file=sys.stderr)

    n = len(rec.frames)
    t_start = time.perf_counter()
    t_prev = t_start
    with atomicio.atomic_open(out_path) as f:  # under its name only when complete
        for i, r in enumerate(iter_track(rec, rig, detector, fusion, use_roi, on_warning=warn)):
            line = result_to_json(r)
            if navigator is not None:
                line.update(frame_json(r, navigator.update(r)))
            f.write(json.dumps(line) + "\n")
            now = time.perf_counter()
            summary.per_frame_ms.append(1000 * (now - t_prev))
            t_prev = now
            summary.frames += 1
            for b, p in r.bodies.items():
                summary.frames_with[b] += p is not None
            if progress and sys.stderr.isatty():
                done = (i + 1) / n
                bar = "#" * int(30 * done)
                print(f"\r[{bar:<30}] {i + 1}/{n} frames", end="", file=sys.stderr, flush=True)
    summary.wall_s = time.perf_counter() - t_start
    if progress and sys.stderr.isatty():
        print(file=sys.stderr)
    return summary
