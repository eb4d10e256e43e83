"""Tracking a recording made by a deliberately different renderer than navapp.sim.

Tags are drawn by warping the printed image with cv2.warpPerspective (area
filtering at 3x, then a lens distortion by remapping), on a plain background,
with their own blur, noise and JPEG quality. Nothing of navapp.sim is used, so
passing here means the tracker does not lean on one renderer's quirks.
"""

import json

import cv2
import numpy as np
import pytest

from navapp.cli import main
from navapp.config import BodySpec, CameraModel, Rig, TagSpec
from navapp.geometry import (
    inv_T,
    look_at_T_world_cam,
    make_T,
    project_points,
    so3_exp,
    tag_corners_tag,
    transform_points,
    undistort_pixels,
)
from navapp.recording import RecordingWriter

W, H, SS = 1280, 720, 3  # image size and supersampling
FX = (W / 2) / np.tan(np.radians(65 / 2))
K = np.array([[FX, 0, W / 2 + 2.3], [0, FX, H / 2 - 1.7], [0, 0, 1]])
DIST = np.array([-0.08, 0.05, 0.0006, -0.0004, -0.01])


def _tag_on_sphere(tid, direction, radius=0.095, size=0.024):
    n = np.asarray(direction, float) / np.linalg.norm(direction)
    up = np.array([0, 0, 1.0]) if abs(n[2]) < 0.9 else np.array([0, 1.0, 0])
    x = np.cross(up, n) / np.linalg.norm(np.cross(up, n))
    return TagSpec(tid, size, make_T(np.column_stack([x, np.cross(n, x), n]), radius * n))


HEAD = BodySpec(
    "head",
    (
        _tag_on_sphere(0, (-0.6, 0.7, -0.25)),
        _tag_on_sphere(1, (0.6, 0.7, -0.25)),
        _tag_on_sphere(2, (0.0, 0.85, 0.45)),
        _tag_on_sphere(3, (0.25, -0.95, 0.2)),
    ),
)
# Coil tag 40 mm above the coil centre, facing away from the head (tag z = -coil z).
COIL = BodySpec("coil", (TagSpec(7, 0.03, make_T(np.diag([1.0, -1.0, -1.0]), [0, 0, -0.04])),))


def _cameras():
    eyes = [(-0.32, 0.30, 0.28), (0.36, 0.35, 0.30), (0.10, -0.55, 0.42)]
    return tuple(
        CameraModel(f"cam{i}", W, H, K, DIST, look_at_T_world_cam(e, (0, 0, 0.03), (0, 0, 1)))
        for i, e in enumerate(eyes)
    )


def _T_head_coil(t):
    """Coil resting on the top-left of the head, sliding slowly, axis into the head."""
    d = np.array([-0.45 + 0.1 * np.sin(t), 0.1, 0.88])
    n = d / np.linalg.norm(d)
    z = -n
    x = np.cross([0.0, 1.0, 0.0], z)
    x /= np.linalg.norm(x)
    return make_T(np.column_stack([x, np.cross(z, x), z]), 0.105 * n)


def _printed(tid: int, px: int = 400) -> np.ndarray:
    d = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11)
    cell = px // 10
    img = np.full((10 * cell, 10 * cell), 250, np.uint8)
    img[cell : 9 * cell, cell : 9 * cell] = np.where(
        d.generateImageMarker(tid, 8 * cell) > 127, 250, 15
    )
    return img


def _distortion_maps():
    """For every distorted output pixel, where it falls in the ideal (pinhole) image."""
    u, v = np.meshgrid(np.arange(W, dtype=float), np.arange(H, dtype=float))
    xy = undistort_pixels(K, DIST, np.column_stack([u.ravel(), v.ravel()]))
    mx = (K[0, 0] * xy[:, 0] + K[0, 2]).reshape(H, W).astype(np.float32)
    my = (K[1, 1] * xy[:, 1] + K[1, 2]).reshape(H, W).astype(np.float32)
    return mx, my


