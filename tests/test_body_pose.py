"""Multi-view body pose on projected corners with known truth (no renderer involved)."""

import numpy as np
import pytest

from navapp.config import BodySpec, CameraModel, TagSpec
from navapp.geometry import (
    inv_T,
    look_at_T_world_cam,
    make_T,
    project_points,
    rotation_error_deg,
    so3_exp,
    tag_corners_tag,
)
from navapp.sim.detections import visible_tag_corners
from navapp.tracking.body_pose import fuse_joint, fuse_paper, relative_pose, right_perturb
from navapp.tracking.tag_pose import estimate_tag_pose

FX = 960 / np.tan(np.radians(32.5))
K = np.array([[FX, 0, 961.0], [0, FX, 541.0], [0, 0, 1]])
DIST = np.array([0.05, -0.1, 0.0005, -0.0003, 0.02])


def _cameras() -> dict[str, CameraModel]:
    eyes = [(-0.35, 0.3, 0.15), (0.4, 0.35, 0.2), (0.1, -0.7, 0.25)]
    return {
        f"cam{i}": CameraModel(
            f"cam{i}", 1920, 1080, K, DIST, look_at_T_world_cam(e, (0, 0, 0), (0, 0, 1))
        )
        for i, e in enumerate(eyes)
    }


def _tag_on_sphere(tid: int, direction, radius=0.09, size=0.024) -> TagSpec:
    n = np.asarray(direction, float)
    n /= np.linalg.norm(n)
    up = np.array([0, 0, 1.0]) if abs(n[2]) < 0.9 else np.array([0, 1.0, 0])
    x = np.cross(up, n)
    x /= np.linalg.norm(x)
    y = np.cross(n, x)
    return TagSpec(tid, size, make_T(np.column_stack([x, y, n]), radius * n))


HEAD = BodySpec(
    "head",
    (
        _tag_on_sphere(0, (-0.6, 0.7, -0.2)),
        _tag_on_sphere(1, (0.6, 0.7, -0.2)),
        _tag_on_sphere(2, (0, 0.8, 0.5)),
        _tag_on_sphere(3, (0, -1, 0.1)),
    ),
)


def _views(body, T_world_body, cams, noise_px, rng, corrupt=None):
    views = []
    for name, cam in cams.items():
        seen = visible_tag_corners(
            cam, inv_T(cam.T_world_cam), {body.name: T_world_body}, {body.name: body},
            facing_max_deg=75, margin_px=None,
        )  # fmt: skip
        for tag, _, uv in seen:
            uv = uv + rng.normal(0, noise_px, uv.shape)
            if corrupt == (name, tag.id):
                uv = uv + np.array([6.0, -4.0])  # a misdetected / moved tag
            v = estimate_tag_pose(name, tag.id, uv, tag.size_m, K, DIST)
            if v is not None:
                views.append(v)
    return views


def _truth(rng):
    return make_T(so3_exp(rng.normal(0, 0.15, 3)), rng.normal(0, 0.02, 3))


def test_joint_fusion_is_accurate_and_beats_paper():
    rng = np.random.default_rng(3)
    cams = _cameras()
    joint_err, paper_err = [], []
    for _ in range(20):
        T = _truth(rng)
        views = _views(HEAD, T, cams, 0.1, rng)
        j = fuse_joint(HEAD, views, cams)
        p = fuse_paper(HEAD, views, cams)
        joint_err.append(np.linalg.norm(j.T_world_body[:3, 3] - T[:3, 3]))
        paper_err.append(np.linalg.norm(p.T_world_body[:3, 3] - T[:3, 3]))
        assert rotation_error_deg(j.T_world_body[:3, :3], T[:3, :3]) < 0.1
    assert np.median(joint_err) < 0.2e-3  # 0.1 px corners, 24 mm tags at 0.5 m
    assert np.median(joint_err) < 0.5 * np.median(paper_err)


def test_inconsistent_view_is_rejected_and_reported():
    rng = np.random.default_rng(4)
    cams = _cameras()
    T = _truth(rng)
    clean = _views(HEAD, T, cams, 0.05, rng)
    bad = (clean[0].camera, clean[0].tag_id)
    views = _views(HEAD, T, cams, 0.05, rng, corrupt=bad)
    pose = fuse_joint(HEAD, views, cams)
    assert [(c, t) for c, t, _ in pose.rejected] == [bad]
    assert np.linalg.norm(pose.T_world_body[:3, 3] - T[:3, 3]) < 0.3e-3
    assert pose.residual_px < 0.2


