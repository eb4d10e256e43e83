"""Motor evoked potentials and the motor map: what the EMG says about each pulse.

Pure: arrays in, frozen dataclasses out; no device, no clock. The EMG inlet
(``navapp/lab/emg.py``) cuts the trace around a pulse and calls ``measure_mep``; the app
journals the result; the scene and the guide draw ``motor_map`` and ``motor_threshold``.

Units: EMG samples in microvolts (uV), times in seconds on the session clock in the
arrays, milliseconds relative to the pulse in settings and results, points in metres.

Conventions (docs/design.md, *EMG and motor mapping*):
- the MEP is the peak-to-peak amplitude in a window after the pulse (default 15-50 ms,
  as MEPAnalysis), its latency the onset: the first sample of the window whose deviation
  from the baseline mean exceeds ``onset_sd`` baseline SDs (and ``onset_fraction`` of the
  half amplitude);
- the background is the 100 ms that end 5 ms before the pulse; a pulse whose background
  peak-to-peak exceeds 50 uV (an active or noisy muscle) is rejected: its amplitude is
  kept but counts nowhere;
- the stimulus artefact: the window starts no earlier than the artefact's end, the first
  time after the pulse from which the trace stays within ``artefact_uv`` of the baseline;
- the Rossini motor threshold: at least 5 of the last 10 accepted pulses at one
  intensity give MEPs of at least 50 uV;
- the centre of gravity (CoG) is sum(a_i x_i) / sum(a_i) over the pulses whose MEP
  reaches ``cog_min_uv`` (50 uV, as TMS-MAP-IOC), projected back onto the cortex by the
  caller's projector.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from navapp.errors import UserError

RESPONSE_UV = 50.0  # an MEP of at least this counts as a response (Rossini, CoG)
RMT_TRIALS = 10  # the last pulses the motor-threshold count looks at
RMT_RESPONSES = 5  # responses among them that meet the threshold


class MepSettingsError(UserError):
    """An MEP window or rejection setting that cannot be used; names the option."""


@dataclass(frozen=True)
class MepSettings:
    """How an MEP is measured (times in ms from the pulse, amplitudes in uV)."""

    window_ms: tuple[float, float] = (15.0, 50.0)
    baseline_ms: tuple[float, float] = (-105.0, -5.0)
    max_baseline_uv: float = 50.0  # background peak-to-peak above this: rejected
    artefact_uv: float = 200.0  # deviation from the baseline mean that is still artefact
    max_artefact_ms: float = 12.0  # an artefact still going then: rejected
    onset_sd: float = 5.0
    onset_fraction: float = 0.1
    min_coverage: float = 0.9  # share of the window's expected samples that must be there

    def __post_init__(self) -> None:
        w0, w1 = self.window_ms
        b0, b1 = self.baseline_ms
        if not (0.0 <= w0 < w1 <= 1000.0):
            raise MepSettingsError(
                f"mep window: expected 0 <= start < end <= 1000 ms, got {w0:g},{w1:g}"
            )
        if not (b0 < b1 <= 0.0):
            raise MepSettingsError(f"mep baseline: expected start < end <= 0 ms, got {b0:g},{b1:g}")
        if not self.max_baseline_uv > 0.0:
            raise MepSettingsError(
                f"mep max baseline: expected a positive uV, got {self.max_baseline_uv:g}"
            )

    @property
    def needs_after_s(self) -> float:
        """How long after the pulse the trace must reach before the MEP can be measured."""
        return self.window_ms[1] / 1e3


DEFAULT_MEP = MepSettings()


def parse_window_ms(text: str, option: str = "--mep-window-ms") -> tuple[float, float]:
    """``"15,50"`` -> (15.0, 50.0); a ``MepSettingsError`` naming ``option`` otherwise."""
    parts = text.split(",")
    try:
        start, end = (float(p) for p in parts)
    except ValueError:
        raise MepSettingsError(
            f"{option}: expected START,END in ms (e.g. 15,50), got {text!r:.40}"
        ) from None
    if not (0.0 <= start < end <= 1000.0):
        raise MepSettingsError(f"{option}: expected 0 <= START < END <= 1000 ms, got {text!r:.40}")
    return start, end


@dataclass(frozen=True)
class MepResult:
    """One pulse's MEP. ``amplitude_uv`` is None when the trace does not cover the window;
    ``rejected`` says why the MEP counts nowhere (None: it counts); ``window_ms`` is the
    window used (its start moved past a long artefact)."""

    amplitude_uv: float | None
    latency_ms: float | None  # onset; None when no sample clears the onset threshold
    baseline_uv: float | None  # background peak-to-peak (the rejection rule's measure)
    baseline_rms_uv: float | None
    rejected: str | None
    window_ms: tuple[float, float]

    @property
    def accepted_uv(self) -> float | None:
        """The amplitude when the MEP counts, else None (``/api/pulses`` ``mep_uv``)."""
        return None if self.rejected is not None else self.amplitude_uv

    def to_json(self) -> dict:
        return {
            "amplitude_uv": _round(self.amplitude_uv),
            "latency_ms": _round(self.latency_ms),
            "baseline_uv": _round(self.baseline_uv),
            "baseline_rms_uv": _round(self.baseline_rms_uv),
            "rejected": self.rejected,
            "window_ms": [float(self.window_ms[0]), float(self.window_ms[1])],
        }

    @classmethod
    def from_json(cls, d: dict) -> MepResult:
        def opt(key: str) -> float | None:
            return None if d.get(key) is None else float(d[key])

        w = d.get("window_ms") or [0.0, 0.0]
        rejected = d.get("rejected")
        return cls(
            opt("amplitude_uv"),
            opt("latency_ms"),
            opt("baseline_uv"),
            opt("baseline_rms_uv"),
            None if rejected is None else str(rejected),
            (float(w[0]), float(w[1])),
        )


def _round(v: float | None) -> float | None:
    return None if v is None else round(float(v), 3)


def measure_mep(
    samples_uv: np.ndarray,
    times_s: np.ndarray,
    pulse_s: float,
    rate_hz: float,
    settings: MepSettings = DEFAULT_MEP,
) -> MepResult:
    """The MEP of the pulse at ``pulse_s`` in one channel's trace (``samples_uv`` (N,),
    ``times_s`` (N,) on the pulse's clock, increasing; ``rate_hz`` the nominal rate)."""
    x = np.asarray(samples_uv, float).reshape(-1)
    t_ms = (np.asarray(times_s, float).reshape(-1) - float(pulse_s)) * 1e3
    if x.shape != t_ms.shape:
        raise ValueError(f"samples and times differ in length: {x.shape} vs {t_ms.shape}")
    dt_ms = 1e3 / float(rate_hz)
    s = settings
    b0, b1 = s.baseline_ms
    base = x[(t_ms >= b0) & (t_ms < b1)]
    if base.size < 0.5 * (b1 - b0) / dt_ms:
        return MepResult(None, None, None, None, "no EMG before the pulse", s.window_ms)
    mean = float(base.mean())
    base_p2p = float(base.max() - base.min())
    base_rms = float(np.sqrt(np.mean((base - mean) ** 2)))
    dev = np.abs(x - mean)
    # The artefact ends at the first sample after the pulse from which the trace stays
    # within artefact_uv of the baseline (looked for up to max_artefact_ms).
    art_end = 0.0
    loud = np.flatnonzero((t_ms >= 0.0) & (t_ms <= s.max_artefact_ms) & (dev > s.artefact_uv))
    if loud.size:
        art_end = float(t_ms[loud[-1]]) + dt_ms
    w0 = max(s.window_ms[0], art_end)
    window = (w0, s.window_ms[1])
    rejected = None
    if loud.size and t_ms[loud[-1]] >= s.max_artefact_ms - dt_ms:
        rejected = f"stimulus artefact lasts beyond {s.max_artefact_ms:g} ms"
    if w0 >= s.window_ms[1]:
        return MepResult(None, None, base_p2p, base_rms, rejected or "no window", window)
    inside = (t_ms >= w0) & (t_ms <= s.window_ms[1])
    expected = (s.window_ms[1] - w0) / dt_ms
    if np.count_nonzero(inside) < s.min_coverage * expected:
        why = "EMG samples missing in the MEP window"
        return MepResult(None, None, base_p2p, base_rms, why, window)
    seg, seg_t = x[inside], t_ms[inside]
    amplitude = float(seg.max() - seg.min())
    latency = _onset_ms(
        np.abs(seg - mean), seg_t, max(s.onset_sd * base_rms, s.onset_fraction * amplitude / 2.0)
    )
    if rejected is None and base_p2p > s.max_baseline_uv:
        rejected = (
            f"background {base_p2p:.0f} uV peak-to-peak > {s.max_baseline_uv:g} uV "
            "(active or noisy muscle)"
        )
    return MepResult(amplitude, latency, base_p2p, base_rms, rejected, window)