def _render(cam, poses, textures, maps, rng) -> np.ndarray:
    big = np.full((H * SS, W * SS), 110, np.uint8)
    T_cam_world = inv_T(cam.T_world_cam)
    for body, T_world_body in poses.items():
        spec = HEAD if body == "head" else COIL
        for tag in spec.tags:
            T_cam_tag = T_cam_world @ T_world_body @ tag.T_body_tag
            to_cam = -T_cam_tag[:3, 3] / np.linalg.norm(T_cam_tag[:3, 3])
            if T_cam_tag[:3, 2] @ to_cam < np.cos(np.radians(75)):
                continue
            full = tag_corners_tag(tag.size_m * 10 / 8)
            uv = project_points(K, np.zeros(5), T_cam_tag, full)  # ideal pinhole image
            tex = textures[tag.id]
            n = tex.shape[0]
            src = np.array([[0, 0], [n, 0], [n, n], [0, n]], np.float32) - 0.5
            dst = ((uv + 0.5) * SS - 0.5).astype(np.float32)
            Hm = cv2.getPerspectiveTransform(src, dst)
            warped = cv2.warpPerspective(tex, Hm, big.shape[::-1], flags=cv2.INTER_LINEAR)
            mask = cv2.warpPerspective(np.ones_like(tex), Hm, big.shape[::-1], flags=0)
            big[mask > 0] = warped[mask > 0]
    ideal = cv2.resize(big, (W, H), interpolation=cv2.INTER_AREA)
    img = cv2.remap(ideal, *maps, cv2.INTER_LINEAR, borderValue=110).astype(float)
    img = cv2.GaussianBlur(img, (0, 0), 0.7) + rng.normal(0, 1.5, img.shape)
    return np.clip(img, 0, 255).astype(np.uint8)


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    path = tmp_path_factory.mktemp("other") / "rec"
    rig = Rig("tag36h11", _cameras(), {"head": HEAD, "coil": COIL})
    textures = {t.id: _printed(t.id) for b in (HEAD, COIL) for t in b.tags}
    maps = _distortion_maps()
    rng = np.random.default_rng(11)
    truth = []
    with RecordingWriter(path, rig, jpeg_quality=88) as w:
        for f in range(12):
            t = f / 30
            T_world_head = make_T(so3_exp([0.02 * np.sin(t), 0.03 * t, 0.01]), [0.004 * t, 0, 0])
            T_head_coil = _T_head_coil(t)
            poses = {"head": T_world_head, "coil": T_world_head @ T_head_coil}
            w.write_frame(
                f, t, {c.name: _render(c, poses, textures, maps, rng) for c in rig.cameras}
            )
            truth.append(T_head_coil)
    return path, truth


def _errors(out, truth) -> list[float]:
    p = np.array([0.0, 0.0, 0.02])
    errs = []
    for line in out.read_text().splitlines():
        d = json.loads(line)
        if d["T_head_coil"] is not None:
            est = transform_points(np.array(d["T_head_coil"]), p)
            errs.append(np.linalg.norm(est - transform_points(truth[d["frame"]], p)))
    return errs


@pytest.mark.slow  # rendered recording
def test_other_renderer_is_tracked_accurately(recording, tmp_path):
    rec, truth = recording
    joint, paper = tmp_path / "joint.jsonl", tmp_path / "paper.jsonl"
    assert main(["track", str(rec), "--out", str(joint), "--quiet", "--no-anatomy"]) == 0
    assert main(["track", str(rec), "--out", str(paper), "--quiet", "--fusion", "paper"]) == 0
    e_joint, e_paper = _errors(joint, truth), _errors(paper, truth)
    assert len(e_joint) == 12  # the coil tag is fully visible in every frame
    assert np.median(e_joint) < 0.25e-3 and np.percentile(e_joint, 95) < 0.8e-3
    assert np.median(e_joint) < np.median(e_paper)
