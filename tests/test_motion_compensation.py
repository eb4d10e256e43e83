"""Free-running cameras: views propagated by each body's motion to the frame set's time.

The corners are projected (no image) from the true poses at each camera's own capture
time and, under the rolling shutter, at the time the tag's centre row was exposed; the
fused coil in the head is compared with the truth at the frame set's time."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from navapp.geometry import inv_T, transform_points
from navapp.sim import SimScene
from navapp.sim.detections import rolling_shutter_result
from navapp.tracking.body_pose import BodyPose
from navapp.tracking.motion import BodyMotion, placements, view_offsets_s
from navapp.tracking.tracker import Tracker

POINT_20MM = np.array([0.0, 0.0, 0.02])


@pytest.fixture(scope="module")
def scene():
    with SimScene("unsync", 1, image_scale=0.5) as sc:
        yield sc


def _errors_mm(scene, frames, compensate: bool) -> list[float]:
    rig = scene.rig
    if not compensate:  # today's fusion: every view as if taken at the frame set's time
        rig = replace(rig, cameras=tuple(replace(c, row_time_s=0.0) for c in rig.cameras))
    tracker = Tracker(rig, "apriltag", "joint")
    rng = np.random.default_rng(7)
    errs = []
    for f in frames:
        times = scene.camera_times_s(f)
        cams = {
            c.name: rolling_shutter_result(c, scene.poses_at, scene.rig.bodies, times[c.name], rng)
            for c in scene.rig.cameras
        }
        ts = scene.state(f).timestamp_s
        res = tracker.fuse(f, ts, cams, times if compensate else None)
        T_wh, T_wc = res.T_world("head"), res.T_world("coil")
        assert T_wh is not None and T_wc is not None
        est = transform_points(inv_T(T_wh) @ T_wc, POINT_20MM)
        true = transform_points(scene.state(f).T_head_coil, POINT_20MM)
        errs.append(1000 * float(np.linalg.norm(est - true)))
    return errs


def test_compensation_reduces_the_error_in_motion(scene):
    # Frames 15-45: the first move (C3 to F3, 54 mm in 1 s); the first 5 build the history.
    frames = range(15, 42)
    speeds = []
    for f in frames[5:]:
        a, b = scene.state(f - 1), scene.state(f + 1)
        d = transform_points(b.T_head_coil, POINT_20MM) - transform_points(
            a.T_head_coil, POINT_20MM
        )
        speeds.append(1000 * np.linalg.norm(d) / (b.timestamp_s - a.timestamp_s))
    assert min(speeds) > 20.0  # in motion throughout
    plain = _errors_mm(scene, frames, compensate=False)
    comp = _errors_mm(scene, frames, compensate=True)
    # No history yet: the first frame is fitted exactly as without compensation.
    assert comp[0] == pytest.approx(plain[0], abs=1e-9)
    plain, comp = plain[5:], comp[5:]
    # Uncompensated, the views disagree by speed x offset (~0.5-2 mm); propagated, what is
    # left is the velocity's lag in the acceleration and a single view's depth noise
    # (here 0.87 / 1.89 mm median / p95 without, 0.32 / 0.93 mm with).
    assert np.median(plain) > 0.5
    assert np.median(comp) < 0.5 * np.median(plain)
    assert np.percentile(comp, 95) < 0.65 * np.percentile(plain, 95)


def test_no_offsets_or_no_velocity_leave_the_fit_alone(scene):
    cam = scene.rig.cameras[0]
    rng = np.random.default_rng(3)
    views = list(rolling_shutter_result(cam, scene.poses_at, scene.rig.bodies, 0.5, rng).views)
    tags = [
        next(t for b in scene.rig.bodies.values() for t in b.tags if t.id == v.tag_id)
        for v in views
    ]
    synced = {c.name: 0.5 for c in scene.rig.cameras}
    offsets = view_offsets_s(views, {cam.name: cam}, 0.5, synced)
    assert np.all(offsets > 0)  # the rolling shutter alone delays every corner
    np.testing.assert_allclose(
        offsets[:, 0], cam.row_time_s * np.array([v.corners_px[0, 1] for v in views])
    )
    assert placements(tags, np.zeros_like(offsets), np.ones(6)) is None
    assert placements(tags, offsets, None) is None


def _pose(T: np.ndarray, sigma_m: float) -> BodyPose:
    cov = np.diag([(sigma_m / 0.1) ** 2] * 3 + [sigma_m**2] * 3)  # sigma_m over 10 cm
    return BodyPose("coil", T, cov, 0.1, ("cam0",), (4,), 1, (), "joint")


def test_the_filtered_twist_follows_motion_and_is_none_when_still():
    rng = np.random.default_rng(0)
    still, moving = BodyMotion(), BodyMotion()
    assert still.twist_at(0.0) is None  # nothing known: the first frame is fitted as before
    moved = []
    for k in range(60):
        T = np.eye(4)
        T[:3, 3] = rng.normal(0.0, 0.1e-3, 3)  # 0.1 mm of noise, no motion
        still.add(k / 30, _pose(T, 0.1e-3))
        if k >= 10:
            moved.append(still.twist_at((k + 1) / 30) is not None)
        T = np.eye(4)
        T[:3, 3] = [0.08 * k / 30, 0.0, 0.0]  # 80 mm/s
        T[:3, 3] += rng.normal(0.0, 0.1e-3, 3)
        moving.add(k / 30, _pose(T, 0.1e-3))
    # The filtered twist of a still body scatters by ~5 mm/s (0.1 mm at 30 frames/s): it
    # is not taken for motion (the 99 % test: about one frame in a hundred).
    assert sum(moved) <= 2
    np.testing.assert_allclose(moving.twist_at(2.0)[3:], [0.08, 0.0, 0.0], atol=1e-2)
    moving.add(2.0, None)  # lost for a moment: its motion is kept...
    np.testing.assert_allclose(moving.twist_at(2.1)[3:], [0.08, 0.0, 0.0], atol=1e-2)
    assert moving.twist_at(2.5) is None  # ...but not for long
