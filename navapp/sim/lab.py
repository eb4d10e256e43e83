"""A simulated stimulator and EMG amplifier, as real LSL outlets (``navapp demo --lab-sim``).

The stimulator fires every 2-4 s: it logs the pulse through the app (``fire``, which
returns the logged ``StimulationEvent``) and sends an LSL marker at the pulse's time. The
amplifier streams one EMG channel at 2 kHz: noise (4 uV RMS and a little 50 Hz hum), the
stimulus artefact at each pulse and an MEP whose amplitude falls off as a Gaussian with
the distance of the pulse's stimulation point from a hidden hotspot on the cortex, scales
with the intensity on a sigmoid recruitment curve and varies from pulse to pulse
(log-normal), as real MEPs do. Now and then the muscle is not at rest before a pulse (a
burst of activity), which the MEP analysis must reject. The app reads the EMG through
the very inlet it uses for a real amplifier (``navapp/lab/emg.py``), so the motor map
fills in as it would in the lab.

The noise is 4 uV RMS, not more: the background rule rejects 50 uV peak-to-peak in
100 ms, which white noise of 10 uV RMS exceeds on most pulses (its peak-to-peak over 200
samples is about 5.5 RMS); a resting, well-prepared EMG is quieter than that.

The amplifier sends its samples ``lag_s`` behind real time (as an amplifier's buffer
does), so the pulse's time is known before the samples around it are sent.
"""

from __future__ import annotations

import math
import queue
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, NamedTuple

import numpy as np

from navapp.clock import SESSION_CLOCK, SessionClock
from navapp.targeting import StimulationEvent


@dataclass(frozen=True)
class LabSimSpec:
    """The simulated lab's streams and physiology (uV, ms, m, % MSO)."""

    emg_name: str = "navapp-sim-emg"
    stimulator_name: str = "navapp-sim-stimulator"
    rate_hz: float = 2000.0
    noise_uv: float = 4.0
    hum_uv: float = 1.5
    interval_s: tuple[float, float] = (2.0, 4.0)
    peak_uv: float = 1800.0  # at the hotspot, at full recruitment
    sigma_m: float = 0.012  # Gaussian fall-off with the distance from the hotspot
    i50_pct_mso: float = 52.0  # half recruitment
    slope_pct_mso: float = 4.0
    variability: float = 0.35  # log-normal sigma of trial-to-trial variation
    latency_ms: float = 21.0
    latency_jitter_ms: float = 0.8
    duration_ms: float = 12.0
    artefact_uv: float = 3000.0
    active_share: float = 0.1  # pulses with a muscle not at rest before them
    lag_s: float = 0.2
    chunk_s: float = 0.02


class SimPulse(NamedTuple):
    """A pulse as the amplifier draws it: LSL time, MEP amplitude (uV) and latency (ms), and
    whether the muscle was active before it."""

    t_lsl: float
    mep_uv: float
    latency_ms: float
    active: bool


