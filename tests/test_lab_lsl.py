"""Lab Streaming Layer in and out (navapp/lab/lsl_in.py, lsl_out.py), with real liblsl
streams on this machine: a marker outlet of the test fires pulses, which are logged with
the coil pose interpolated at the markers' times; navapp's own outlets are found by
``resolve_byprop`` and read back with an inlet. Rates are counted from the samples'
own timestamps (capture times), never from how long the test took."""

from __future__ import annotations

import asyncio
import json
import math
import uuid
from dataclasses import dataclass

import numpy as np
import pylsl
import pytest
from test_lab_serial import QuietSource, moving_coil
from test_session import StillSource

from navapp.anatomy import Anatomy
from navapp.clock import SessionClock
from navapp.config import rig_from_dict
from navapp.frames import FrameSet
from navapp.geometry import make_T, so3_exp
from navapp.lab import Lab, LabOptions
from navapp.lab.lsl_in import session_to_lsl_s
from navapp.lab.lsl_out import POSE_CHANNELS, STIM_CHANNELS, Outlet, source_id, stream_info
from navapp.server.service.app import NavApp
from navapp.server.service.loop_thread import AppThread, wait_until


@pytest.fixture(scope="module")
def template() -> Anatomy:
    return Anatomy.load_template()


def run_app(source, template, tmp_path, options: LabOptions, clock: SessionClock):
    async def main():
        app = NavApp(source, template, session_dir=tmp_path, clock=clock)
        await app.start()
        Lab(app, options).start()
        return app

    th = AppThread(main)
    return th, th.start()


def stop_app(th: AppThread, app: NavApp) -> None:
    th.call(app.lab.close)
    th.call(app.stop)
    th.stop()


@dataclass
class Stimulator:
    """The test's marker outlet (a stimulator's software) and the app reading it."""

    info: pylsl.StreamInfo
    outlet: pylsl.StreamOutlet | None
    clock: SessionClock
    th: AppThread | None = None
    app: NavApp | None = None


@pytest.fixture
def stimulator(template, tmp_path, rig_dict):
    name = f"test-stimulator-{uuid.uuid4().hex[:8]}"  # not another test's, nor machine's
    info = pylsl.StreamInfo(name, "Markers", 1, pylsl.IRREGULAR_RATE, "string", name)
    clock = SessionClock()
    # The outlet is held only here: a test that drops it withdraws the stream.
    stim = Stimulator(info, pylsl.StreamOutlet(info), clock)
    source = QuietSource(rig_from_dict(rig_dict))
    stim.th, stim.app = run_app(source, template, tmp_path, LabOptions(lsl_marker=name), clock)
    yield stim
    stop_app(stim.th, stim.app)


def test_lsl_markers_are_pulses_with_the_pose_at_their_own_time(stimulator) -> None:
    th, app, clock, outlet = stimulator.th, stimulator.app, stimulator.clock, stimulator.outlet
    t0 = th.call(clock.now_s)
    for s in moving_coil(t0):  # the coil of the last second, frame by frame
        th.call(app.remember_pose, s)
    (trig,) = app.lab.triggers
    assert wait_until(lambda: trig.state == "connected", 10.0), trig.status()
    at = (t0 + 0.1234, t0 + 0.5, t0 + 0.8765)
    for i, t in enumerate(at):
        outlet.push_sample([f"pulse {i}"], session_to_lsl_s(t, clock))
    outlet.push_sample(["late"], session_to_lsl_s(t0 + 60.0, clock))  # no frame then
    assert wait_until(lambda: len(app.pulses) == 4, 10.0), app.pulses
    for ev, t in zip(app.pulses, at, strict=False):
        assert ev.source == "lsl" and ev.label.startswith("pulse ")
        assert ev.trigger_time_s == ev.time_s == pytest.approx(t, abs=1e-3)
        s = ev.time_s - t0  # the scripted motion at the pulse's own time
        expected = make_T(so3_exp([0, 0, 0.5 * s]), [0.2 * s, 0, 0.05])
        assert np.allclose(ev.T_head_coil, expected, atol=1e-9)
        assert ev.stim is not None  # the stimulation point of that pose
    late = app.pulses[3]
    assert late.label == "late" and late.T_head_coil is None and late.stim is None


