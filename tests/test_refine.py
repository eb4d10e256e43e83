"""Edge-based tag refinement against the simulator's truth."""

from dataclasses import replace

import cv2
import numpy as np
import pytest

from navapp.geometry import inv_T, transform_points
from navapp.sim import SimScene, get_params
from navapp.tracking.detect import make_detector
from navapp.tracking.refine import MIN_SHIFT_PX, edge_model, refine_tag, refined_view
from navapp.tracking.tag_pose import estimate_tag_pose

BEHIND_TAG = np.array([0.0, 0.0, -0.05])  # a point 5 cm behind a tag, like a coil's centre


def _errors(scene: SimScene, frames) -> tuple[list, list, list, list]:
    """Errors 5 cm behind each tag: detector corners, edge fit, the tracker's choice; shifts."""
    det = make_detector("apriltag", scene.rig.tag_index().keys())
    tags = scene.rig.tag_index()
    corner_err, edge_err, chosen_err, shifts = [], [], [], []
    for f in frames:
        images = scene.render(f)
        truth = scene.state(f).T_world_body
        for cam in scene.rig.cameras:
            gray = cv2.cvtColor(images[cam.name], cv2.COLOR_BGR2GRAY)
            for d in det.detect(gray):
                body, tag = tags[d.tag_id]
                v = estimate_tag_pose(cam.name, d.tag_id, d.corners_px, tag.size_m, cam.K, cam.dist)
                r = refine_tag(gray, v, tag.size_m, cam.K, cam.dist)
                if r is None:
                    continue
                T_true = inv_T(cam.T_world_cam) @ truth[body] @ tag.T_body_tag
                p_true = transform_points(T_true, BEHIND_TAG)
                corner_err.append(
                    np.linalg.norm(transform_points(v.T_cam_tag, BEHIND_TAG) - p_true)
                )
                edge_err.append(np.linalg.norm(transform_points(r.T_cam_tag, BEHIND_TAG) - p_true))
                chosen = v
                if abs(r.shift_px) >= MIN_SHIFT_PX:
                    chosen = refined_view(v, r, tag.size_m, cam.K, cam.dist)
                chosen_err.append(
                    np.linalg.norm(transform_points(chosen.T_cam_tag, BEHIND_TAG) - p_true)
                )
                shifts.append(r.shift_px)
    return corner_err, edge_err, chosen_err, shifts


def test_edge_model_follows_the_tag_frame():
    m = edge_model(4)
    assert m.bits[0].all() and m.bits[:, 0].all()  # white margin
    assert not m.bits[1, 1:9].any() and not m.bits[1:9, 1].any()  # black border
    # Every sample lies on a cell boundary inside the 10 x 10 tag; normals are unit, in-plane.
    assert np.all(np.abs(m.points[:, :2]) <= 0.5 + 1e-12)
    np.testing.assert_allclose(np.linalg.norm(m.normals, axis=1), 1.0)
    assert len(m.points) > 100


@pytest.mark.slow  # rendered recording
@pytest.mark.timeout(300)
def test_clean_images_keep_the_detector_corners():
    """No edge shift on a clean image: AprilTag 3.4's corners beat the edge fit, and stay."""
    scene = SimScene("static", seed=3)
    corner, edge, chosen, shifts = _errors(scene, [0, 1])
    assert len(edge) >= 8
    assert np.max(np.abs(shifts)) < MIN_SHIFT_PX
    assert np.median(corner) < np.median(edge)
    assert np.median(chosen) <= 1.1 * np.median(corner)
    assert np.median(chosen) < 0.1e-3
    assert abs(np.median(shifts)) < 0.08


@pytest.mark.slow  # rendered recording
@pytest.mark.timeout(300)
def test_clipped_whites_are_corrected():
    """Overexposed tags: black squares read small, so corners put tags too far away."""
    params = get_params("static")
    params = replace(params, lighting=replace(params.lighting, exposure=1.9))
    scene = SimScene(params, seed=3)
    corner, edge, chosen, shifts = _errors(scene, [0, 1])
    assert len(edge) >= 8
    assert np.median(shifts) < -0.05  # whites clip: edges move into the black
    assert np.median(edge) < 0.6 * np.median(corner)
    assert np.median(chosen) < 0.6 * np.median(corner)
