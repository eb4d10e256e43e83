"""SE(3) and camera conventions of navapp, written down once (see docs/design.md).

- ``T_a_b`` is a 4x4 homogeneous transform mapping points in frame b to frame a.
- Metres and radians everywhere in code.
- Camera frame: OpenCV (x right, y down, z forward); pixel centres at integers.
- Tag frame: origin at the centre, x right and y up the printed image, z out of
  the printed face; corners in OpenCV's order (see ``tag_corners_tag``).
- Quaternions name their order: ``wxyz`` here unless a name says otherwise.
"""

from __future__ import annotations

import cv2
import numpy as np

Array = np.ndarray


def make_T(R: Array, t: Array) -> Array:
    """4x4 transform from a 3x3 rotation and a translation."""
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = np.asarray(t, dtype=float).reshape(3)
    return T


def inv_T(T: Array) -> Array:
    """Inverse of a rigid transform, without a general matrix inverse."""
    R = T[:3, :3]
    t = T[:3, 3]
    out = np.eye(4)
    out[:3, :3] = R.T
    out[:3, 3] = -R.T @ t
    return out


def transform_points(T: Array, p: Array) -> Array:
    """Apply ``T`` to points of shape (..., 3)."""
    p = np.asarray(p, dtype=float)
    return p @ T[:3, :3].T + T[:3, 3]


def transform_vectors(T: Array, v: Array) -> Array:
    """Rotate direction vectors of shape (..., 3) by ``T`` (no translation)."""
    return np.asarray(v, dtype=float) @ T[:3, :3].T


def skew(w: Array) -> Array:
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def so3_exp(w: Array) -> Array:
    """Rotation matrix of the rotation vector ``w`` (axis * angle, radians)."""
    w = np.asarray(w, dtype=float).reshape(3)
    theta = float(np.linalg.norm(w))
    K = skew(w)
    if theta < 1e-9:
        return np.eye(3) + K + 0.5 * K @ K
    return np.eye(3) + np.sin(theta) / theta * K + (1.0 - np.cos(theta)) / theta**2 * K @ K


def so3_exp_batch(w: Array) -> Array:
    """Rotation matrices (n, 3, 3) of rotation vectors (n, 3), as ``so3_exp`` each (second
    order Taylor terms below 1e-6 rad, where the closed form loses its digits)."""
    w = np.asarray(w, dtype=float).reshape(-1, 3)
    theta2 = np.sum(w * w, axis=1)
    theta = np.sqrt(theta2)
    small = theta < 1e-6
    th = np.where(small, 1.0, theta)
    a = np.where(small, 1.0 - theta2 / 6.0, np.sin(th) / th)
    b = np.where(small, 0.5 - theta2 / 24.0, (1.0 - np.cos(th)) / (th * th))
    K = np.zeros((len(w), 3, 3))
    K[:, 0, 1], K[:, 0, 2], K[:, 1, 2] = -w[:, 2], w[:, 1], -w[:, 0]
    K[:, 1, 0], K[:, 2, 0], K[:, 2, 1] = w[:, 2], -w[:, 1], w[:, 0]
    return np.eye(3) + a[:, None, None] * K + b[:, None, None] * np.einsum("nij,njk->nik", K, K)


def so3_log(R: Array) -> Array:
    """Rotation vector of a rotation matrix; exact near 0, robust near pi."""
    R = np.asarray(R, dtype=float)
    vee = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    s = 0.5 * np.linalg.norm(vee)
    c = 0.5 * (np.trace(R) - 1.0)
    theta = float(np.arctan2(s, c))
    if theta < 1e-6:
        return 0.5 * vee
    if theta < np.pi - 1e-4:
        return theta / (2.0 * s) * vee
    rvec, _ = cv2.Rodrigues(R)  # near pi the axis comes from the symmetric part
    return rvec.reshape(3)


def rotation_angle_rad(R: Array) -> float:
    """Angle of a rotation matrix, in [0, pi]."""
    c = (np.trace(R) - 1.0) / 2.0
    return float(np.arccos(np.clip(c, -1.0, 1.0)))


def rotation_error_deg(R_a: Array, R_b: Array) -> float:
    """Angle between two rotations, degrees."""
    return float(np.degrees(rotation_angle_rad(R_a.T @ R_b)))


def rvec_tvec_to_T(rvec: Array, tvec: Array) -> Array:
    """OpenCV (rvec, tvec) of ``T_cam_obj`` to a 4x4 transform."""
    return make_T(so3_exp(np.asarray(rvec, dtype=float)), np.asarray(tvec, dtype=float).reshape(3))


