"""Where a viewer's eye goes: the point the rig's cameras watch, and the distance at which
the head fills the view (geometry only, no viser)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np

HEAD_FILL = 0.75  # the head's bounding sphere spans this much of the viewport's short side
INITIAL_FOV_RAD = math.radians(75.0)  # viser's (three.js's) default vertical fov


def watched_point(cameras: Any) -> np.ndarray:
    """The point nearest all cameras' optical axes: where the head is, to aim the view."""
    A = np.zeros((3, 3))
    b = np.zeros(3)
    for c in cameras:
        d = c.T_world_cam[:3, 2]
        P = np.eye(3) - np.outer(d, d)
        A += P
        b += P @ c.T_world_cam[:3, 3]
    return np.linalg.lstsq(A, b, rcond=None)[0]


def framing_distance_m(radius_m: float, fov_rad: float, aspect: float = 1.0) -> float:
    """Eye-to-centre distance at which a sphere of ``radius_m`` spans ``HEAD_FILL`` of the
    viewport's shorter side (vertical fov ``fov_rad``, width / height ``aspect``)."""
    half = math.tan(fov_rad / 2.0) * min(1.0, aspect)
    return radius_m / (HEAD_FILL * half)


def head_extent(scalp_vertices_mri: np.ndarray) -> tuple[np.ndarray, float]:
    """Centre of the scalp's bounding box (MRI frame, m) and the radius around it (m)."""
    v = scalp_vertices_mri
    centre = (v.min(axis=0) + v.max(axis=0)) / 2.0
    return centre, float(np.linalg.norm(v - centre, axis=1).max())


def initial_eye(cameras: Any, head_radius_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Eye and look-at point (world frame) of a new viewer: from the first camera's side,
    a little above, at the distance that frames the head with viser's default fov."""
    centre = watched_point(cameras)
    towards = cameras[0].T_world_cam[:3, 3] - centre
    towards = towards / np.linalg.norm(towards) + [0.0, 0.0, 0.3]  # a little above
    eye = centre + framing_distance_m(head_radius_m, INITIAL_FOV_RAD) * (
        towards / np.linalg.norm(towards)
    )
    return eye, centre
