"""MEP measurement, the motor map and the Rossini count (navapp/motor.py) on synthetic
EMG whose MEPs are known."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from navapp.motor import (
    MepResult,
    MepSettings,
    MepSettingsError,
    measure_mep,
    motor_map,
    motor_threshold,
    parse_window_ms,
)

RATE_HZ = 2000.0
DT_MS = 1e3 / RATE_HZ


def trace(
    pulse_s: float,
    latency_ms: float,
    amplitude_uv: float,
    *,
    duration_ms: float = 10.0,
    noise_uv: float = 0.0,
    offset_uv: float = 3.0,
    artefact_uv: float = 0.0,
    artefact_ms: float = 3.0,
    seed: int = 0,
    start_s: float = 0.0,
    length_s: float = 0.5,
) -> tuple[np.ndarray, np.ndarray]:
    """A 2 kHz trace: offset and noise, a biphasic MEP (one sine period, peak-to-peak
    ``amplitude_uv``) starting ``latency_ms`` after the pulse, and a decaying artefact."""
    t = start_s + np.arange(int(length_s * RATE_HZ)) / RATE_HZ
    x = offset_uv + np.random.default_rng(seed).normal(0.0, noise_uv, t.size)
    u = (t - pulse_s) * 1e3 - latency_ms
    mep = (u >= 0) & (u <= duration_ms)
    x[mep] += amplitude_uv / 2 * np.sin(2 * np.pi * u[mep] / duration_ms)
    a = (t - pulse_s) * 1e3
    art = (a >= 0) & (a <= artefact_ms)
    x[art] += artefact_uv * np.exp(-a[art] / 0.7) * np.cos(2 * np.pi * a[art] / 1.3)
    return x, t


@settings(max_examples=60, deadline=None)
@given(
    latency_ms=st.floats(16.0, 35.0),
    amplitude_uv=st.floats(80.0, 4000.0),
    duration_ms=st.floats(6.0, 14.0),
    phase=st.floats(0.0, 1.0),
)
def test_a_clean_mep_is_recovered_within_one_sample(
    latency_ms: float, amplitude_uv: float, duration_ms: float, phase: float
) -> None:
    pulse_s = 0.2 + phase / RATE_HZ  # anywhere between two samples
    x, t = trace(pulse_s, latency_ms, amplitude_uv, duration_ms=duration_ms)
    r = measure_mep(x, t, pulse_s, RATE_HZ)
    assert r.rejected is None
    # the sampled peaks of a sine are within one sample's phase of the true ones
    worst = amplitude_uv * (1 - np.cos(2 * np.pi * DT_MS / duration_ms))
    assert r.amplitude_uv == pytest.approx(amplitude_uv, abs=worst)
    assert r.amplitude_uv <= amplitude_uv + 1e-9
    assert abs(r.latency_ms - latency_ms) < DT_MS
    assert r.baseline_uv == pytest.approx(0.0, abs=1e-9)
    assert r.window_ms == (15.0, 50.0)


def test_noise_artefact_and_a_real_mep() -> None:
    pulse_s = 0.3
    x, t = trace(pulse_s, 21.0, 800.0, noise_uv=5.0, artefact_uv=5000.0, seed=3)
    r = measure_mep(x, t, pulse_s, RATE_HZ)
    assert r.rejected is None
    assert r.amplitude_uv == pytest.approx(800.0, abs=40.0)
    assert abs(r.latency_ms - 21.0) < DT_MS
    assert r.baseline_rms_uv == pytest.approx(5.0, rel=0.25)
    assert r.baseline_uv < 50.0


def test_the_window_starts_after_a_long_artefact() -> None:
    pulse_s = 0.3
    x, t = trace(pulse_s, 24.0, 500.0, artefact_uv=4000.0, artefact_ms=3.0)
    s = MepSettings(window_ms=(0.0, 50.0))  # a window that would take the artefact in
    r = measure_mep(x, t, pulse_s, RATE_HZ, s)
    assert 1.0 < r.window_ms[0] <= 4.0
    assert r.amplitude_uv == pytest.approx(500.0, rel=0.02)
    blind = MepSettings(window_ms=(0.0, 50.0), artefact_uv=1e9)
    unsafe = measure_mep(x, t, pulse_s, RATE_HZ, blind)
    assert unsafe.amplitude_uv > 1000.0  # what the artefact does to the peak-to-peak


def test_an_artefact_that_does_not_end_is_rejected() -> None:
    pulse_s = 0.3
    x, t = trace(pulse_s, 24.0, 500.0)
    x[(t >= pulse_s) & (t <= pulse_s + 0.02)] += 3000.0
    r = measure_mep(x, t, pulse_s, RATE_HZ)
    assert r.rejected is not None and "artefact" in r.rejected
    assert r.accepted_uv is None


def test_an_active_baseline_is_rejected_but_measured() -> None:
    pulse_s = 0.3
    x, t = trace(pulse_s, 22.0, 900.0)
    pre = (t >= pulse_s - 0.08) & (t < pulse_s - 0.06)
    x[pre] += 40.0 * np.sin(np.arange(pre.sum()))  # a burst of voluntary activity
    r = measure_mep(x, t, pulse_s, RATE_HZ)
    assert r.rejected is not None and "background" in r.rejected
    assert r.baseline_uv > 50.0
    assert r.amplitude_uv == pytest.approx(900.0, rel=0.02)
    assert r.accepted_uv is None
    lenient = measure_mep(x, t, pulse_s, RATE_HZ, MepSettings(max_baseline_uv=200.0))
    assert lenient.rejected is None and lenient.accepted_uv == r.amplitude_uv
    # activity just before the pulse (inside the 5 ms gap) does not count as background
    y, _ = trace(pulse_s, 22.0, 900.0)
    y[(t >= pulse_s - 0.004) & (t < pulse_s)] += 200.0
    assert measure_mep(y, t, pulse_s, RATE_HZ).rejected is None


def test_no_mep_has_noise_amplitude_and_no_latency() -> None:
    pulse_s = 0.3
    x, t = trace(pulse_s, 22.0, 0.0, noise_uv=2.0, seed=5)
    r = measure_mep(x, t, pulse_s, RATE_HZ)
    assert r.rejected is None
    assert r.amplitude_uv < 20.0
    assert r.latency_ms is None


def test_a_trace_that_does_not_cover_the_pulse() -> None:
    x, t = trace(0.3, 22.0, 500.0)
    before = measure_mep(x[t > 0.29], t[t > 0.29], 0.3, RATE_HZ)
    assert before.amplitude_uv is None and before.rejected == "no EMG before the pulse"
    cut = t < 0.33
    short = measure_mep(x[cut], t[cut], 0.3, RATE_HZ)
    assert short.amplitude_uv is None and "missing" in short.rejected


def test_the_result_round_trips_through_json() -> None:
    x, t = trace(0.3, 22.0, 700.0)
    r = measure_mep(x, t, 0.3, RATE_HZ)
    back = MepResult.from_json(r.to_json())
    assert back.to_json() == r.to_json()
    assert set(r.to_json()) >= {
        "amplitude_uv",
        "latency_ms",
        "baseline_uv",
        "rejected",
        "window_ms",
    }


def test_settings_and_the_window_option_are_checked() -> None:
    assert parse_window_ms("15,50") == (15.0, 50.0)
    for bad in ("15", "50,15", "a,b", "-1,20"):
        with pytest.raises(MepSettingsError, match="--mep-window-ms"):
            parse_window_ms(bad)
    with pytest.raises(MepSettingsError, match="mep window"):
        MepSettings(window_ms=(30.0, 20.0))


def test_hotspot_is_the_best_neighbourhood_and_cog_weighs_amplitudes() -> None:
    pts = np.array([[0, 0, 0], [0.002, 0, 0], [0.001, 0.001, 0], [0.03, 0, 0], [0, 0.03, 0]])
    amps = np.array([900.0, 1000.0, 800.0, 1200.0, 20.0])
    m = motor_map(pts, amps)
    # one 1200 uV pulse alone loses to three neighbours of about 900 uV (their median)
    assert m.hotspot_uv == pytest.approx(900.0)
    np.testing.assert_allclose(m.hotspot, pts[1])  # of the three, the largest MEP
    counted = amps >= 50.0
    want = (amps[counted, None] * pts[counted]).sum(axis=0) / amps[counted].sum()
    np.testing.assert_allclose(m.cog, want)
    assert m.responses == 4
    # with one pulse per site the hotspot is the largest MEP
    spread = motor_map(pts[[0, 3, 4]], amps[[0, 3, 4]])
    np.testing.assert_allclose(spread.hotspot, pts[3])
    # the CoG goes back onto the surface through the caller's projector (here: z = 0.05)
    onto = motor_map(pts, amps, project=lambda p: np.array([p[0], p[1], 0.05]))
    assert onto.cog[2] == 0.05
    empty = motor_map(np.zeros((0, 3)), [])
    assert empty.hotspot is None and empty.cog is None
    assert motor_map(pts[4:], amps[4:]).cog is None  # no response, no CoG


def test_rossini_count_at_the_current_intensity() -> None:
    pulses = [(50.0, 80.0)] * 3 + [(55.0, 120.0)] * 4 + [(55.0, 30.0)] * 2 + [(55.0, None)]
    c = motor_threshold(pulses, 55.0)
    assert (c.responses, c.trials, c.meets, c.decided) == (4, 6, False, False)
    c = motor_threshold([*pulses, (55.0, 60.0)], 55.0)
    assert (c.responses, c.trials, c.meets, c.decided) == (5, 7, True, True)
    # only the last 10 pulses count
    old = [(55.0, 500.0)] * 5 + [(55.0, 10.0)] * 10
    c = motor_threshold(old, 55.0)
    assert (c.responses, c.trials, c.meets, c.decided) == (0, 10, False, True)
    assert motor_threshold(pulses, None).trials == 0
    assert motor_threshold(pulses, 50.0).to_json()["responses"] == 3


def test_the_map_colours_grey_below_a_response_and_viridis_above() -> None:
    from navapp.server.scene.motor_map import NO_RESPONSE, RAMP, colours, legend_html, scale_max_uv

    top = scale_max_uv(np.array([30.0, 1234.0]))
    assert top == 1500.0 and scale_max_uv(np.array([])) == 500.0
    c = colours(np.array([10.0, 49.9, 50.0, top, 5 * top]), top)
    assert [tuple(x) for x in c[:2]] == [NO_RESPONSE] * 2
    assert tuple(c[2]) == tuple(RAMP[0]) and tuple(c[3]) == tuple(RAMP[-1]) == tuple(c[4])
    assert ">1500<" in legend_html(top) and "under 50" in legend_html(top)


def test_the_pulse_map_is_in_the_mri_frame_of_each_pulse_even_a_scaled_one() -> None:
    from navapp.anatomy import Anatomy
    from navapp.motormap import point_mri, pulse_motor_map
    from navapp.targeting import StimulationEvent, StimulationPoint

    anatomy = Anatomy.load_template()
    v = anatomy.cortex.vertices
    T = np.diag([1.1, 0.95, 1.05, 1.0])
    T[:3, 3] = [0.002, -0.01, 0.004]

    def pulse(vertex: int, uv: float | None, pct: float = 60.0) -> StimulationEvent:
        head = T[:3, :3] @ v[vertex] + T[:3, 3]
        stim = StimulationPoint(head, np.array([0, 0, 1.0]), 0.0, 0.01, True, 0.01, None, "lh")
        mep = None if uv is None else MepResult(uv, 20.0, 10.0, 2.0, None, (15.0, 50.0))
        return StimulationEvent(0.0, np.eye(4), T, stim, None, None, None, None, mep=mep,
                                intensity_pct_mso=pct)  # fmt: skip

    pulses = [pulse(100, 900.0), pulse(100, 700.0), pulse(100, 800.0), pulse(5000, None)]
    np.testing.assert_allclose(point_mri(pulses[0]), v[100], atol=1e-12)
    view = pulse_motor_map(pulses, anatomy, 60.0)
    assert view.pulse_index == (0, 1, 2)  # no MEP: not on the map
    np.testing.assert_allclose(view.map.hotspot, v[100], atol=1e-12)
    np.testing.assert_allclose(view.map.cog, v[100], atol=1e-9)  # on the cortex: itself
    assert (view.threshold.responses, view.threshold.trials) == (3, 3)
    assert view.to_json()["last_mep"]["pulse"] == 3
