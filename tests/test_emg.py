"""The EMG inlet against a real LSL outlet: pulses logged over the API get the MEPs the
amplifier's stream holds after them (navapp/lab/emg.py, ``/api/pulses`` ``mep_uv``)."""

from __future__ import annotations

import asyncio
import json
import os
import time
import urllib.request
import uuid

import numpy as np
import pylsl
import pytest

from navapp.anatomy import Anatomy
from navapp.lab.emg import EmgSpec
from navapp.server.launch import attach_emg
from navapp.server.service.app import NavApp
from navapp.server.service.loop_thread import AppThread, wait_until
from navapp.server.web.server import Server
from navapp.sim import SimScene

RATE_HZ = 2000.0


class StillSource:
    """A source that never sends a frame (and waits, so the capture task does not spin):
    the pulses here need no tracked coil."""

    kind = "still"

    def __init__(self, rig) -> None:
        self.rig = rig

    async def frames(self):
        await asyncio.Event().wait()
        yield

    def status(self) -> dict:
        return {}

    def close(self) -> None:
        pass


def api(server: Server, path: str, body: dict | None = None) -> object:
    data = None if body is None else json.dumps(body).encode()
    req = urllib.request.Request(
        server.url.rstrip("/") + path, data=data, headers={"Content-Type": "application/json"}
    )
    with urllib.request.urlopen(req, timeout=10) as r:
        return json.loads(r.read())


def emg_block(t0: float, t1: float, meps: list[tuple[float, float, float]], channels: int = 2):
    """(samples (N, channels), LSL times): a quiet trace with biphasic MEPs (pulse time,
    amplitude uV, latency ms) on channel 1 only, channel 0 a larger decoy."""
    t = t0 + np.arange(int((t1 - t0) * RATE_HZ)) / RATE_HZ
    x = np.zeros((t.size, channels), np.float32)
    x[:, 1] = 2.0 + np.random.default_rng(1).normal(0.0, 2.0, t.size)
    for pulse, amp, lat in meps:
        u = (t - pulse) * 1e3 - lat
        on = (u >= 0) & (u <= 10.0)
        x[on, 1] += amp / 2 * np.sin(2 * np.pi * u[on] / 10.0)
        x[on, 0] += 5000.0
    return x, t


@pytest.fixture(scope="module")
def app_with_emg(tmp_path_factory):
    tmp_path = tmp_path_factory.mktemp("session")
    name = f"navapp-test-emg-{os.getpid()}-{uuid.uuid4().hex[:6]}"
    info = pylsl.StreamInfo(name, "EMG", 2, RATE_HZ, "float32", name)
    ch = info.desc().append_child("channels")
    for label in ("APB", "FDI"):
        c = ch.append_child("channel")
        c.append_child_value("label", label)
        c.append_child_value("unit", "microvolts")
    outlet = pylsl.StreamOutlet(info)

    async def main() -> Server:
        app = NavApp(StillSource(SimScene("paper", 1).rig), Anatomy.load_template(),
                     session_dir=tmp_path)  # fmt: skip
        meps = attach_emg(app, EmgSpec(name, channel=1))
        server = await Server(app, "127.0.0.1", 0).start()
        server.meps = meps
        return server

    th = AppThread(main)
    server = th.start(timeout_s=60)
    try:
        assert wait_until(lambda: server.app.emg.connected, 20), server.app.emg.status()
        yield server, outlet
    finally:
        th.stop()