def test_a_marker_stream_that_goes_away_is_lost_and_found_again(stimulator) -> None:
    th, app = stimulator.th, stimulator.app
    (trig,) = app.lab.triggers
    assert wait_until(lambda: trig.state == "connected", 10.0)
    stimulator.outlet = None  # the stimulator software quits
    assert wait_until(lambda: trig.state == "lost", 15.0), trig.status()
    outlet = pylsl.StreamOutlet(stimulator.info)
    assert wait_until(lambda: trig.state == "connected", 15.0), trig.status()
    outlet.push_sample(["again"], pylsl.local_clock())
    assert wait_until(lambda: len(app.pulses) == 1, 10.0)
    assert app.pulses[0].label == "again" and app.pulses[0].T_head_coil is None
    assert th.call(app.status_json)["lab"]["triggers"][0]["pulses"] == 1


class PacedSource(StillSource):
    """Frame sets without images (nothing is tracked: NaN samples), 30 a second of capture
    time, each released only once the last was tracked: none is dropped however slow the
    machine, so the stream must carry exactly one sample per frame set."""

    def __init__(self, rig, clock: SessionClock, frames: int) -> None:
        super().__init__(rig)
        self.clock, self.n, self.app = clock, frames, None

    async def frames(self):
        t0 = self.clock.now_s()
        for i in range(self.n):
            while self.app is None or self.app.frames_tracked < i:
                await asyncio.sleep(0.005)
            yield FrameSet(i, t0 + i / 30, {})
        await asyncio.Event().wait()


def resolve(name: str, session: str) -> pylsl.StreamInfo:
    """navapp's stream of this test's session (other navapps may run on the machine)."""
    found = pylsl.resolve_byprop("source_id", source_id(name, session), 1, 10.0)
    assert len(found) == 1 and found[0].name() == name, found
    return found[0]


def channels(inlet: pylsl.StreamInlet) -> list[tuple[str, str, str, str]]:
    ch = inlet.info(timeout=5.0).desc().child("channels").child("channel")
    out = []
    while not ch.empty():
        out.append(tuple(ch.child_value(k) for k in ("label", "unit", "type", "object")))
        ch = ch.next_sibling()
    return out


def test_navapps_outlets_carry_every_tracked_frame_and_every_pulse(tmp_path, template, rig_dict):
    clock = SessionClock()
    source = PacedSource(rig_from_dict(rig_dict), clock, frames=90)
    th, app = run_app(source, template, tmp_path, LabOptions(lsl_out=True), clock)
    try:
        session = tmp_path.name
        poses = pylsl.StreamInlet(resolve("navapp-poses", session), max_buflen=10)
        stim = pylsl.StreamInlet(resolve("navapp-stimulation", session), max_buflen=10)
        pulses = pylsl.StreamInlet(resolve("navapp-pulses", session), max_buflen=10)
        for inlet in (poses, stim, pulses):
            inlet.open_stream(timeout=5.0)
        assert channels(poses) == list(POSE_CHANNELS) and len(POSE_CHANNELS) == 14
        assert channels(stim) == list(STIM_CHANNELS) and len(STIM_CHANNELS) == 12
        assert poses.info().type() == "MoCap" and pulses.info().type() == "Markers"
        source.app = app  # frames flow from now on: the inlets see every one
        samples, stamps = poses.pull_chunk(timeout=0.0, max_samples=0)
        while len(stamps) < 90:
            more, ts = poses.pull_chunk(timeout=2.0)
            assert ts, f"stream stopped after {len(stamps)} samples"
            samples += more
            stamps += ts
        assert len(stamps) == 90 and app.frames_tracked == 90
        per_s = (len(stamps) - 1) / (stamps[-1] - stamps[0])  # on the capture times
        assert per_s == pytest.approx(30.0, rel=1e-3) and per_s >= 25
        assert all(math.isnan(v) for row in samples for v in row)  # nothing was tracked
        s, _ = stim.pull_sample(timeout=5.0)
        assert len(s) == 12 and math.isnan(s[0]) and s[-1] == 0.0
        ev = th.call(app.log_pulse, "by hand")
        marker, t_marker = pulses.pull_sample(timeout=5.0)
        got = json.loads(marker[0])
        assert got["source"] == "manual" and got["label"] == "by hand" and got["seq"] == 1
        assert got["tracked"] is False and got["stim_point_mri_mm"] is None
        assert t_marker == pytest.approx(session_to_lsl_s(ev.time_s, clock), abs=1e-3)
        status = th.call(app.status_json)["lab"]["outlets"]
        assert status["navapp-poses"] == {"on": True, "samples": 90, "error": None}
    finally:
        stop_app(th, app)


