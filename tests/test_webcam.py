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
    sets: list[tuple[float, FrameSet, dict]] = []

    def plug_in() -> None:
        time.sleep(0.3)
        os.link(d / "cam1-ready.avi", late)

    async def collect(seconds: float) -> None:
        t0 = time.monotonic()
        async for fs in src.frames():
            sets.append((time.monotonic() - t0, fs, src.status()))
            if time.monotonic() - t0 > seconds:
                break

    threading.Thread(target=plug_in, daemon=True).start()
    try:
        asyncio.run(collect(2.7))
    finally:
        src.close()

    first_status = sets[0][2]
    assert "cannot open" in first_status["cam1"]["error"]
    assert all("delivers" in s["cam2"]["error"] for _, _, s in sets[10:])
    assert all(not fs.frames["cam2"].ok for _, fs, _ in sets)
    # cam0 delivers all along: about one frame set per cam0 frame.
    assert sum(fs.frames["cam0"].ok for _, fs, _ in sets) >= 0.8 * FPS * 2.7
    cam1 = [(t, fs.frames["cam1"]) for t, fs, _ in sets]
    ok = np.array([f.ok for _, f in cam1])
    runs = np.flatnonzero(np.diff(ok.astype(int)))  # where cam1 comes and goes
    assert not ok[0] and len(runs) >= 3, "cam1 should appear, stall and come back"
    stalled = [f for _, f in cam1[runs[1] + 1 : runs[2] + 1]]
    assert all("read failed" in (f.error or "") or "no frame" in (f.error or "") for f in stalled)
    assert sets[-1][2]["cam1"]["reconnects"] >= 2
    # Timestamps: every set's frames lie within a period plus the tolerance of each other,
    # and no frame is used twice.
    last: dict[str, float] = {}
    for _, fs, _ in sets:
        ts = [f.timestamp_s for f in fs.frames.values() if f.ok]
        assert max(ts) - min(ts) <= 1 / FPS + TOLERANCE_S + 1e-6
        assert fs.timestamp_s == min(ts)
        for name, f in fs.frames.items():
            if f.ok:
                assert f.timestamp_s > last.get(name, -1.0)
                last[name] = f.timestamp_s
                assert f.image_bgr.shape == (cam0.height, cam0.width, 3)
