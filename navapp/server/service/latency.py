"""How late the app is: capture-to-stage latencies of the recent frames, how late its
event loop wakes, and how many frame sets it tracks a second (``/api/status`` reports
them; benchmarks read them)."""

from __future__ import annotations

import asyncio
import time
from collections import deque

import numpy as np


class LatencyLog:
    """Capture-to-stage latencies (ms) of the recent frames, for status and benchmarks."""

    def __init__(self, n: int = 2000) -> None:
        self.samples: dict[str, deque[float]] = {}
        self._n = n

    def add(self, stage: str, ms: float) -> None:
        self.samples.setdefault(stage, deque(maxlen=self._n)).append(ms)

    def summary(self) -> dict[str, dict[str, float]]:
        out = {}
        for k, v in self.samples.items():
            a = np.asarray(v)
            if len(a):
                out[k] = {
                    "n": len(a),
                    "median_ms": float(np.median(a)),
                    "p95_ms": float(np.percentile(a, 95)),
                }
        return out


class TrackingRate:
    """Frame sets tracked per second over the last ``window_s``: with the mailbox's drop
    count it tells a loaded machine (fewer tracked, more dropped) from a healthy one, which
    the running count of tracked frames alone hides."""

    def __init__(self, window_s: float = 2.0) -> None:
        self.window_s = window_s
        self._times: deque[float] = deque(maxlen=10_000)

    def tracked(self, t_s: float) -> None:
        """One frame set was tracked at ``t_s`` (session clock, seconds)."""
        self._times.append(t_s)
        while t_s - self._times[0] > self.window_s:
            self._times.popleft()

    def hz(self, now_s: float) -> float:
        """The rate over the window ending ``now_s``; 0 once tracking has stopped."""
        recent = [t for t in self._times if now_s - t <= self.window_s]
        if len(recent) < 2 or recent[-1] <= recent[0]:
            return 0.0
        return (len(recent) - 1) / (recent[-1] - recent[0])


class LoopLag:
    """How late the app's loop wakes a sleeper (ms), over the last minute: blocking work
    on the loop stalls tracking, the streams and every request, and shows here first.

    A wake-up ``L`` late stands for every tick missed meanwhile (``L``, ``L - every``, ...),
    so the figures weigh a stall by how long it lasted, as a client polling would see it."""

    def __init__(self, every_s: float = 0.1, window_s: float = 60.0) -> None:
        self.every_s = every_s
        self.window_s = window_s
        self.samples: deque[tuple[float, float]] = deque(maxlen=round(window_s / every_s))

    def woke(self, now_s: float, late_s: float) -> None:
        """A tick due ``late_s`` ago ran at ``now_s`` (monotonic seconds)."""
        late_s = max(0.0, late_s)
        missed = min(int(late_s / self.every_s), self.samples.maxlen or 0)
        for k in range(missed, -1, -1):
            self.samples.append((now_s, 1000.0 * (late_s - k * self.every_s)))

    async def run(self) -> None:
        while True:
            due = time.monotonic() + self.every_s
            await asyncio.sleep(self.every_s)
            now = time.monotonic()
            self.woke(now, now - due)

    def summary(self, now_s: float | None = None) -> dict:
        now_s = time.monotonic() if now_s is None else now_s
        ms = [m for t, m in self.samples if now_s - t <= self.window_s]
        if not ms:
            return {"median": None, "p95": None, "max": None, "n": 0}
        a = np.asarray(ms)
        return {
            "median": round(float(np.median(a)), 2),
            "p95": round(float(np.percentile(a, 95)), 2),
            "max": round(float(a.max()), 2),
            "n": len(a),
        }
