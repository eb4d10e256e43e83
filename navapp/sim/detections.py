"""Tag detections made by projection, for tests and benchmarks that need no image.

Why: the solvers downstream of the detector (tag pose, body fusion, bundle adjustment,
layout learning) are tested on corners whose truth is exact, with noise of a chosen size;
one function makes them, so every test projects tags the same way as the tracker reads
them (``geometry.project_points``, OpenCV's corner order and pixel convention).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping

import numpy as np

from navapp.config import BodySpec, CameraModel, TagSpec
from navapp.geometry import inv_T, project_points, tag_corners_tag
from navapp.tracking.detect import TagDetection
from navapp.tracking.tag_pose import estimate_tag_pose
from navapp.tracking.tracker import CameraResult

FACING_MAX_DEG = 70.0  # farther from face-on than this, a detector rarely finds a tag
MARGIN_PX = 5.0  # corners this far inside the image at least


def visible_tag_corners(
    cam: CameraModel,
    T_cam_world: np.ndarray,
    T_world_body: Mapping[str, np.ndarray],
    bodies: Mapping[str, BodySpec],
    *,
    facing_max_deg: float = FACING_MAX_DEG,
    margin_px: float | None = MARGIN_PX,
) -> list[tuple[TagSpec, np.ndarray, np.ndarray]]:
    """Every tag that faces the camera, with its pose and its projected corners.

    ``T_cam_world`` (4, 4) is the camera's pose inverted (given apart from ``cam`` so a
    rig without camera poses can be used); ``T_world_body`` maps body names to (4, 4)
    poses, bodies without one are skipped. A tag counts when it lies 5 cm or more in
    front of the camera, its face is turned towards the camera by at most
    ``facing_max_deg``, and (unless ``margin_px`` is None) all four corners lie at least
    ``margin_px`` inside the image. Returns ``(tag, T_cam_tag (4, 4), corners_px (4, 2))``
    in body order, corners in OpenCV's order (``geometry.tag_corners_tag``).
    """
    out = []
    cos_max = np.cos(np.radians(facing_max_deg))
    for name, body in bodies.items():
        if T_world_body.get(name) is None:
            continue
        for tag in body.tags:
            T_cam_tag = T_cam_world @ T_world_body[name] @ tag.T_body_tag
            depth = np.linalg.norm(T_cam_tag[:3, 3])
            if T_cam_tag[2, 3] <= 0.05 or T_cam_tag[:3, 2] @ (-T_cam_tag[:3, 3] / depth) < cos_max:
                continue
            uv = project_points(cam.K, cam.dist, T_cam_tag, tag_corners_tag(tag.size_m))
            if margin_px is not None and not _inside(uv, cam, margin_px):
                continue
            out.append((tag, T_cam_tag, uv))
    return out


def rolling_shutter_corners(
    cam: CameraModel,
    T_cam_world: np.ndarray,
    poses_at: Callable[[float], Mapping[str, np.ndarray]],
    bodies: Mapping[str, BodySpec],
    t_row0_s: float,
) -> list[tuple[TagSpec, str, np.ndarray]]:
    """Every tag the camera sees at ``t_row0_s`` (``visible_tag_corners``), with its body
    and each corner where it was when its own row was exposed (row v at ``t_row0_s + v *
    cam.row_time_s``, ``poses_at(t)`` the bodies' poses then): the row a corner lands on
    is the one exposed while it is there, a fixed point found in three steps."""
    out = []
    for tag, _, uv in visible_tag_corners(cam, T_cam_world, poses_at(t_row0_s), bodies):
        body = next(n for n, b in bodies.items() if tag in b.tags)
        corners_tag = tag_corners_tag(tag.size_m)
        for k in range(4):
            for _ in range(3):
                T_world_body = poses_at(t_row0_s + cam.row_time_s * uv[k, 1])[body]
                T_cam_tag = T_cam_world @ T_world_body @ tag.T_body_tag
                uv[k] = project_points(cam.K, cam.dist, T_cam_tag, corners_tag[k : k + 1])[0]
        out.append((tag, body, uv))
    return out


def rolling_shutter_result(
    cam: CameraModel,
    poses_at: Callable[[float], Mapping[str, np.ndarray]],
    bodies: Mapping[str, BodySpec],
    t_row0_s: float,
    rng: np.random.Generator,
    noise_px: float = 0.05,
) -> CameraResult:
    """What the tracker's per-camera stage would give for a free-running rolling-shutter
    camera: ``rolling_shutter_corners`` with ``noise_px`` of corner noise, each tag's
    detection and its IPPE view."""
    dets, views = [], []
    T_cam_world = inv_T(cam.T_world_cam)
    for tag, _, uv in rolling_shutter_corners(cam, T_cam_world, poses_at, bodies, t_row0_s):
        uv = uv + rng.normal(0.0, noise_px, uv.shape)
        dets.append(TagDetection(tag.id, uv, 0, 80.0))
        v = estimate_tag_pose(cam.name, tag.id, uv, tag.size_m, cam.K, cam.dist)
        if v is not None:
            views.append(v)
    return CameraResult(cam.name, tuple(dets), tuple(views), "full")


def synthetic_detections(
    cam: CameraModel,
    T_cam_world: np.ndarray,
    T_world_body: Mapping[str, np.ndarray],
    bodies: Mapping[str, BodySpec],
    noise_px: float = 0.0,
    rng: np.random.Generator | None = None,
    **visibility,
) -> tuple[TagDetection, ...]:
    """What a perfect detector with Gaussian corner noise would report in one camera.

    The tags of ``visible_tag_corners`` (``visibility``: its ``facing_max_deg`` and
    ``margin_px``), each as a ``TagDetection`` whose ``corners_px`` (4, 2) are the
    projected corners plus independent N(0, ``noise_px``^2) noise per coordinate (``rng``
    needed when ``noise_px`` > 0), Hamming distance 0, decision margin 80.
    """
    dets = []
    for tag, _, uv in visible_tag_corners(cam, T_cam_world, T_world_body, bodies, **visibility):
        if noise_px > 0:
            if rng is None:
                raise ValueError("noise_px > 0 needs an rng")
            uv = uv + rng.normal(0.0, noise_px, uv.shape)
        dets.append(TagDetection(tag.id, uv, 0, 80.0))
    return tuple(dets)


def _inside(uv: np.ndarray, cam: CameraModel, margin_px: float) -> bool:
    lo, hi = uv.min(axis=0), uv.max(axis=0)
    return bool(
        np.all(lo >= margin_px)
        and hi[0] <= cam.width - 1 - margin_px
        and hi[1] <= cam.height - 1 - margin_px
    )