@pytest.mark.slow
def test_the_demos_streams_carry_what_it_tracked(tmp_path) -> None:
    """The simulated rig, tracked: each pose and stimulation sample is its frame's state."""
    from navapp.server.launch import demo_app

    states: dict[float, object] = {}

    async def main():
        app = demo_app(image_scale=1 / 3, loop_s=1.0, session_dir=tmp_path)
        await app.start()
        Lab(app, LabOptions(lsl_out=True)).start()

        async def record() -> None:
            box = app.states.subscribe()
            while True:
                st = await box.get()
                states[st.timestamp_s] = st

        app.spawn(record(), "record")
        return app

    th = AppThread(main)
    app = th.start(timeout_s=60)
    try:
        src = app.source
        assert src.wait_frames(src.frames_total, 300)  # rendering is slow on a busy machine
        assert wait_until(lambda: app.frames_tracked > 10, 60)
        poses = pylsl.StreamInlet(resolve("navapp-poses", tmp_path.name))
        stim = pylsl.StreamInlet(resolve("navapp-stimulation", tmp_path.name))
        for inlet in (poses, stim):
            inlet.open_stream(timeout=5.0)
        pose_at: dict[float, list] = {}
        stim_at: dict[float, list] = {}
        while len(pose_at) < 60:
            for inlet, into in ((poses, pose_at), (stim, stim_at)):
                chunk, stamps = inlet.pull_chunk(timeout=2.0)
                assert stamps, "a stream stopped"
                into.update(zip(stamps, chunk, strict=True))
        # Both streams carry every frame with the same stamp (the inlets opened apart).
        later = [t for t in pose_at if t >= max(min(pose_at), min(stim_at))]
        both = [t for t in later if t in stim_at]
        assert len(both) >= len(later) - 2 >= 40  # the newest may not have arrived yet
        got = [(pose_at[t], stim_at[t], t) for t in both]
        offset = th.call(lambda: pylsl.local_clock() - app.clock.now_s())
        matched = 0
        for p, s, t_lsl in got:
            t = t_lsl - offset
            near = min(states, key=lambda k: abs(k - t))
            # Each conversion reads the two clocks one after the other, so a thread switch
            # between the reads moves a stamp by up to milliseconds on a loaded machine;
            # frames are 33 ms apart, so 5 ms still tells them apart.
            if abs(near - t) > 5e-3:
                continue  # a state the test's own subscriber skipped
            st = states[near]
            matched += 1
            for T, xyz in ((st.T_world_head, p[:3]), (st.T_head_coil, p[7:10])):
                want = [math.nan] * 3 if T is None else 1000 * T[:3, 3]
                assert np.allclose(xyz, want, atol=0.01, equal_nan=True)
            want = [math.nan] * 3 if st.stim is None else 1000 * st.stim.point_head
            assert np.allclose(s[:3], want, atol=0.01, equal_nan=True)
            assert s[-1] == float(st.on_target)
        assert matched >= 30
    finally:
        stop_app(th, app)


def test_an_outlet_that_fails_turns_off_alone_and_says_why() -> None:
    """A sample liblsl refuses (the wrong channel count) stops that outlet, not the rest."""
    errors: list[str] = []
    session = f"test-{uuid.uuid4().hex[:8]}"
    broken = Outlet(
        "navapp-poses",
        lambda: stream_info("navapp-poses", "MoCap", POSE_CHANNELS, "float32", session),
        errors.append,
    )
    other = Outlet(
        "navapp-pulses",
        lambda: stream_info("navapp-pulses", "Markers", None, "string", session),
        errors.append,
    )
    broken.push([1.0, 2.0], pylsl.local_clock())
    broken.push([0.0] * 14, pylsl.local_clock())  # off: not sent, not counted
    other.push(["{}"], pylsl.local_clock())
    assert broken.status()["on"] is False and broken.status()["samples"] == 0
    assert errors == [broken.status()["error"]] and "navapp-poses: outlet off" in errors[0]
    assert other.status() == {"on": True, "samples": 1, "error": None}
