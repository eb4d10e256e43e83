"""The sliding-window fit of pose and twist (``tracking/window.py``) on free-running cameras.

The bodies move with a constant twist (the window's own model, so what is left is the
corner noise); each camera captures at its own offset and exposes its rows one after
another, every corner projected from the pose at its own row's time."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from navapp.geometry import make_T, so3_exp
from navapp.sim import SimScene
from navapp.sim.detections import rolling_shutter_result
from navapp.tracking.body_pose import fuse_joint
from navapp.tracking.motion import view_offsets_s
from navapp.tracking.tracker import Tracker
from navapp.tracking.window import BodyWindow

POINT_20MM = np.array([0.0, 0.0, 0.02])
FPS = 30.0
OFFSETS_S = (0.017, 0.0, 0.028)  # each camera's capture time after the frame set's
# The coil at ~80 mm/s and 40 deg/s; the head swaying at 10 mm/s.
TWIST_COIL = np.array([0.3, -0.5, 0.2, 0.06, -0.04, 0.03])
TWIST_HEAD = np.array([0.0, 0.05, 0.0, 0.01, 0.0, 0.0])


@pytest.fixture(scope="module")
def scene():
    with SimScene("unsync", 1, image_scale=0.5) as sc:
        yield sc


def _moved(T0: np.ndarray, twist: np.ndarray, dt: float) -> np.ndarray:
    return T0 @ make_T(so3_exp(twist[:3] * dt), twist[3:] * dt)


class ConstantTwist:
    """Head and coil from the scene's poses at 2 s, each moving with a constant twist."""

    def __init__(self, scene, twists: dict[str, np.ndarray]):
        self.T0 = scene.poses_at(2.0)  # the coil seen by cam0 and cam1
        self.twists = twists

    def poses(self, t_s: float) -> dict[str, np.ndarray]:
        return {b: _moved(T, self.twists.get(b, np.zeros(6)), t_s) for b, T in self.T0.items()}


def _frame(rig, motion, k: int, rng, offsets_s=OFFSETS_S):
    """Frame set ``k``: its time, each camera's capture time and its views."""
    t_ref = k / FPS
    times = {c.name: t_ref + off for c, off in zip(rig.cameras, offsets_s, strict=True)}
    cams = {
        c.name: rolling_shutter_result(c, motion.poses, rig.bodies, times[c.name], rng)
        for c in rig.cameras
    }
    return t_ref, times, cams


def _point_error_mm(T_est: np.ndarray, T_true: np.ndarray) -> float:
    d = (T_est @ np.append(POINT_20MM, 1.0))[:3] - (T_true @ np.append(POINT_20MM, 1.0))[:3]
    return 1000 * float(np.linalg.norm(d))


def _point_velocity(T_world_coil: np.ndarray, twist: np.ndarray) -> np.ndarray:
    """World velocity (m/s) of the +20 mm point of a coil moving with ``twist``."""
    return T_world_coil[:3, :3] @ (np.cross(twist[:3], POINT_20MM) + twist[3:])


def _coil_views(rig, cams) -> list:
    coil_ids = {t.id for t in rig.bodies["coil"].tags}
    return [v for r in cams.values() for v in r.views if v.tag_id in coil_ids]


