"""Track a recording folder through the navigation pipeline: ``poses.jsonl`` out.

Every frame goes through ``NavigationPipeline.step``, as live frames do. Throughput comes
from overlap: while frame k is being detected and fused, the images of the next frames
are already being decoded (by the one decoder, ``navapp.frames.decode_gray``) in the
worker threads.
"""

from __future__ import annotations

import sys
import time
from collections import deque
from collections.abc import Callable, Iterator
from concurrent.futures import Future
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from navapp import atomicio
from navapp.anatomy import Anatomy
from navapp.config import CameraModel, Rig
from navapp.frames import DecodedFrames, FrameError, FrameSet, decode_gray
from navapp.pipeline import NavigationPipeline, NavState
from navapp.poses_jsonl import pose_line
from navapp.progress import progress as bar
from navapp.recording import FrameInfo, Recording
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
    # the process's CPU time per frame set (every thread): the work done, which other jobs
    # on a shared machine do not inflate as they do the wall time
    per_frame_cpu_ms: list[float] = field(default_factory=list)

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


def _decode(rec: Recording, info: FrameInfo, camera: CameraModel) -> np.ndarray:
    """One camera's image of one frame, through the one decoder (``navapp.frames``)."""
    path, data = rec.read_bytes(info.index, camera.name)
    return decode_gray(data, str(path), camera)


def _decoded(futures: dict[str, Future]) -> DecodedFrames:
    images: dict[str, np.ndarray | None] = {}
    errors: dict[str, str] = {}
    for cam, fut in futures.items():
        try:
            images[cam] = fut.result()
        except FrameError as e:
            images[cam] = None
            errors[cam] = str(e)
    return DecodedFrames(images, errors)


def offline_pipeline(
    rig: Rig,
    anatomy: Anatomy | None = None,
    T_head_mri: np.ndarray | None = None,
    *,
    detector: str = "apriltag",
    fusion: str = "joint",
    use_roi: bool = True,
    filter_still: bool = True,
    workers: int = 3,
) -> NavigationPipeline:
    """The navigation pipeline on the process-wide pool (``navapp.workers``): the
    detectors live in its threads."""
    return NavigationPipeline(
        rig,
        anatomy,
        T_head_mri,
        detector=detector,
        fusion=fusion,
        use_roi=use_roi,
        filter_still=filter_still,
        executor=shared_pool(workers),
    )


def iter_track(
    rec: Recording,
    pipeline: NavigationPipeline,
    on_warning: Callable[[str], None] | None = None,
    workers: int = 3,
) -> Iterator[NavState]:
    """Yield ``pipeline.step`` of every listed frame, in order; unusable images are warned
    and skipped (that camera only). Images are decoded ``PREFETCH_FRAMES`` ahead."""
    cams = pipeline.rig.cameras
    pool = shared_pool(workers)
    pending: deque[tuple[FrameInfo, dict[str, Future]]] = deque()
    frames = iter(rec.frames)

    def submit_next() -> None:
        info = next(frames, None)
        if info is not None:
            pending.append((info, {c.name: pool.submit(_decode, rec, info, c) for c in cams}))

    for _ in range(PREFETCH_FRAMES):
        submit_next()
    while pending:
        info, futs = pending.popleft()
        submit_next()
        decoded = _decoded(futs)
        if on_warning:
            for msg in decoded.errors.values():
                on_warning(msg)
        fs = FrameSet(info.index, info.timestamp_s, {}, camera_times_s=info.camera_times_s)
        yield pipeline.step(fs, decoded=decoded)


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


def track_to_file(
    rec_path: str | Path,
    out_path: str | Path,
    pipeline: NavigationPipeline | None = None,
    progress: bool = True,
) -> TrackSummary:
    """Track a recording into ``poses.jsonl``; returns the summary. ``pipeline``: the
    recording's rig, no anatomy, by default."""
    rec = Recording.open(rec_path)
    pipeline = pipeline or offline_pipeline(rec.rig)
    summary = TrackSummary(frames_with={b: 0 for b in pipeline.rig.bodies})
    summary.warnings.extend(rec.warnings)
    for w in rec.warnings:
        print(f"warning: {w}", file=sys.stderr)

    def warn(msg: str) -> None:
        summary.skipped_images += 1
        summary.warnings.append(msg)
        print(f"\rwarning: {msg}", file=sys.stderr)

    n = len(rec.frames)
    t_start = time.perf_counter()
    t_prev, cpu_prev = t_start, time.process_time()
    states = iter_track(rec, pipeline, on_warning=warn)
    with atomicio.atomic_open(out_path) as f:  # under its name only when complete
        for st in bar(states, n, "track", enabled=progress):
            f.write(pose_line(st))
            now, cpu = time.perf_counter(), time.process_time()
            summary.per_frame_ms.append(1000 * (now - t_prev))
            summary.per_frame_cpu_ms.append(1000 * (cpu - cpu_prev))
            t_prev, cpu_prev = now, cpu
            summary.frames += 1
            for b, p in st.result.bodies.items():
                summary.frames_with[b] += p is not None
    summary.wall_s = time.perf_counter() - t_start
    return summary
