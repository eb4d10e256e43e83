"""The AR warp: a camera frame re-imaged by a virtual camera that viser can reproduce.

viser's camera has a vertical field of view only: centred principal point, square pixels,
no distortion, and the canvas' aspect. So each frame is remapped (undistorted, recentred,
rescaled) into such a virtual camera with the same pose as the real one; the 3D scene seen
from that pose with ``fov_rad`` then lands on the same pixels (measured: <1.1 px).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from navapp.config import CameraModel
from navapp.geometry import inv_T, quat_wxyz_from_R

MAX_WIDTH_PX = 960  # cap on the warped frame: the browser stretches it to the canvas


@dataclass(frozen=True, eq=False)
class VirtualCamera:
    """Pinhole camera with a centred principal point: ``K`` (3, 3), ``width`` x ``height``."""

    width: int
    height: int
    f_px: float

    @property
    def K(self) -> np.ndarray:
        return np.array(
            [
                [self.f_px, 0.0, (self.width - 1) / 2.0],
                [0.0, self.f_px, (self.height - 1) / 2.0],
                [0.0, 0.0, 1.0],
            ]
        )

    @property
    def fov_rad(self) -> float:
        """Vertical field of view, as viser (three.js) takes it."""
        return 2.0 * math.atan(self.height / 2.0 / self.f_px)


def virtual_camera(cam: CameraModel, aspect: float, max_width: int = MAX_WIDTH_PX) -> VirtualCamera:
    """The largest virtual view with ``aspect`` (width / height) that shows the whole frame.

    The frame is letterboxed: its long side fits the canvas, so nothing is cropped.
    """
    if not (math.isfinite(aspect) and aspect > 0):
        raise ValueError(f"canvas aspect must be positive, got {aspect}")
    width = min(max_width, max(cam.width, round(cam.height * aspect)))
    height = max(1, round(width / aspect))
    # Fit the real image's focal extent into the virtual one along both axes.
    f = min(width / cam.width * cam.K[0, 0], height / cam.height * cam.K[1, 1])
    return VirtualCamera(int(width), int(height), float(f))


class Warper:
    """Remap tables per (camera, virtual camera), built once; ``warp`` costs ~1-3 ms."""

    def __init__(self) -> None:
        self._maps: dict[tuple, tuple[np.ndarray, np.ndarray]] = {}

    def maps(self, cam: CameraModel, v: VirtualCamera) -> tuple[np.ndarray, np.ndarray]:
        key = (cam.name, cam.K.tobytes(), cam.dist.tobytes(), v.width, v.height, v.f_px)
        m = self._maps.get(key)
        if m is None:
            if len(self._maps) > 16:
                self._maps.clear()
            m = cv2.initUndistortRectifyMap(
                cam.K, cam.dist, np.eye(3), v.K, (v.width, v.height), cv2.CV_16SC2
            )
            self._maps[key] = m
        return m

    def warp(self, cam: CameraModel, image: np.ndarray, v: VirtualCamera) -> np.ndarray:
        m1, m2 = self.maps(cam, v)
        return cv2.remap(image, m1, m2, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)


def viser_camera_pose(T_world_cam: np.ndarray, look_distance: float = 0.5) -> dict:
    """Position, orientation, look-at and up for a viser client camera (OpenCV axes)."""
    R = T_world_cam[:3, :3]
    p = T_world_cam[:3, 3]
    return {
        "position": p.copy(),
        "wxyz": quat_wxyz_from_R(R),
        "look_at": p + look_distance * R[:, 2],
        "up": -R[:, 1],
    }


def project_virtual(v: VirtualCamera, T_world_cam: np.ndarray, p_world: np.ndarray) -> np.ndarray:
    """Pixel (..., 2) where the browser draws world points seen by the virtual camera."""
    p = np.asarray(p_world, float) @ inv_T(T_world_cam)[:3, :3].T + inv_T(T_world_cam)[:3, 3]
    K = v.K
    return np.stack(
        [K[0, 0] * p[..., 0] / p[..., 2] + K[0, 2], K[1, 1] * p[..., 1] / p[..., 2] + K[1, 2]],
        axis=-1,
    )


def three_js_pixel(
    fov_rad: float, width: int, height: int, T_world_cam: np.ndarray, p_world: np.ndarray
) -> np.ndarray:
    """Pixel of a world point as three.js computes it (perspective with vertical ``fov``,
    NDC to the canvas), in OpenCV's pixel convention: the check the overlay test makes
    against the warped image, independent of ``VirtualCamera``."""
    p = inv_T(T_world_cam) @ np.append(np.asarray(p_world, float), 1.0)
    # three.js camera looks down -z with y up: OpenCV (x, y, z) -> (x, -y, -z)
    x, y, z = p[0], -p[1], -p[2]
    t = math.tan(fov_rad / 2.0)
    aspect = width / height
    ndc_x = (x / -z) / (t * aspect)
    ndc_y = (y / -z) / t
    u = (ndc_x + 1.0) / 2.0 * width - 0.5
    v = (1.0 - ndc_y) / 2.0 * height - 0.5
    return np.array([u, v])