def test_pulses_get_the_meps_of_the_emg_stream(app_with_emg) -> None:
    server, outlet = app_with_emg
    app = server.app
    before = server.meps.measured
    amps = [1200.0, 40.0, 600.0]
    times = []
    for pct in (60, 60, 65):
        api(server, "/api/intensity", {"intensity_pct_mso": pct})
        times.append(api(server, "/api/pulse", {"label": "emg"})["time_s"])
        time.sleep(0.25)  # pulses apart, so one's MEP is not in the next one's background
    # The amplifier's stream: session time -> LSL time by the same monotonic clock.
    offset = pylsl.local_clock() - app.clock.now_s()
    lat = [21.0, 23.5, 19.25]
    meps = [(t + offset, a, la) for t, a, la in zip(times, amps, lat, strict=True)]
    x, t = emg_block(times[0] + offset - 0.5, times[-1] + offset + 0.3, meps)
    for i in range(0, len(t), 200):  # as an amplifier sends it: chunks of 100 ms
        outlet.push_chunk(x[i : i + 200], t[i : i + 200].tolist())
    assert wait_until(lambda: server.meps.measured == before + 3, 20), app.emg.status()
    rows = api(server, "/api/pulses")[-3:]
    assert [r["intensity_pct_mso"] for r in rows] == [60.0, 60.0, 65.0]
    for r, amp in zip(rows, amps, strict=True):
        assert r["mep"]["rejected"] is None
        assert r["mep"]["amplitude_uv"] == pytest.approx(amp, abs=0.03 * amp + 15)
        assert r["mep_uv"] == r["mep"]["amplitude_uv"]
    for r, la in zip(rows[::2], lat[::2], strict=True):
        assert abs(r["mep"]["latency_ms"] - la) < 1e3 / RATE_HZ
    motor = api(server, "/api/motor")
    assert motor["last_mep"]["pulse"] == len(app.pulses)
    assert motor["threshold"]["intensity_pct_mso"] == 65.0
    assert (motor["threshold"]["responses"], motor["threshold"]["trials"]) == (1, 1)
    assert motor["emg"]["connected"] and motor["emg"]["rate_hz"] == RATE_HZ
    # The journal holds each MEP as its own record: a restart shows them again.
    text = (app.session.folder / "session.jsonl").read_text()
    assert text.count('"kind":"mep"') == server.meps.measured


def test_a_pulse_with_an_active_baseline_has_no_mep_uv(app_with_emg) -> None:
    server, outlet = app_with_emg
    app = server.app
    before = server.meps.measured
    time.sleep(0.25)
    t_pulse = api(server, "/api/pulse", {})["time_s"]
    offset = pylsl.local_clock() - app.clock.now_s()
    x, t = emg_block(t_pulse + offset - 0.5, t_pulse + offset + 0.2, [(t_pulse + offset, 800, 22)])
    burst = (t > t_pulse + offset - 0.06) & (t < t_pulse + offset - 0.04)
    x[burst, 1] += 80.0 * np.sin(np.arange(burst.sum()))  # the muscle was not at rest
    outlet.push_chunk(x, t.tolist())
    assert wait_until(lambda: server.meps.measured == before + 1, 20), app.emg.status()
    row = api(server, "/api/pulses")[-1]
    assert row["mep_uv"] is None
    assert "background" in row["mep"]["rejected"] and row["mep"]["amplitude_uv"] > 700


@pytest.mark.slow
def test_the_lab_sim_fills_the_motor_map_through_the_emg_inlet() -> None:
    from navapp.server.launch import attach_lab_sim, demo_app

    sims = []

    async def main() -> Server:
        app = demo_app(image_scale=1 / 4, loop_s=1.0)
        sims.append(attach_lab_sim(app))
        attach_emg(app, EmgSpec(sims[0].spec.emg_name))
        return await Server(app, "127.0.0.1", 0).start()

    th = AppThread(main)
    server = th.start(timeout_s=90)
    try:
        app, sim = server.app, sims[0]

        def measured() -> int:
            return sum(r["mep"] is not None for r in api(server, "/api/pulses"))

        assert wait_until(lambda: measured() >= 4, 90), (app.emg.status(), list(app.errors))
        rows = api(server, "/api/pulses")
        assert all(r["source"] == "sim" and r["intensity_pct_mso"] == 60.0 for r in rows)
        assert any(r["mep_uv"] is not None for r in rows)
        # What the simulated amplifier drew after each pulse is what the analysis measured.
        for r, drawn in zip(rows, sim.pulses, strict=False):
            if r["mep"] is None:
                continue
            if r["mep_uv"] is None:
                assert drawn.active and "background" in r["mep"]["rejected"], r["mep"]
            else:
                assert r["mep_uv"] == pytest.approx(drawn.mep_uv, rel=0.05, abs=30.0)
        motor = api(server, "/api/motor")
        on_map = [r for r in rows if r["mep_uv"] is not None and r["stim"] is not None]
        assert len(motor["points_mri_mm"]) >= len(on_map)  # more may be measured since
        if on_map:  # the 3D view draws them: points coloured by MEP, the hotspot, the CoG
            nodes = server.scene.motor.h
            assert wait_until(lambda: "/head/motor/points" in nodes, 10)
            assert "/head/motor/hotspot" in nodes
    finally:
        th.stop()