def _onset_ms(dev: np.ndarray, t_ms: np.ndarray, threshold: float) -> float | None:
    """When ``dev`` first exceeds ``threshold``, interpolated between the samples around
    the crossing (so the latency is not quantised to the sample period)."""
    above = np.flatnonzero(dev > threshold)
    if threshold <= 0.0 or not above.size:
        return None
    k = int(above[0])
    if k == 0:
        return float(t_ms[0])
    f = (threshold - dev[k - 1]) / (dev[k] - dev[k - 1])
    return float(t_ms[k - 1] + f * (t_ms[k] - t_ms[k - 1]))


# --------------------------------------------------------------------------- motor map


@dataclass(frozen=True)
class MotorMap:
    """Pulse points with accepted MEPs, the hotspot and the centre of gravity.

    ``hotspot`` is the pulse point whose neighbourhood (pulses within ``radius_m``, itself
    included) has the largest median MEP, among the points with at least ``min_pulses``
    in their neighbourhood: one large MEP, alone or among small ones, does not make a
    hotspot (MEPs vary by tens of percent from pulse to pulse). Where no point has that
    many neighbours (a map of single pulses), it is the pulse with the largest MEP.
    ``cog`` is the amplitude-weighted mean of the points whose MEP reaches ``cog_min_uv``,
    on the surface when a projector was given."""

    points: np.ndarray  # (N, 3) m, the frame the caller gave
    amplitudes_uv: np.ndarray  # (N,)
    hotspot: np.ndarray | None  # (3,)
    hotspot_uv: float | None  # the neighbourhood mean there
    cog: np.ndarray | None  # (3,)
    responses: int  # pulses counted in the CoG


