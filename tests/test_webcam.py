"""Webcams through cv2.VideoCapture, on MJPG video files made from simulated frames:
a camera that cannot be opened, one that stalls (its file ends), one in the wrong mode;
the others keep delivering, and the failing ones recover with backoff."""

from __future__ import annotations

import asyncio
import os
import threading
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from navapp.cameras.webcam import WebcamSource, WebcamSpec
from navapp.frames import FrameSet
from navapp.sim import SimScene

FPS = 30.0
TOLERANCE_S = 0.02


def write_avi(path: Path, frames: list[np.ndarray], fps: float = FPS) -> None:
    h, w = frames[0].shape[:2]
    out = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), fps, (w, h))
    assert out.isOpened()
    for f in frames:
        out.write(f)
    out.release()


@pytest.fixture(scope="module")
def clips(tmp_path_factory):
    """Two cameras' simulated views; frames carry their number in the top-left corner."""
    scene = SimScene("paper", 1, image_scale=0.25)
    images = [scene.render(f) for f in (0, 1)]
    scene.close()
    d = tmp_path_factory.mktemp("webcams")

    def clip(cam: str, n: int) -> list[np.ndarray]:
        out = []
        for i in range(n):
            img = images[i % 2][cam].copy()
            img[:8, :8] = i % 256
            out.append(img)
        return out

    write_avi(d / "cam0.avi", clip("cam0", 100))
    write_avi(d / "cam1-ready.avi", clip("cam1", 15))  # 0.5 s, then the "camera" stalls
    return scene.rig, d


def test_webcams_degrade_and_recover(clips) -> None:
    rig, d = clips
    late = d / "cam1.avi"  # appears only after the source started: "plugged in later"
    cam0 = rig.camera("cam0")
    specs = [
        WebcamSpec("cam0", str(d / "cam0.avi"), cam0.width, cam0.height, FPS),
        WebcamSpec("cam1", str(late), cam0.width, cam0.height, FPS),
        WebcamSpec("cam2", str(d / "cam0.avi"), 640, 480, FPS),  # the wrong mode
    ]
    src = WebcamSource(rig, specs, match_tolerance_s=TOLERANCE_S)
    sets: list[tuple[FrameSet, dict]] = []
    cam1 = src.cams["cam1"]

    def plug_in() -> None:  # once cam1 has failed to open: no race with its first attempt
        while "cannot open" not in (cam1.error or ""):
            time.sleep(0.01)
        os.link(d / "cam1-ready.avi", late)

    def came_back() -> bool:  # cam1 appeared, stalled (its clip ended) and was reopened
        ok = [fs.frames["cam1"].ok for fs, _ in sets]
        return cam1.reconnects >= 2 and len(np.flatnonzero(np.diff(np.array(ok, int)))) >= 3

    async def collect(most_sets: int) -> None:
        async for fs in src.frames():
            sets.append((fs, src.status()))
            if came_back() or len(sets) >= most_sets:
                break

    threading.Thread(target=plug_in, daemon=True).start()
    try:
        asyncio.run(collect(3000))  # ends on cam1's return (~2 s), not on the clock
    finally:
        src.close()

    statuses = [s for _, s in sets]
    cam1_first = next(i for i, (fs, _) in enumerate(sets) if fs.frames["cam1"].ok)
    assert any("cannot open" in (s["cam1"]["error"] or "") for s in statuses[:cam1_first])
    mode = [i for i, s in enumerate(statuses) if "delivers" in (s["cam2"]["error"] or "")]
    assert mode and all("delivers" in s["cam2"]["error"] for s in statuses[mode[0] :])
    assert all(not fs.frames["cam2"].ok for fs, _ in sets)
    # cam0 delivers all along: it is in nearly every frame set.
    assert sum(fs.frames["cam0"].ok for fs, _ in sets) >= 0.8 * len(sets)
    ok = np.array([fs.frames["cam1"].ok for fs, _ in sets])
    runs = np.flatnonzero(np.diff(ok.astype(int)))  # where cam1 comes and goes
    assert came_back() and not ok[0], "cam1 should appear, stall and come back"
    stalled = [fs.frames["cam1"] for fs, _ in sets[runs[1] + 1 : runs[2] + 1]]
    assert all("read failed" in (f.error or "") or "no frame" in (f.error or "") for f in stalled)
    # Timestamps: every set's frames lie within a period plus the tolerance of each other,
    # and no frame is used twice.
    last: dict[str, float] = {}
    for fs, _ in sets:
        ts = [f.timestamp_s for f in fs.frames.values() if f.ok]
        assert max(ts) - min(ts) <= 1 / FPS + TOLERANCE_S + 1e-6
        assert fs.timestamp_s == min(ts)
        for name, f in fs.frames.items():
            if f.ok:
                assert f.timestamp_s > last.get(name, -1.0)
                last[name] = f.timestamp_s
                assert f.image_bgr.shape == (cam0.height, cam0.width, 3)