def test_the_simulated_mep_falls_off_with_the_distance_from_the_hotspot() -> None:
    from navapp.sim.lab import LabSim, LabSimSpec
    from navapp.targeting import StimulationEvent, StimulationPoint

    hotspot = np.array([0.03, -0.01, 0.07])
    sim = LabSim(lambda: None, hotspot, lambda: 60.0, spec=LabSimSpec(variability=0.0))

    def at(offset_m: float) -> StimulationEvent:
        point = hotspot + np.array([offset_m, 0.0, 0.0])
        stim = StimulationPoint(point, np.array([0, 0, 1.0]), 0.0, 0.01, True, 0.01, None, "lh")
        return StimulationEvent(0.0, np.eye(4), np.eye(4), stim, None, None, None, None)

    s = sim.spec
    full = s.peak_uv / (1 + np.exp(-(60.0 - s.i50_pct_mso) / s.slope_pct_mso))
    assert sim.mep_uv(at(0.0), 60.0) == pytest.approx(full)
    assert sim.mep_uv(at(s.sigma_m), 60.0) == pytest.approx(full * np.exp(-0.5))
    assert sim.mep_uv(at(0.0), 40.0) < 0.1 * full  # below threshold intensity
    no_point = StimulationEvent(0.0, None, None, None, None, None, None, None)
    assert sim.mep_uv(no_point, 60.0) == 0.0


def test_every_export_takes_pulses_with_accepted_and_rejected_meps(tmp_path) -> None:
    import csv

    from navapp.motor import MepResult
    from navapp.session import Session, write_session_exports
    from navapp.targeting import stimulation_event

    anatomy = Anatomy.load_template()
    s = Session(tmp_path)
    coil = np.eye(4)
    coil[:3, 3] = [-0.045, 0.0, 0.09]
    coil[:3, :3] = np.diag([1.0, -1.0, -1.0])  # +z down into the head
    for k in range(3):
        ev = stimulation_event(float(k), anatomy, coil, None, time_unix=1e9 + k,
                               intensity_pct_mso=60.0)  # fmt: skip
        s.pulse(ev)
    s.mep(s.state.pulses[0].seq, MepResult(812.0, 21.5, 12.0, 3.0, None, (15.0, 50.0)))
    s.mep(s.state.pulses[1].seq, MepResult(500.0, 22.0, 90.0, 20.0, "background", (15.0, 50.0)))
    paths = write_session_exports(
        s.state, tmp_path / "out", ("navapp", "brainsight", "localite", "bids")
    )
    assert len(paths) >= 8
    rows = list(csv.DictReader((tmp_path / "out/events.tsv").open(), delimiter="\t"))
    assert [r["mep_amplitude_uv"] for r in rows] == ["812.0", "500.0", "n/a"]
    assert [r["mep_rejected"] for r in rows] == ["0", "1", "n/a"]
    assert [r["intensity_pct_mso"] for r in rows] == ["60.0"] * 3