def T_to_rvec_tvec(T: Array) -> tuple[Array, Array]:
    """4x4 transform to OpenCV (rvec, tvec), each of shape (3,).

    Our own log, not ``cv2.Rodrigues``: OpenCV rounds rotations below ~1e-5 rad to zero.
    """
    return so3_log(T[:3, :3]), T[:3, 3].copy()


def quat_wxyz_from_R(R: Array) -> Array:
    """Unit quaternion (w, x, y, z) with w >= 0 from a rotation matrix."""
    m = np.asarray(R, dtype=float)
    tr = np.trace(m)
    if tr > 0:
        s = 2.0 * np.sqrt(tr + 1.0)
        q = np.array(
            [0.25 * s, (m[2, 1] - m[1, 2]) / s, (m[0, 2] - m[2, 0]) / s, (m[1, 0] - m[0, 1]) / s]
        )
    elif m[0, 0] > m[1, 1] and m[0, 0] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[0, 0] - m[1, 1] - m[2, 2])
        q = np.array(
            [(m[2, 1] - m[1, 2]) / s, 0.25 * s, (m[0, 1] + m[1, 0]) / s, (m[0, 2] + m[2, 0]) / s]
        )
    elif m[1, 1] > m[2, 2]:
        s = 2.0 * np.sqrt(1.0 + m[1, 1] - m[0, 0] - m[2, 2])
        q = np.array(
            [(m[0, 2] - m[2, 0]) / s, (m[0, 1] + m[1, 0]) / s, 0.25 * s, (m[1, 2] + m[2, 1]) / s]
        )
    else:
        s = 2.0 * np.sqrt(1.0 + m[2, 2] - m[0, 0] - m[1, 1])
        q = np.array(
            [(m[1, 0] - m[0, 1]) / s, (m[0, 2] + m[2, 0]) / s, (m[1, 2] + m[2, 1]) / s, 0.25 * s]
        )
    q /= np.linalg.norm(q)
    return q if q[0] >= 0 else -q


