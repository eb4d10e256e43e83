"""The coil pose at a trigger's time (navapp/pose_history.py): interpolated between the two
frames around it along a known motion, never extrapolated, None where the coil was lost."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from navapp.geometry import make_T, rotation_angle_rad, so3_exp
from navapp.pose_history import PoseHistory, PoseSample, interpolate_pose, pose_at

unit = st.floats(0.0, 1.0, allow_nan=False)
small = st.floats(-1.0, 1.0, allow_nan=False)
rotvec = st.tuples(small, small, small).map(lambda v: 1.2 * np.array(v))
vec3 = st.tuples(small, small, small).map(lambda v: 0.1 * np.array(v))


def cov(scale: float) -> np.ndarray:
    return np.eye(6) * scale


@settings(max_examples=60)
@given(rotvec, vec3, rotvec, vec3, unit)
def test_constant_motion_is_recovered_between_two_frames(w0, p0, w, v, s) -> None:
    """A coil turning at a constant rate about a fixed axis and sliding at a constant
    velocity: the pose at a fraction s of the way is exactly that motion at s."""
    R0 = so3_exp(w0)
    a = PoseSample(10.0, make_T(R0, p0), cov(1.0), True)
    b = PoseSample(10.04, make_T(R0 @ so3_exp(w), p0 + v), cov(2.0), False)
    got = interpolate_pose(a, b, 10.0 + 0.04 * s)
    assert got.time_s == pytest.approx(10.0 + 0.04 * s)
    assert np.allclose(got.T_head_coil, make_T(R0 @ so3_exp(s * w), p0 + s * v), atol=1e-9)
    R = got.T_head_coil[:3, :3]
    assert np.allclose(R.T @ R, np.eye(3), atol=1e-9) and np.linalg.det(R) == pytest.approx(1.0)
    nearer = a if s <= 0.5 else b
    assert got.cov_head_coil is nearer.cov_head_coil and got.on_target is nearer.on_target


@settings(max_examples=40)
@given(rotvec, vec3, rotvec, vec3, unit)
def test_the_rotation_turns_at_a_constant_rate_along_the_shorter_arc(w0, p0, w, v, s) -> None:
    a = PoseSample(0.0, make_T(so3_exp(w0), p0), None)
    b = PoseSample(1.0, make_T(so3_exp(w0) @ so3_exp(w), p0 + v), None)
    mid = interpolate_pose(a, b, s).T_head_coil[:3, :3]
    whole = rotation_angle_rad(so3_exp(w))
    # abs 1e-6: the angle from a trace (arccos near 1) is only that precise near zero
    assert rotation_angle_rad(so3_exp(w0).T @ mid) == pytest.approx(s * whole, abs=1e-6)


def moving_history(n: int = 10, dt: float = 1 / 30) -> list[PoseSample]:
    """A coil moving along x at 0.3 m/s and turning about z at 1 rad/s, 30 frames a second."""
    return [
        PoseSample(5.0 + i * dt, make_T(so3_exp([0, 0, i * dt]), [0.3 * i * dt, 0, 0]), cov(i))
        for i in range(n)
    ]


def test_pose_at_a_trigger_between_frames_follows_the_motion() -> None:
    frames = moving_history()
    t = 5.0 + 4.25 / 30  # a quarter of the way from frame 4 to frame 5
    got = pose_at(frames, t)
    assert got is not None and got.time_s == pytest.approx(t)
    assert got.T_head_coil[0, 3] == pytest.approx(0.3 * 4.25 / 30)
    assert np.allclose(got.T_head_coil[:3, :3], so3_exp([0, 0, 4.25 / 30]))
    assert got.cov_head_coil is frames[4].cov_head_coil
    assert pose_at(frames, frames[7].time_s) is frames[7]


def test_no_pose_outside_the_history_across_a_gap_or_beside_a_lost_coil() -> None:
    frames = moving_history()
    assert pose_at(frames, frames[0].time_s - 1e-3) is None  # before the first frame
    assert pose_at(frames, frames[-1].time_s + 1e-3) is None  # no extrapolation
    assert pose_at([], 5.0) is None
    lost = [*frames[:3], PoseSample(frames[3].time_s, None, None), *frames[4:]]
    assert pose_at(lost, (frames[2].time_s + frames[3].time_s) / 2) is None
    assert pose_at(lost, (frames[3].time_s + frames[4].time_s) / 2) is None
    assert pose_at(lost, frames[3].time_s) is None
    assert pose_at(lost, (frames[5].time_s + frames[6].time_s) / 2) is not None
    gap = [frames[0], PoseSample(frames[0].time_s + 0.3, frames[1].T_head_coil, None)]
    assert pose_at(gap, frames[0].time_s + 0.1, max_gap_s=0.25) is None
    assert pose_at(gap, frames[0].time_s + 0.1, max_gap_s=0.5) is not None


def test_the_history_keeps_its_last_seconds_in_time_order() -> None:
    h = PoseHistory(span_s=0.5)
    assert h.latest_s is None and h.at(5.0) is None
    for f in moving_history(60):
        h.add(f)
    assert h.latest_s == pytest.approx(5.0 + 59 / 30)
    assert h.at(5.0 + 10.5 / 30) is None  # dropped: older than half a second
    assert h.at(5.0 + 55.5 / 30) is not None
    h.add(PoseSample(1.0, np.eye(4), None))  # a restarted source: its clock went back
    assert h.latest_s == 1.0 and h.at(5.0 + 55.5 / 30) is None
