"""Property tests of the SE(3) and camera conventions (geometry.py)."""

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from navapp.geometry import (
    R_from_quat_wxyz,
    T_to_rvec_tvec,
    average_rotations,
    distort_normalized,
    inv_T,
    look_at_T_world_cam,
    make_T,
    pose_sigma_mm_deg,
    project_cam_points_with_jacobian,
    project_points,
    quat_wxyz_from_R,
    rotation_error_deg,
    rvec_tvec_to_T,
    so3_exp,
    so3_exp_batch,
    so3_log,
    tag_corners_tag,
    transform_points,
    undistort_pixels,
)

finite = st.floats(-1.0, 1.0, allow_nan=False, allow_infinity=False)
vec3 = st.tuples(finite, finite, finite).map(np.array)
rotvec = st.tuples(finite, finite, finite).map(lambda v: np.array(v) * 3.0)


def rigid(w: np.ndarray, t: np.ndarray) -> np.ndarray:
    return make_T(so3_exp(w), t)


@given(rotvec, vec3)
def test_inverse_is_two_sided(w, t):
    T = rigid(w, t)
    np.testing.assert_allclose(T @ inv_T(T), np.eye(4), atol=1e-12)
    np.testing.assert_allclose(inv_T(T) @ T, np.eye(4), atol=1e-12)


@given(rotvec, vec3, rotvec, vec3, vec3)
def test_composition_cancels_inner_frames(w1, t1, w2, t2, p_c):
    T_a_b, T_b_c = rigid(w1, t1), rigid(w2, t2)
    p_a = transform_points(T_a_b, transform_points(T_b_c, p_c))
    np.testing.assert_allclose(transform_points(T_a_b @ T_b_c, p_c), p_a, atol=1e-12)
    # T_head_coil = inv(T_world_head) @ T_world_coil maps coil points into the head frame.
    T_world_head, T_world_coil = T_a_b, T_a_b @ T_b_c
    T_head_coil = inv_T(T_world_head) @ T_world_coil
    np.testing.assert_allclose(T_head_coil, T_b_c, atol=1e-12)


@given(rotvec, vec3)
def test_rvec_tvec_round_trip_matches_opencv(w, t):
    T = rigid(w, t)
    r, tv = T_to_rvec_tvec(T)
    np.testing.assert_allclose(rvec_tvec_to_T(r, tv), T, atol=1e-9)
    R_cv, _ = cv2.Rodrigues(r)
    np.testing.assert_allclose(R_cv, T[:3, :3], atol=1e-9)


@given(rotvec)
def test_so3_log_inverts_exp(w):
    angle = np.linalg.norm(w)
    if angle > np.pi - 1e-3:  # the log is unique only below pi
        w = w / angle * (np.pi - 1e-3)
    np.testing.assert_allclose(so3_log(so3_exp(w)), w, atol=1e-7)


@given(st.lists(rotvec, min_size=1, max_size=5))
def test_so3_exp_batch_is_so3_exp_of_each(ws):
    ws = [*ws, np.zeros(3), np.full(3, 1e-12)]  # and the small-angle branch
    R = so3_exp_batch(np.array(ws))
    for w, R_i in zip(ws, R, strict=True):
        np.testing.assert_allclose(R_i, so3_exp(w), atol=1e-12)


@given(rotvec)
def test_quaternion_round_trip_and_sign(w):
    R = so3_exp(w)
    q = quat_wxyz_from_R(R)
    assert q[0] >= 0 and abs(np.linalg.norm(q) - 1) < 1e-12
    np.testing.assert_allclose(R_from_quat_wxyz(q), R, atol=1e-9)


def test_quaternion_order_is_wxyz():
    # 90 degrees about +z: w = cos 45, z = sin 45.
    q = quat_wxyz_from_R(so3_exp(np.array([0, 0, np.pi / 2])))
    np.testing.assert_allclose(q, [np.sqrt(0.5), 0, 0, np.sqrt(0.5)], atol=1e-12)