class LabSim:
    """The stimulator and the amplifier, each on its own thread, until ``close``."""

    def __init__(
        self,
        fire: Callable[[], StimulationEvent | None],
        hotspot_head: np.ndarray,
        intensity: Callable[[], float | None],
        *,
        clock: SessionClock = SESSION_CLOCK,
        seed: int = 0,
        spec: LabSimSpec = LabSimSpec(),
    ) -> None:
        self.fire = fire
        self.hotspot_head = np.asarray(hotspot_head, float)
        self.intensity = intensity
        self.clock = clock
        self.spec = spec
        self.rng = np.random.default_rng(seed)
        self.pulses: list[SimPulse] = []  # what was drawn, for tests and the curious
        self._queue: queue.Queue[SimPulse] = queue.Queue()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._emg: Any = None
        self._markers: Any = None

    def start(self) -> LabSim:
        import pylsl

        s = self.spec
        info = pylsl.StreamInfo(s.emg_name, "EMG", 1, s.rate_hz, "float32", s.emg_name)
        ch = info.desc().append_child("channels").append_child("channel")
        ch.append_child_value("label", "FDI")
        ch.append_child_value("unit", "microvolts")
        ch.append_child_value("type", "EMG")
        self._emg = pylsl.StreamOutlet(info, chunk_size=int(s.rate_hz * s.chunk_s))
        mk = pylsl.StreamInfo(
            s.stimulator_name, "Markers", 1, pylsl.IRREGULAR_RATE, "string", s.stimulator_name
        )
        self._markers = pylsl.StreamOutlet(mk)
        for target, name in ((self._stimulate, "stimulator"), (self._amplify, "amplifier")):
            t = threading.Thread(target=target, name=f"navapp-sim-{name}", daemon=True)
            t.start()
            self._threads.append(t)
        return self

    def close(self) -> None:
        """Stop both threads and destroy the outlets now (each holds listening ports; the
        app that closes the sim may live on in a reference cycle until a collection)."""
        self._stop.set()
        for t in self._threads:
            t.join(timeout=3.0)
        self._emg = self._markers = None

    def mep_uv(self, ev: StimulationEvent | None, intensity_pct_mso: float | None) -> float:
        """The MEP this pulse evokes: 0 without a stimulation point."""
        s = self.spec
        if ev is None or ev.stim is None:
            return 0.0
        d = float(np.linalg.norm(np.asarray(ev.stim.point_head) - self.hotspot_head))
        pct = 60.0 if intensity_pct_mso is None else intensity_pct_mso
        recruit = 1.0 / (1.0 + math.exp(-(pct - s.i50_pct_mso) / s.slope_pct_mso))
        vary = float(self.rng.lognormal(0.0, s.variability))
        return s.peak_uv * math.exp(-0.5 * (d / s.sigma_m) ** 2) * recruit * vary

    # ---- the threads ------------------------------------------------------------------
    def _stimulate(self) -> None:
        import pylsl

        s = self.spec
        markers = self._markers
        while not self._stop.wait(float(self.rng.uniform(*s.interval_s))):
            try:
                ev = self.fire()
            except Exception:  # the app is stopping or busy: this pulse is not fired
                continue
            if ev is None:
                continue
            t_lsl = ev.time_s + (pylsl.local_clock() - self.clock.now_s())
            jitter = float(self.rng.normal(0.0, s.latency_jitter_ms))
            pulse = SimPulse(
                t_lsl,
                self.mep_uv(ev, self.intensity()),
                s.latency_ms + jitter,
                bool(self.rng.random() < s.active_share),
            )
            self.pulses.append(pulse)
            self._queue.put(pulse)
            markers.push_sample(["pulse"], t_lsl)

    def _amplify(self) -> None:
        import pylsl

        s = self.spec
        outlet = self._emg
        pending: list[SimPulse] = []
        next_t = pylsl.local_clock() - s.lag_s
        while not self._stop.wait(s.chunk_s):
            while not self._queue.empty():
                pending.append(self._queue.get_nowait())
            until = pylsl.local_clock() - s.lag_s
            n = int((until - next_t) * s.rate_hz)
            if n <= 0:
                continue
            t = next_t + np.arange(n) / s.rate_hz
            x = self.rng.normal(0.0, s.noise_uv, n) + s.hum_uv * np.sin(2 * np.pi * 50.0 * t)
            for p in pending:
                x += self._draw(p, t)
            pending = [p for p in pending if p.t_lsl + 0.2 > t[-1]]
            outlet.push_chunk(x.astype(np.float32)[:, None], t.tolist())
            next_t += n / s.rate_hz

    def _draw(self, p: SimPulse, t: np.ndarray) -> np.ndarray:
        """The artefact, the MEP and any activity before pulse ``p`` at times ``t``."""
        s = self.spec
        out = np.zeros_like(t)
        a = (t - p.t_lsl) * 1e3
        art = (a >= 0.0) & (a <= 3.0)
        out[art] += s.artefact_uv * np.exp(-a[art] / 0.5) * np.cos(2 * np.pi * a[art])
        u = a - p.latency_ms
        on = (u >= 0.0) & (u <= s.duration_ms)
        shape = np.sin(2 * np.pi * u[on] / s.duration_ms) * np.sin(np.pi * u[on] / s.duration_ms)
        out[on] += p.mep_uv / 2 / 0.7698 * shape  # 0.7698: the shape's half peak-to-peak
        if p.active:
            burst = (a >= -90.0) & (a <= -20.0)
            out[burst] += 60.0 * np.sin(2 * np.pi * 0.09 * a[burst]) * np.sin(0.7 * a[burst])
        return out
