"""Webcams through ``cv2.VideoCapture``: one capture thread per camera, timestamped at
capture, matched into frame sets, reconnected with backoff when they stall or vanish.

Why threads: ``VideoCapture.read`` blocks until the next frame, so each camera gets its own
thread that keeps only its newest frame (a latest-value slot); the frame-set builder takes
every camera's newest frame within ``match_tolerance_s`` of the newest one, so a stalled
camera drops out of the set (reported) while tracking continues on the others.
"""

from __future__ import annotations

import asyncio
import threading
import time
from collections.abc import AsyncIterator
from dataclasses import dataclass
from pathlib import Path

import cv2

from navapp.clock import now_s
from navapp.config import Rig
from navapp.frames import CameraFrame, FrameSet

STALL_AFTER_S = 1.0
BACKOFF_S = (0.5, 1.0, 2.0, 5.0, 10.0)


@dataclass(frozen=True)
class WebcamSpec:
    """One webcam of a site: the rig camera it is, and how to open it."""

    name: str
    device: int | str  # index or path (/dev/video2) or URL
    width: int
    height: int
    fps: float = 30.0
    fourcc: str | None = "MJPG"


class Webcam:
    """A capture thread with reconnect; ``latest`` is its newest frame (or None)."""

    def __init__(self, spec: WebcamSpec) -> None:
        self.spec = spec
        self.latest: CameraFrame | None = None
        self.error: str | None = "not opened yet"
        self.reconnects = 0
        self.frames = 0
        self._attempt = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True, name=f"cam-{spec.name}")

    def start(self) -> None:
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()

    def join(self, timeout_s: float) -> None:
        if self._thread.is_alive():
            self._thread.join(timeout_s)

    def _open(self) -> cv2.VideoCapture | None:
        s = self.spec
        cap = cv2.VideoCapture(s.device)
        if not cap.isOpened():
            self.error = f"cannot open device {s.device!r}"
            return None
        if s.fourcc:
            cap.set(cv2.CAP_PROP_FOURCC, cv2.VideoWriter_fourcc(*s.fourcc))
        cap.set(cv2.CAP_PROP_FRAME_WIDTH, s.width)
        cap.set(cv2.CAP_PROP_FRAME_HEIGHT, s.height)
        cap.set(cv2.CAP_PROP_FPS, s.fps)
        cap.set(cv2.CAP_PROP_BUFFERSIZE, 1)
        return cap

    def _backoff(self) -> None:
        """Wait before the next attempt: longer after every attempt that gave no frame."""
        self._stop.wait(BACKOFF_S[min(self._attempt, len(BACKOFF_S) - 1)])
        self._attempt += 1
        self.reconnects += 1

    def _run(self) -> None:
        # A file plays at the spec's rate, as a webcam would deliver it (tests, replays).
        paced = isinstance(self.spec.device, str) and Path(self.spec.device).is_file()
        period = 1.0 / self.spec.fps
        while not self._stop.is_set():
            cap = self._open()
            if cap is None:
                self._backoff()
                continue
            next_t = time.monotonic()
            try:
                while not self._stop.is_set():
                    if paced:
                        self._stop.wait(max(0.0, next_t - time.monotonic()))
                        next_t = max(next_t + period, time.monotonic() - period)
                    ok, img = cap.read()
                    t = now_s()
                    if not ok or img is None:
                        self.error = "read failed: camera stalled or unplugged"
                        break
                    h, w = img.shape[:2]
                    if (w, h) != (self.spec.width, self.spec.height):
                        self.error = (
                            f"delivers {w}x{h}, configured {self.spec.width}x{self.spec.height}"
                        )
                        self.latest = None
                        break
                    self.error = None
                    self._attempt = 0  # only a delivered frame ends the backoff
                    self.frames += 1
                    self.latest = CameraFrame(self.spec.name, t, image_bgr=img)
            finally:
                cap.release()
            self._backoff()


class WebcamSource:
    """Frame sets from several webcams, at the rate of the fastest camera."""

    kind = "webcams"

    def __init__(self, rig: Rig, specs: list[WebcamSpec], match_tolerance_s: float = 0.02):
        for s in specs:
            rig.camera(s.name)
        self.rig = rig
        self.cams = {s.name: Webcam(s) for s in specs}
        self.tolerance = match_tolerance_s
        self._started = False

    def status(self) -> dict[str, dict]:
        out = {}
        for name, c in self.cams.items():
            stale = c.latest is None or now_s() - c.latest.timestamp_s > STALL_AFTER_S
            out[name] = {
                "kind": "webcam",
                "device": c.spec.device,
                "connected": not stale,
                "error": c.error if c.error else ("stalled: no new frames" if stale else None),
                "reconnects": c.reconnects,
            }
        return out

    async def frames(self) -> AsyncIterator[FrameSet]:
        """Frame sets matched by capture time.

        A set is released once every camera that is delivering has a frame newer than
        the previous set's, or when one is late by more than ``match_tolerance_s`` past
        the newest frame (a stalled camera never holds the others back). A set takes
        each camera's newest frame within a frame period plus the tolerance of the
        newest one; older ones are reported as missing, not fused with a stale pose.
        """
        if not self._started:
            for c in self.cams.values():
                c.start()
            self._started = True
        index = 0
        used: dict[str, float] = {}
        period = 1.0 / max(c.spec.fps for c in self.cams.values())
        while True:
            await asyncio.sleep(min(period / 4, self.tolerance / 2))
            latest = {n: c.latest for n, c in self.cams.items() if c.latest is not None}
            fresh = {n: f for n, f in latest.items() if f.timestamp_s > used.get(n, -1.0)}
            if not fresh:
                continue
            t_max = max(f.timestamp_s for f in fresh.values())
            # Wait only for cameras that delivered lately (within 3 of their periods).
            live = {
                n for n, f in latest.items() if t_max - f.timestamp_s <= 3.0 / self.cams[n].spec.fps
            }
            waiting = live - set(fresh)
            if waiting and now_s() - t_max <= self.tolerance:
                continue
            frames = {}
            for name, c in self.cams.items():
                f = fresh.get(name)
                if f is not None and t_max - f.timestamp_s <= self.tolerance + period:
                    frames[name] = f
                    used[name] = f.timestamp_s
                else:
                    frames[name] = CameraFrame(name, t_max, error=c.error or "no frame in time")
            ts = min(f.timestamp_s for f in frames.values() if f.ok)
            yield FrameSet(index, ts, frames)
            index += 1

    def close(self) -> None:
        for c in self.cams.values():
            c.stop()
        for c in self.cams.values():
            c.join(1.0)
