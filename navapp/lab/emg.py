"""The EMG inlet: an amplifier's LSL stream, and the MEP of every pulse from it.

``EmgInlet`` finds the stream (by name, else by type), keeps the last few seconds of one
channel in microvolts on the session clock, and reconnects when the stream comes back;
it reads on its own thread, so tracking never waits for it. ``PulseMeps`` listens to the
app: for every pulse logged (any source: button, trigger, simulator) it waits, on the
loop, until the EMG has passed the end of the MEP window, measures the MEP
(``navapp.motor.measure_mep``) and records it (``NavApp.record_mep``: journalled, then
shown). Without a connected stream a pulse simply has no MEP.

Clocks: the inlet asks LSL to correct the stream's timestamps to this machine's
``local_clock`` (``proc_clocksync``); that is the system's monotonic clock, as is the
session clock's, so one offset read together maps one onto the other.
"""

from __future__ import annotations

import asyncio
import threading
from dataclasses import dataclass
from typing import Any

import numpy as np

from navapp.clock import SESSION_CLOCK, SessionClock
from navapp.lab.lsl_in import lsl_to_session_s
from navapp.motor import DEFAULT_MEP, MepSettings, measure_mep
from navapp.targeting import StimulationEvent

# The unit a channel's metadata names -> microvolts per unit; no unit: microvolts.
UNIT_UV = {"uv": 1.0, "µv": 1.0, "microvolts": 1.0, "mv": 1e3, "millivolts": 1e3, "v": 1e6,
           "volts": 1e6}  # fmt: skip
MAX_WAIT_S = 2.0  # after the window's end: EMG later than this is not waited for


@dataclass(frozen=True)
class EmgSpec:
    """Which stream and channel: ``name`` (or, when ``by_type``, the stream type)."""

    name: str
    channel: int = 0
    by_type: bool = False
    buffer_s: float = 5.0


class EmgInlet:
    """One EMG channel of an LSL stream, the last ``buffer_s`` seconds on the session clock."""

    def __init__(self, spec: EmgSpec, clock: SessionClock = SESSION_CLOCK) -> None:
        self.spec = spec
        self.clock = clock
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._x = np.zeros(0)
        self._t = np.zeros(0)
        self.rate_hz: float | None = None
        self.scale_uv = 1.0
        self.connected = False
        self.samples = 0
        self.problem: str | None = None
        self.stream: dict | None = None
        self._thread = threading.Thread(target=self._run, name="navapp-emg", daemon=True)

    def start(self) -> EmgInlet:
        self._thread.start()
        return self

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=3.0)

    def status(self) -> dict:
        with self._lock:
            latest = float(self._t[-1]) if self._t.size else None
        return {
            "stream": self.spec.name,
            "channel": self.spec.channel,
            "connected": self.connected,
            "rate_hz": self.rate_hz,
            "samples": self.samples,
            "latest_s": latest,
            "problem": self.problem,
            "info": self.stream,
        }

    def latest_s(self) -> float | None:
        """Session time of the newest sample received, None before the first."""
        with self._lock:
            return float(self._t[-1]) if self._t.size else None

    def trace(self, t0_s: float, t1_s: float) -> tuple[np.ndarray, np.ndarray]:
        """Samples (uV) and their session times in [t0_s, t1_s], copied."""
        with self._lock:
            keep = (self._t >= t0_s) & (self._t <= t1_s)
            return self._x[keep].copy(), self._t[keep].copy()

    def add(self, samples_uv: np.ndarray, times_s: np.ndarray) -> None:
        """Append samples (uV, session s), dropping those older than the buffer."""
        with self._lock:
            x = np.concatenate([self._x, samples_uv])
            t = np.concatenate([self._t, times_s])
            keep = t >= t[-1] - self.spec.buffer_s
            self._x, self._t = x[keep], t[keep]
            self.samples += len(samples_uv)

    # ---- the reading thread -----------------------------------------------------------
    def _run(self) -> None:
        import pylsl

        while not self._stop.is_set():
            prop = "type" if self.spec.by_type else "name"
            found = pylsl.resolve_byprop(prop, self.spec.name, 1, 1.0)
            if not found:
                self.problem = f"no LSL stream with {prop} {self.spec.name!r} found yet"
                continue
            info = found[0]
            if self.spec.channel >= info.channel_count():
                self.problem = (
                    f"--emg-channel {self.spec.channel}: the stream {info.name()!r} has "
                    f"{info.channel_count()} channels (0..{info.channel_count() - 1})"
                )
                self._stop.wait(2.0)
                continue
            try:
                self._read(pylsl, info)
            except Exception as e:  # a stream that fails is looked for again
                self.connected = False
                self.problem = f"EMG stream {self.spec.name!r}: {e!r}"
                self._stop.wait(1.0)

    def _read(self, pylsl: Any, info: Any) -> None:
        inlet = pylsl.StreamInlet(
            info, max_buflen=10, processing_flags=pylsl.proc_clocksync, as_numpy=True
        )
        inlet.open_stream(timeout=5.0)
        full = inlet.info(timeout=5.0)
        self.scale_uv = _channel_scale(full, self.spec.channel)
        nominal = full.nominal_srate()
        self.rate_hz = nominal if nominal > 0 else None
        self.stream = {
            "name": full.name(),
            "type": full.type(),
            "channels": full.channel_count(),
            "nominal_srate": nominal,
            "source_id": full.source_id(),
        }
        self.connected, self.problem = True, None
        try:
            while not self._stop.is_set():
                x, ts = inlet.pull_chunk(timeout=0.1, max_samples=4096)
                if not len(ts):
                    continue
                data = np.asarray(x, float).reshape(len(ts), -1)
                t = lsl_to_session_s(np.asarray(ts, float), self.clock)
                self.add(data[:, self.spec.channel] * self.scale_uv, t)
                if self.rate_hz is None and self._t.size > 10:
                    self.rate_hz = float(1.0 / np.median(np.diff(self._t[-200:])))
        finally:
            self.connected = False
            inlet.close_stream()