def R_from_quat_wxyz(q: Array) -> Array:
    """Rotation matrix from a quaternion (w, x, y, z); normalises it first."""
    w, x, y, z = np.asarray(q, dtype=float) / np.linalg.norm(q)
    return np.array(
        [
            [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
            [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
            [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
        ]
    )


def average_rotations(Rs: Array, weights: Array | None = None) -> Array:
    """Weighted chordal mean of rotations (Markley's quaternion eigenvector method)."""
    Rs = np.asarray(Rs, dtype=float).reshape(-1, 3, 3)
    w = np.ones(len(Rs)) if weights is None else np.asarray(weights, dtype=float)
    M = np.zeros((4, 4))
    for R, wi in zip(Rs, w, strict=True):
        q = quat_wxyz_from_R(R)
        M += wi * np.outer(q, q)
    _, vecs = np.linalg.eigh(M)
    return R_from_quat_wxyz(vecs[:, -1])


def look_at_T_world_cam(eye: Array, target: Array, up: Array) -> Array:
    """OpenCV camera at ``eye`` looking at ``target``, image up close to ``up``."""
    eye = np.asarray(eye, dtype=float)
    z = np.asarray(target, dtype=float) - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, np.asarray(up, dtype=float))
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return make_T(np.column_stack([x, y, z]), eye)


def tag_corners_tag(size_m: float) -> Array:
    """The 4 corners of a tag in its own frame, OpenCV order, shape (4, 3).

    (-s/2, +s/2), (+s/2, +s/2), (+s/2, -s/2), (-s/2, -s/2): top-left, top-right,
    bottom-right, bottom-left of the printed image (x right, y up).
    """
    h = size_m / 2.0
    return np.array([[-h, h, 0.0], [h, h, 0.0], [h, -h, 0.0], [-h, -h, 0.0]])


LENS_COEFFICIENTS = 14  # OpenCV's longest distortion vector


def distort_normalized(xy: Array, dist: Array) -> Array:
    """OpenCV's lens model on normalised image points (..., 2) -> distorted (..., 2).

    ``dist`` is one lens, shape (k,), or one lens per point, shape (..., k) broadcasting
    against ``xy[..., 0]`` (say (n, k) for points (b, n, 2) of several cameras), with k in
    0, 4, 5, 8, 12, 14: k1 k2 p1 p2 [k3 [k4 k5 k6 [s1..s4 [tx ty]]]], tilt terms zero.
    """
    return _lens_polynomial(xy, dist, with_jacobian=False)[0]


def distort_normalized_with_jacobian(xy: Array, dist: Array) -> tuple[Array, Array]:
    """``distort_normalized`` and its derivative d(xd, yd)/d(x, y), shape (..., 2, 2).

    Analytic for every lens, so the pose solvers need no finite differences.
    """
    xyd, J = _lens_polynomial(xy, dist, with_jacobian=True)
    assert J is not None
    return xyd, J


def _lens_polynomial(xy: Array, dist: Array, with_jacobian: bool) -> tuple[Array, Array | None]:
    """The one copy of OpenCV's radial, tangential and thin-prism polynomial.

    Absent coefficients are zeros read as scalars, not a padded copy of ``dist``, and the
    outputs are filled in place: the trackers call this some fifty times a frame set on a
    few points each, where numpy's per-call overhead is most of the cost.
    """
    d = np.asarray(dist, dtype=float)
    if d.ndim == 2 and d.shape[1] == 1:
        d = d.ravel()  # OpenCV's column vector (calibrateCamera), one lens
    k = d.shape[-1] if d.ndim else 0
    if k > LENS_COEFFICIENTS:
        raise ValueError(f"at most {LENS_COEFFICIENTS} lens coefficients, got {k}")

    def coef(i: int) -> Array | float:
        return d[..., i] if i < k else 0.0

    if k > 12 and d[..., 12:].any():
        raise ValueError("tilted sensor model (tauX, tauY) is not supported")
    k1, k2, p1, p2, k3 = (coef(i) for i in range(5))
    rational = k > 5 and bool(d[..., 5:8].any())
    prism = k > 8 and bool(d[..., 8:12].any())
    x = xy[..., 0]
    y = xy[..., 1]
    r2 = x * x + y * y
    radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
    if rational:  # k4 k5 k6: the denominator of OpenCV's rational model
        k4, k5, k6 = (coef(i) for i in range(5, 8))
        den = 1 + r2 * (k4 + r2 * (k5 + r2 * k6))
        radial = radial / den
    xy2 = 2 * x * y
    xd = x * radial + p1 * xy2 + p2 * (r2 + 2 * x * x)
    yd = y * radial + p1 * (r2 + 2 * y * y) + p2 * xy2
    if prism:
        s1, s2, s3, s4 = (coef(i) for i in range(8, 12))
        xd = xd + r2 * (s1 + s2 * r2)
        yd = yd + r2 * (s3 + s4 * r2)
    shape = np.broadcast_shapes(np.shape(xd), np.shape(yd))
    xyd = np.empty((*shape, 2))
    xyd[..., 0] = xd
    xyd[..., 1] = yd
    if not with_jacobian:
        return xyd, None
    g = k1 + r2 * (2 * k2 + 3 * k3 * r2)  # d radial / d r2
    if rational:
        g = (g - radial * (k4 + r2 * (2 * k5 + 3 * k6 * r2))) / den
    a = radial + 2 * x * x * g + 2 * p1 * y + 6 * p2 * x  # d xd / d x
    b = xy2 * g + 2 * p1 * x + 2 * p2 * y  # d xd / d y
    c = b  # d yd / d x
    e = radial + 2 * y * y * g + 6 * p1 * y + 2 * p2 * x  # d yd / d y
    if prism:
        gx, gy = 2 * (s1 + 2 * s2 * r2), 2 * (s3 + 2 * s4 * r2)
        a, b, c, e = a + x * gx, b + y * gx, c + x * gy, e + y * gy
    shape = np.broadcast_shapes(*(np.shape(v) for v in (a, b, c, e)))
    J = np.empty((*shape, 2, 2))
    J[..., 0, 0], J[..., 0, 1], J[..., 1, 0], J[..., 1, 1] = a, b, c, e
    return xyd, J


def project_points(K: Array, dist: Array, T_cam_world: Array, p_world: Array) -> Array:
    """Pixels (..., 2) of world points (..., 3) in OpenCV's convention (centres at integers).

    Equivalent to ``cv2.projectPoints`` (which, like this, has no skew term);
    numpy so it vectorises over any shape.
    """
    p_cam = transform_points(T_cam_world, p_world)
    xy = p_cam[..., :2] / p_cam[..., 2:3]
    xyd = distort_normalized(xy, dist)
    u = K[0, 0] * xyd[..., 0] + K[0, 2]
    v = K[1, 1] * xyd[..., 1] + K[1, 2]
    return np.stack([u, v], axis=-1)


def project_cam_points_with_jacobian(
    fx: Array, fy: Array, cx: Array, cy: Array, dist: Array, p_cam: Array
) -> tuple[Array, Array]:
    """Pixels (n, 2) of camera-frame points (n, 3) and d(pixel)/d(p_cam), shape (n, 2, 3).

    Intrinsics per point (arrays of shape (n,), ``dist`` (n, k)) so points of several
    cameras go through in one vectorised pass, or one camera's (scalars, ``dist`` (k,));
    any lens of ``distort_normalized``; analytic throughout.
    """
    iz = 1.0 / p_cam[:, 2]
    xy = p_cam[:, :2] * iz[:, None]
    xyd, Jd = distort_normalized_with_jacobian(xy, dist)
    x, y = xy[:, 0], xy[:, 1]
    a, b, c, e = Jd[:, 0, 0], Jd[:, 0, 1], Jd[:, 1, 0], Jd[:, 1, 1]
    # d(x, y)/d p_cam = [[1/z, 0, -x/z], [0, 1/z, -y/z]]
    J = np.empty((len(iz), 2, 3))
    J[:, 0, 0] = fx * a * iz
    J[:, 0, 1] = fx * b * iz
    J[:, 0, 2] = -fx * (a * x + b * y) * iz
    J[:, 1, 0] = fy * c * iz
    J[:, 1, 1] = fy * e * iz
    J[:, 1, 2] = -fy * (c * x + e * y) * iz
    uv = np.stack([fx * xyd[:, 0] + cx, fy * xyd[:, 1] + cy], axis=1)
    return uv, J


def undistort_pixels(K: Array, dist: Array, uv: Array, iters: int = 8) -> Array:
    """Normalised, undistorted image coordinates (N, 2) of pixels (N, 2).

    OpenCV's ``undistortPoints`` seeds a Newton refinement on our own forward
    model, so the result inverts ``project_points`` to ~1e-12, independent of
    OpenCV's iteration defaults.
    """
    uv = np.asarray(uv, dtype=np.float64).reshape(-1, 2)
    dist = np.asarray(dist, dtype=float)
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 1e-10)
    xy = cv2.undistortPoints(uv.reshape(-1, 1, 2), K, dist, criteria=crit).reshape(-1, 2)
    if not np.any(dist):
        return xy
    target = np.column_stack([(uv[:, 0] - K[0, 2]) / K[0, 0], (uv[:, 1] - K[1, 2]) / K[1, 1]])
    eps = 1e-7
    ex, ey = np.array([eps, 0.0]), np.array([0.0, eps])
    for _ in range(iters):
        f = distort_normalized(xy, dist) - target
        if np.max(np.abs(f)) < 1e-14:
            break
        jx = distort_normalized(xy + ex, dist) - distort_normalized(xy - ex, dist)
        jy = distort_normalized(xy + ey, dist) - distort_normalized(xy - ey, dist)
        a, c = jx[:, 0] / (2 * eps), jx[:, 1] / (2 * eps)
        b, d = jy[:, 0] / (2 * eps), jy[:, 1] / (2 * eps)
        det = a * d - b * c
        xy = (
            xy
            - np.column_stack([d * f[:, 0] - b * f[:, 1], -c * f[:, 0] + a * f[:, 1]])
            / det[:, None]
        )
    return xy


def pixel_rays_cam(K: Array, dist: Array, uv: Array) -> Array:
    """Unit viewing rays in the camera frame (N, 3) through pixels (N, 2)."""
    xy = undistort_pixels(K, dist, uv)
    rays = np.column_stack([xy, np.ones(len(xy))])
    return rays / np.linalg.norm(rays, axis=1, keepdims=True)


def pose_sigma_mm_deg(cov: Array) -> tuple[float, float]:
    """1-sigma translation (mm) and rotation (deg) of a 6x6 pose covariance.

    ``cov`` is over ``[w (rad), v (m)]`` (docs/design.md, *Uncertainty*); each sigma is
    the square root of its block's trace, round-off below zero read as zero.
    """
    c = np.asarray(cov, dtype=float)
    translation_mm = 1000.0 * float(np.sqrt(max(np.trace(c[3:, 3:]), 0.0)))
    rotation_deg = float(np.degrees(np.sqrt(max(np.trace(c[:3, :3]), 0.0))))
    return translation_mm, rotation_deg


def as_list(T: Array | None) -> list | None:
    """A transform as nested lists (row-major) for JSON, or None."""
    return None if T is None else np.asarray(T, dtype=float).tolist()