def test_covariance_matches_scatter():
    """The reported sigma must be honest: within a factor ~1.6 of the observed scatter."""
    rng = np.random.default_rng(5)
    cams = _cameras()
    T = _truth(rng)
    errs, sig = [], []
    for _ in range(60):
        pose = fuse_joint(HEAD, _views(HEAD, T, cams, 0.2, rng), cams)
        d = np.linalg.solve(T, pose.T_world_body)
        errs.append(d[:3, 3])
        sig.append(pose.sigma_translation_mm / 1000)
    observed = np.sqrt(np.mean(np.sum(np.square(errs), axis=1)))
    assert 1 / 1.6 < np.median(sig) / observed < 1.6


def test_single_view_ambiguity_settled_by_prior():
    """One small tilted tag, noisy corners: IPPE's two branches are mirror images of
    each other about the line of sight and often swap order; the previous pose picks."""
    rng = np.random.default_rng(6)
    cams = {"cam0": _cameras()["cam0"]}
    body = BodySpec("coil", (TagSpec(7, 0.03, np.eye(4)),))
    T_cam_tag = make_T(so3_exp(np.array([np.pi + 0.35, 0.0, 0.0])), [0.0, 0.0, 0.6])
    T = cams["cam0"].T_world_cam @ T_cam_tag
    swapped = 0
    for _ in range(40):
        views = _views(body, T, cams, 0.6, rng)
        best_is_wrong = rotation_error_deg(views[0].T_cam_tag[:3, :3], T_cam_tag[:3, :3]) > 15
        swapped += best_is_wrong
        pose = fuse_joint(body, views, cams, T_prior=right_perturb(T, rng.normal(0, 0.01, 6)))
        assert rotation_error_deg(pose.T_world_body[:3, :3], T[:3, :3]) < 15
    assert swapped > 0  # the case really arose


def test_of_two_disagreeing_views_the_self_consistent_one_stays():
    """A coil tag seen by two cameras, one at 68 deg with a corner read 10 px off (the tag
    partly hidden). Each single-view fit explains the other badly, the oblique one's
    worse; the view whose own corners fit a square is the one to keep."""
    rng = np.random.default_rng(5)
    body = BodySpec("coil", (TagSpec(4, 0.03, np.eye(4)),))
    cams, views = {}, []
    for name, tilt_deg, azimuth_deg, shift in (("a", 45, 0, 0.0), ("b", 68, 150, 8.0)):
        a, z = np.radians(tilt_deg), np.radians(azimuth_deg)
        eye = 0.5 * np.array([np.sin(a) * np.cos(z), np.sin(a) * np.sin(z), np.cos(a)])
        cam = CameraModel(name, 1920, 1080, K, DIST, look_at_T_world_cam(eye, (0, 0, 0), (0, 0, 1)))
        cams[name] = cam
        uv = project_points(K, DIST, inv_T(cam.T_world_cam), tag_corners_tag(0.03))
        uv = uv + rng.normal(0, 0.05, uv.shape)
        uv[0, 0] += shift
        views.append(estimate_tag_pose(name, 4, uv, 0.03, K, DIST))
    pose = fuse_joint(body, views, cams)
    assert pose.cameras == ("a",) and [r[0] for r in pose.rejected] == ["b"]
    assert np.linalg.norm(pose.T_world_body[:3, 3]) < 1e-3  # keeping b: about 6 mm off


def test_relative_pose_covariance_adds_up():
    rng = np.random.default_rng(7)
    cams = _cameras()
    T = _truth(rng)
    a = fuse_joint(HEAD, _views(HEAD, T, cams, 0.1, rng), cams)
    b = fuse_joint(HEAD, _views(HEAD, T, cams, 0.1, rng), cams)
    T_ab, cov = relative_pose(a, b)
    assert np.linalg.norm(T_ab[:3, 3]) < 1e-3
    # Two independent, equally good estimates: the relative pose is ~sqrt(2) as uncertain.
    ratio = np.sqrt(np.trace(cov[3:, 3:]) / np.trace(a.cov[3:, 3:]))
    assert ratio == pytest.approx(np.sqrt(2), rel=0.35)


def test_no_views_is_none():
    assert fuse_joint(HEAD, [], _cameras()) is None
    assert fuse_paper(HEAD, [], _cameras()) is None