def _channel_scale(info: Any, channel: int) -> float:
    """Microvolts per unit of ``channel`` from the stream's channel metadata."""
    ch = info.desc().child("channels").child("channel")
    for _ in range(channel):
        ch = ch.next_sibling()
    unit = ch.child_value("unit").strip().lower() if not ch.empty() else ""
    return UNIT_UV.get(unit, 1.0)


class PulseMeps:
    """Measures and records the MEP of every pulse the app logs, from ``inlet``."""

    def __init__(self, app: Any, inlet: EmgInlet, settings: MepSettings = DEFAULT_MEP) -> None:
        self.app = app
        self.inlet = inlet
        self.settings = settings
        self.measured = 0
        self.pending: set[asyncio.Task] = set()
        app.pulse_listeners.append(self._on_pulse)  # restored pulses are not measured

    def _on_pulse(self, index: int, ev: StimulationEvent) -> None:
        task = asyncio.get_running_loop().create_task(self._measure(index, ev.time_s))
        self.pending.add(task)
        task.add_done_callback(self._done)

    def _done(self, task: asyncio.Task) -> None:
        self.pending.discard(task)
        if not task.cancelled() and task.exception() is not None:
            self.app.errors.append(f"emg: {task.exception()!r}")

    async def _measure(self, index: int, pulse_s: float) -> None:
        s = self.settings
        until = pulse_s + s.needs_after_s
        give_up = self.inlet.clock.now_s() + s.needs_after_s + MAX_WAIT_S
        while (self.inlet.latest_s() or -np.inf) < until:
            if self.inlet.clock.now_s() > give_up:
                break
            await asyncio.sleep(0.02)
        if not self.inlet.samples or self.inlet.rate_hz is None:
            return  # no EMG at all: the pulse has no MEP
        x, t = self.inlet.trace(pulse_s + s.baseline_ms[0] / 1e3 - 0.01, until + 0.01)
        mep = measure_mep(x, t, pulse_s, self.inlet.rate_hz, s)
        self.app.record_mep(index, mep)
        self.measured += 1