def test_pose_and_twist_at_the_reference_time_match_the_truth(scene):
    rig = scene.rig
    assert all(c.row_time_s > 0 for c in rig.cameras)  # rolling shutters
    motion = ConstantTwist(scene, {"coil": TWIST_COIL, "head": TWIST_HEAD})
    cameras = {c.name: c for c in rig.cameras}
    spec = rig.bodies["coil"]
    window = BodyWindow()
    rng = np.random.default_rng(11)
    for k in range(6):
        t_ref, times, cams = _frame(rig, motion, k, rng)
        views = _coil_views(rig, cams)
        assert views
        offsets = view_offsets_s(views, cameras, t_ref, times)
        assert offsets.max() > 0.01  # views 10-40 ms after the frame set's time
        plain = fuse_joint(spec, views, cameras)
        pose, twist = window.update(spec, views, cameras, t_ref, offsets, plain, None)
        T_true = motion.poses(t_ref)["coil"]
        # Fitted as if simultaneous, the views are off by speed x offset (~1-2 mm).
        assert _point_error_mm(plain.T_world_body, T_true) > 0.5
        if k == 0:
            continue  # a body just found: the first frame set's views alone
        # From the second frame set on (a body found again mid-move has its velocity
        # after two frame sets): the twist is measured from the images, and the pose at
        # the frame set's time is as good as synchronized views' (~0.05 mm).
        assert twist is not None
        v_est = _point_velocity(pose.T_world_body, twist)
        v_true = _point_velocity(T_true, TWIST_COIL)
        assert 1000 * np.linalg.norm(v_est - v_true) < 12.0  # mm/s, of ~90 mm/s
        # One 30 mm tag's angle is good to ~0.05 deg a view: the rate to a few deg/s.
        np.testing.assert_allclose(twist[:3], TWIST_COIL[:3], atol=0.15)
        assert _point_error_mm(pose.T_world_body, T_true) < 0.15
        assert pose.sigma_translation_mm < 1.0


def test_a_body_found_mid_move_is_tracked_from_its_second_frame_set(scene):
    rig = scene.rig
    motion = ConstantTwist(scene, {"coil": TWIST_COIL})
    cameras = {c.name: c for c in rig.cameras}
    tracker = Tracker(rig, "apriltag", "joint")  # no history: as if just found again
    rng = np.random.default_rng(5)
    for k in range(4):
        t_ref, times, cams = _frame(rig, motion, k, rng)
        res = tracker.fuse(k, t_ref, cams, times)
        T_true = motion.poses(t_ref)["coil"]
        plain = fuse_joint(rig.bodies["coil"], _coil_views(rig, cams), cameras)
        assert _point_error_mm(plain.T_world_body, T_true) > 0.5  # the views as simultaneous
        T_wc = res.T_world("coil")
        assert T_wc is not None
        if k >= 1:  # the second frame set: its velocity from the images
            assert _point_error_mm(T_wc, T_true) < 0.15


def test_synchronized_views_are_fitted_as_before(scene):
    rig = replace(scene.rig, cameras=tuple(replace(c, row_time_s=0.0) for c in scene.rig.cameras))
    motion = ConstantTwist(scene, {"coil": TWIST_COIL, "head": TWIST_HEAD})
    cameras = {c.name: c for c in rig.cameras}
    tracker = Tracker(rig, "apriltag", "joint")
    rng = np.random.default_rng(2)
    prior = None
    for k in range(4):
        t_ref, times, cams = _frame(rig, motion, k, rng, offsets_s=(0.0, 0.0, 0.0))
        res = tracker.fuse(k, t_ref, cams, times)
        plain = fuse_joint(rig.bodies["coil"], _coil_views(rig, cams), cameras, prior)
        np.testing.assert_allclose(res.T_world("coil"), plain.T_world_body, atol=1e-12)
        prior = plain.T_world_body
    assert all(len(w._past) == 0 for w in tracker.windows.values())  # never fed


def test_a_still_body_keeps_its_per_frame_fit(scene):
    rig = scene.rig
    motion = ConstantTwist(scene, {})
    cameras = {c.name: c for c in rig.cameras}
    spec = rig.bodies["coil"]
    window = BodyWindow()
    rng = np.random.default_rng(3)
    moved = 0
    for k in range(30):
        t_ref, times, cams = _frame(rig, motion, k, rng)
        views = _coil_views(rig, cams)
        plain = fuse_joint(spec, views, cameras)
        offsets = view_offsets_s(views, cameras, t_ref, times)
        pose, twist = window.update(spec, views, cameras, t_ref, offsets, plain, None)
        moved += twist is not None
        assert (pose is plain) == (twist is None)
    # The 99 % test: a still body's noise is taken for motion about once in a hundred.
    assert moved <= 2
