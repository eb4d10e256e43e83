"""One session clock: a pose and a pulse at the same instant carry the same time, in the
app, the journal and the streams, and every pulse has its Unix time. Driven by a clock
the test sets, so nothing here depends on how fast the machine is."""

from __future__ import annotations

import json

import pytest
from test_session import StillSource  # a source that never sends a frame

from navapp.anatomy import Anatomy
from navapp.clock import SessionClock
from navapp.frames import FrameSet
from navapp.pipeline import NavigationPipeline
from navapp.server.service.app import NavApp
from navapp.session import JOURNAL, Session, decode_record
from navapp.sim.scene import SimScene
from navapp.streams import igtl, unity

ZERO_UNIX = 1_760_000_000.25


class SetClock:
    """Monotonic seconds that only the test moves."""

    def __init__(self, t: float) -> None:
        self.t = t

    def __call__(self) -> float:
        return self.t


def test_session_clock_counts_from_zero_and_maps_to_unix_time() -> None:
    mono = SetClock(5000.0)
    clock = SessionClock(monotonic=mono, wall=lambda: ZERO_UNIX)
    assert clock.now_s() == 0.0
    mono.t = 5617.2
    assert clock.now_s() == pytest.approx(617.2)
    assert clock.now_unix() == clock.unix(clock.now_s()) == pytest.approx(ZERO_UNIX + 617.2)


def test_a_pose_and_a_pulse_at_one_instant_carry_one_time(tmp_path) -> None:
    mono = SetClock(1000.0)
    clock = SessionClock(monotonic=mono, wall=lambda: ZERO_UNIX)
    rig = SimScene("paper", 1).rig
    app = NavApp(StillSource(rig), Anatomy.load_template(), session_dir=tmp_path, clock=clock)
    mono.t = 1617.2  # session second 617.2: a frame set is captured, and the pulse logged
    st = NavigationPipeline(rig, clock=clock).step(FrameSet(0, clock.now_s(), {}))
    ev = app.log_pulse("MEP")
    app.session.close()
    assert ev.time_s == st.timestamp_s == st.tracked_s == pytest.approx(617.2)
    assert ev.time_unix == st.time_unix == st.guidance.time_unix == clock.unix(617.2)
    # The streams: Unity's pose and pulse lines, OpenIGTLink's pulse text.
    pose = unity.pose_message(st, 1)
    pulse = unity.pulse_message(ev, 1, None)
    assert (pose.timestamp_s, pose.time_unix) == (pulse.time_s, pulse.time_unix)
    assert json.loads(igtl.pulse_text(ev, 1, None))["time_unix"] == pulse.time_unix
    # The journal: its wall time is the same clock's (the clock stood still here), and a
    # restart reads the pulse's back.
    (rec,) = [r for r in map(decode_record, (tmp_path / JOURNAL).open()) if r["kind"] == "pulse"]
    assert rec["t"] == ev.time_unix == rec["data"]["event"]["time_unix"]
    again = Session(tmp_path)
    assert again.state.pulses[-1].event.time_unix == ev.time_unix
    again.close()