@settings(max_examples=50)
@given(rotvec, st.lists(st.tuples(finite, finite, finite).map(np.array), min_size=3, max_size=6))
def test_average_of_close_rotations_is_close_to_each(w, jitters):
    R0 = so3_exp(w)
    Rs = [R0 @ so3_exp(0.01 * j) for j in jitters]
    Rm = average_rotations(np.array(Rs))
    assert rotation_error_deg(Rm, R0) < 1.0


def test_tag_corners_are_opencv_order():
    c = tag_corners_tag(0.024)
    np.testing.assert_allclose(
        c[:, :2], [[-0.012, 0.012], [0.012, 0.012], [0.012, -0.012], [-0.012, -0.012]]
    )
    # Seen from the front (camera on +z looking down -z), the order runs clockwise in the image.
    T_cam_tag = make_T(np.diag([1.0, -1.0, -1.0]), [0, 0, 0.5])
    uv = project_points(
        np.array([[1000, 0, 500], [0, 1000, 500], [0, 0, 1.0]]), np.zeros(5), T_cam_tag, c
    )
    assert uv[0, 0] < uv[1, 0] and uv[0, 1] < uv[3, 1]  # TL left of TR, TL above BL


@settings(max_examples=30)
@given(rotvec, st.tuples(st.floats(-0.1, 0.1), st.floats(-0.1, 0.1), st.floats(0.3, 1.0)))
def test_projection_matches_opencv_with_distortion(w, t):
    K = np.array([[1507.0, 0.0, 963.2], [0, 1505.0, 538.7], [0, 0, 1]])
    dist = np.array([0.08, -0.21, 0.0012, -0.0007, 0.09])
    T_cam_obj = rigid(w * 0.3, np.array(t))
    pts = np.random.default_rng(0).uniform(-0.05, 0.05, (20, 3))
    ours = project_points(K, dist, T_cam_obj, pts)
    r, tv = T_to_rvec_tvec(T_cam_obj)
    cv, _ = cv2.projectPoints(pts, r, tv, K, dist)
    np.testing.assert_allclose(ours, cv.reshape(-1, 2), atol=1e-6)


# Every length OpenCV takes; tilt terms (the last two of 14) stay zero, as navapp requires.
lens = st.sampled_from([0, 4, 5, 8, 12, 14]).flatmap(
    lambda k: st.lists(st.floats(-0.2, 0.2), min_size=k, max_size=k).map(
        lambda d: np.array(d[:12] + [0.0] * (k - 12) if k > 12 else d, dtype=float)
    )
)


@settings(max_examples=60, deadline=None)
@given(lens, st.integers(0, 2**31 - 1))
def test_lens_polynomial_matches_opencv_for_every_lens_length(dist, seed):
    rng = np.random.default_rng(seed)
    K = np.array([[rng.uniform(400, 2000), 0, rng.uniform(300, 1000)], [0, 0, 0], [0, 0, 1]])
    K[1, 1], K[1, 2] = K[0, 0] * rng.uniform(0.98, 1.02), rng.uniform(200, 600)
    p_cam = np.column_stack([rng.uniform(-0.5, 0.5, (30, 2)), np.ones(30)]) * rng.uniform(
        0.2, 2.0, (30, 1)
    )
    ours = project_points(K, dist, np.eye(4), p_cam)
    cv, _ = cv2.projectPoints(p_cam, np.zeros(3), np.zeros(3), K, dist if len(dist) else None)
    np.testing.assert_allclose(ours, cv.reshape(-1, 2), atol=1e-7)