def motor_map(
    points: Sequence[np.ndarray] | np.ndarray,
    amplitudes_uv: Sequence[float] | np.ndarray,
    *,
    radius_m: float = 0.005,
    min_pulses: int = 3,
    cog_min_uv: float = RESPONSE_UV,
    project: Callable[[np.ndarray], np.ndarray] | None = None,
) -> MotorMap:
    """The motor map of pulse ``points`` (N, 3) and their accepted MEP amplitudes (N,)."""
    P = np.asarray(points, float).reshape(-1, 3)
    a = np.asarray(amplitudes_uv, float).reshape(-1)
    if P.shape[0] != a.shape[0]:
        raise ValueError(f"points and amplitudes differ in number: {P.shape[0]} vs {a.shape[0]}")
    hotspot = hotspot_uv = cog = None
    if a.size:
        d = np.linalg.norm(P[:, None, :] - P[None, :, :], axis=2)
        near = d <= radius_m
        local = np.array([np.median(a[row]) for row in near])
        count = near.sum(axis=1)
        enough = count >= min(min_pulses, int(count.max()))
        i = int(np.lexsort((a, np.where(enough, local, -np.inf)))[-1])  # ties: larger MEP
        hotspot, hotspot_uv = P[i].copy(), float(local[i])
    weight = np.where(a >= cog_min_uv, a, 0.0)
    if weight.sum() > 0.0:
        cog = (weight[:, None] * P).sum(axis=0) / weight.sum()
        if project is not None:
            cog = np.asarray(project(cog), float).reshape(3)
    return MotorMap(P, a, hotspot, hotspot_uv, cog, int(np.count_nonzero(weight)))


@dataclass(frozen=True)
class ThresholdCount:
    """The Rossini count at one intensity: of the last ``trials`` (<= 10) accepted pulses
    there, how many gave MEPs of at least 50 uV; ``meets`` once 5 did."""

    intensity_pct_mso: float | None
    responses: int
    trials: int

    @property
    def meets(self) -> bool:
        return self.responses >= RMT_RESPONSES

    @property
    def decided(self) -> bool:
        """True once more pulses cannot change the verdict of the 10."""
        return self.meets or self.trials - self.responses > RMT_TRIALS - RMT_RESPONSES

    def to_json(self) -> dict:
        return {
            "intensity_pct_mso": self.intensity_pct_mso,
            "responses": self.responses,
            "trials": self.trials,
            "of": RMT_TRIALS,
            "needed": RMT_RESPONSES,
            "meets": self.meets,
            "decided": self.decided,
        }


def motor_threshold(
    pulses: Sequence[tuple[float | None, float | None]], intensity_pct_mso: float | None
) -> ThresholdCount:
    """The count at ``intensity_pct_mso`` over ``pulses`` (oldest first), each
    (intensity % MSO or None, accepted MEP uV or None: no EMG or rejected, not a trial)."""
    at = [
        uv
        for pct, uv in pulses
        if uv is not None and pct is not None and intensity_pct_mso is not None
        and abs(pct - intensity_pct_mso) < 1e-6
    ][-RMT_TRIALS:]  # fmt: skip
    return ThresholdCount(intensity_pct_mso, sum(uv >= RESPONSE_UV for uv in at), len(at))
