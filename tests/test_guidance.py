"""The guidance view model: the words, numbers and states every screen shows."""

from __future__ import annotations

import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from navapp.guidance import LostClock, bullseye_xy, guidance_view, missing
from navapp.targeting import (
    GuidanceErrors,
    OnTargetMonitor,
    OnTargetThresholds,
    StimulationPoint,
    Target,
    coil_pose,
)

# A target 60 mm deep along -z of the head frame, handle along +x.
TARGET = Target(
    "M1",
    np.array([0.0, 0.0, 0.02]),
    np.array([0.0, 0.0, 0.08]),
    np.array([0.0, 0.0, -1.0]),
    np.array([1.0, 0.0, 0.0]),
    np.array([0.0, 0.0, 1.0]),
)


def errors(distance=1.0, tilt=1.0, handle=1.0, gap=0.0, hit=True) -> GuidanceErrors:
    return GuidanceErrors(distance, tilt, handle, gap, 0.0, hit)


def view(err, monitor, t=0.0, target=TARGET, lost=None):
    return guidance_view(
        frame=1,
        timestamp_s=t,
        time_unix=1000.0 + t,
        tracked_unix=1000.0 + t,
        target=target,
        target_id="t1" if target else None,
        errors=err,
        monitor=monitor,
        lost=lost,
    )


def test_each_exceeded_limit_is_named_with_its_number_and_limit() -> None:
    th = OnTargetThresholds()
    e = errors(distance=3.5, tilt=6.1, handle=-9.0, gap=7.2)
    assert th.exceeded(e, "leave") == [
        "distance 3.5 mm > 3 mm",
        "tilt 6.1 deg > 5 deg",
        "twist 9.0 deg > 8 deg",
        "coil 7.2 mm off the scalp > 6 mm",
    ]
    assert th.exceeded(errors(gap=-5.0), "leave") == ["coil 5.0 mm into the scalp > 4 mm"]
    assert th.exceeded(errors(gap=5.0), "enter") == ["coil 5.0 mm off the scalp > 4 mm"]
    assert th.exceeded(errors(hit=False)) == ["coil axis misses the cortex"]
    assert th.exceeded(errors()) == []


def test_off_says_why_against_the_enter_limits_and_on_against_the_leave_limits() -> None:
    m = OnTargetMonitor(OnTargetThresholds(dwell_on_s=0.5, dwell_off_s=0.1))
    far = errors(tilt=4.0)  # beyond entering (3), within leaving (5)
    m.update(far, 0.0)
    v = view(far, m)
    assert v.state == "off" and v.reason == "tilt 4.0 deg > 3 deg"
    good = errors()
    for k, t in enumerate(np.arange(0.0, 0.5, 0.1)):
        m.update(good, 1.0 + t)
        v = view(good, m, 1.0 + t)
        assert v.state == "off" and v.entering
        assert abs(v.dwell - k * 0.2) < 1e-9
        assert v.reason.startswith("hold still")
    m.update(good, 1.5)
    v = view(good, m, 1.5)
    assert v.state == "on" and v.reason == "" and v.dwell is None
    m.update(far, 1.6)  # within the leave limits: stays on, nothing to say
    assert view(far, m, 1.6).reason == ""


def test_thresholds_are_read_each_frame() -> None:
    m = OnTargetMonitor()
    e = errors(distance=2.5)
    m.update(e, 0.0)
    assert view(e, m).reason == "distance 2.5 mm > 2 mm"
    m.thresholds = OnTargetThresholds(distance_mm=(4.0, 6.0))  # another target's limits
    m.update(e, 0.1)
    v = view(e, m, 0.1)
    assert v.entering and v.thresholds["distance_mm"] == [4.0, 6.0]


def test_not_tracked_and_no_target_say_why() -> None:
    clock = LostClock()
    assert clock.update(missing(True, True, True), 0.0) is None
    clock.update(missing(True, False, True), 1.0)
    lost = clock.update(missing(True, False, True), 1.25)
    v = view(None, OnTargetMonitor(), 1.25, lost=lost)
    assert v.state == "not-tracked" and v.reason == "coil not seen by any camera for 0.2 s"
    assert v.to_json()["distance_mm"] is None and v.to_json()["lost"]["since_s"] == 1.0
    assert clock.update(missing(False, False, True), 1.3).reason.startswith("head and coil")
    assert clock.update(missing(False, True, False), 1.4).reason.startswith("no camera")
    v = view(None, OnTargetMonitor(), target=None)
    assert v.state == "off" and v.reason.startswith("no active target")


@given(
    st.lists(
        st.tuples(
            st.floats(0, 20),
            st.floats(0, 20),
            st.floats(-30, 30),
            st.floats(-12, 12),
            st.booleans(),
            st.booleans(),
        ),
        min_size=1,
        max_size=40,
    )
)
def test_off_always_has_a_reason(frames) -> None:
    m = OnTargetMonitor()
    for k, (d, tilt, h, gap, hit, seen) in enumerate(frames):
        e = errors(d, tilt, h, gap, hit) if seen else None
        m.update(e, 0.05 * k)
        v = view(e, m, 0.05 * k)
        assert v.state in ("on", "off", "not-tracked")
        if v.state != "on":
            assert v.reason


def test_bullseye_puts_the_handle_up_and_axis_x_handle_right() -> None:
    t = TARGET.in_head()
    up = t.handle_head
    right = np.cross(t.axis_head, up)
    stim = StimulationPoint(
        t.point_head + 0.003 * up - 0.001 * right, -t.axis_head, 0.0, 0.06, True, 0.06, None, "lh"
    )
    lean = np.radians(4.0)
    axis = np.cos(lean) * t.axis_head + np.sin(lean) * right
    T = coil_pose(t.entry_head, axis, t.handle_head)
    xy, tilt = bullseye_xy(TARGET, T, stim, None)
    assert np.allclose(xy, [-1.0, 3.0])
    assert np.allclose(tilt, [4.0, 0.0])