@settings(max_examples=40, deadline=None)
@given(lens, st.integers(0, 2**31 - 1))
def test_projection_jacobian_matches_opencv_differences(dist, seed):
    """The analytic d(pixel)/d(p_cam) against central differences of cv2.projectPoints."""
    rng = np.random.default_rng(seed)
    K = np.array([[900.0, 0, 640], [0, 905.0, 360], [0, 0, 1]])
    p_cam = np.column_stack([rng.uniform(-0.4, 0.4, (12, 2)), np.ones(12)]) * 0.5
    uv, J = project_cam_points_with_jacobian(
        K[0, 0], K[1, 1], K[0, 2], K[1, 2], np.tile(dist, (12, 1)), p_cam
    )
    d = dist if len(dist) else None
    cv, _ = cv2.projectPoints(p_cam, np.zeros(3), np.zeros(3), K, d)
    np.testing.assert_allclose(uv, cv.reshape(-1, 2), atol=1e-7)
    h = 1e-6
    for j in range(3):
        e = np.zeros(3)
        e[j] = h
        plus, _ = cv2.projectPoints(p_cam + e, np.zeros(3), np.zeros(3), K, d)
        minus, _ = cv2.projectPoints(p_cam - e, np.zeros(3), np.zeros(3), K, d)
        numeric = (plus - minus).reshape(-1, 2) / (2 * h)
        np.testing.assert_allclose(J[:, :, j], numeric, rtol=1e-5, atol=1e-3)


def test_lens_per_point_equals_lens_per_camera():
    """Points of two cameras in one pass give what each camera's own lens gives."""
    rng = np.random.default_rng(3)
    xy = rng.uniform(-0.5, 0.5, (2, 6, 2))  # (batch, point, xy)
    lens_a = np.array([0.1, -0.2, 0.001, 0.002, 0.05])
    lens_b = np.array([-0.05, 0.1, 0.0, -0.001, 0.0, 0.01, 0.02, -0.01])
    per_point = np.zeros((6, 14))
    per_point[:3, :5], per_point[3:, :8] = lens_a, lens_b
    both = distort_normalized(xy, per_point)
    np.testing.assert_allclose(both[:, :3], distort_normalized(xy[:, :3], lens_a), atol=1e-15)
    np.testing.assert_allclose(both[:, 3:], distort_normalized(xy[:, 3:], lens_b), atol=1e-15)


def test_tilted_sensor_is_refused():
    with pytest.raises(ValueError, match="tilted"):
        distort_normalized(np.zeros((1, 2)), np.r_[np.zeros(12), 0.01, 0.0])


@settings(max_examples=30)
@given(st.lists(st.floats(1e-6, 1e-2), min_size=6, max_size=6), st.integers(0, 2**31 - 1))
def test_pose_sigmas_are_root_traces_in_mm_and_deg(sd, seed):
    """A diagonal covariance in its own axes, then rotated: the sigmas are invariant."""
    sd = np.array(sd)
    Q = np.linalg.qr(np.random.default_rng(seed).normal(size=(3, 3)))[0]
    R6 = np.kron(np.eye(2), Q)
    cov = R6 @ np.diag(sd**2) @ R6.T
    t_mm, r_deg = pose_sigma_mm_deg(cov)
    assert t_mm == pytest.approx(1000 * np.linalg.norm(sd[3:]), rel=1e-9)
    assert r_deg == pytest.approx(np.degrees(np.linalg.norm(sd[:3])), rel=1e-9)


def test_pose_sigmas_read_round_off_below_zero_as_zero():
    assert pose_sigma_mm_deg(-1e-20 * np.eye(6)) == (0.0, 0.0)


def test_undistort_inverts_projection():
    K = np.array([[1507.0, 0, 963.2], [0, 1507.0, 538.7], [0, 0, 1]])
    dist = np.array([0.08, -0.21, 0.0012, -0.0007, 0.09])
    xy = np.random.default_rng(1).uniform(-0.5, 0.5, (50, 2))
    p = np.column_stack([xy, np.ones(50)])
    uv = project_points(K, dist, np.eye(4), p)
    np.testing.assert_allclose(undistort_pixels(K, dist, uv), xy, atol=1e-9)


def test_look_at_points_optical_axis_at_target():
    T = look_at_T_world_cam([0.5, -0.4, 0.3], [0, 0, 0.1], [0, 0, 1])
    p_cam = transform_points(inv_T(T), np.array([0, 0, 0.1]))
    assert abs(p_cam[0]) < 1e-12 and abs(p_cam[1]) < 1e-12 and p_cam[2] > 0
    # World up appears as image up (negative y).
    up_cam = inv_T(T)[:3, :3] @ np.array([0, 0, 1.0])
    assert up_cam[1] < 0
