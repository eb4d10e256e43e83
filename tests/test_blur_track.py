"""The pattern fit of a smeared tag (``tracking/blur_track.py``) on the simulator's images.

Frame 77 of ``hard`` (seed 1) catches the coil mid-move: its tag is smeared by 22 px in
cam0 and 17 px in cam1, and the AprilTag detector reads it in neither, not even searching
undecimated around it. The fit starts from the coil's pose two frames earlier (40-50 px
away) with no velocity known, as the tracker does for a coil it has just lost.
"""

import cv2
import numpy as np
import pytest

from navapp.geometry import inv_T, transform_points
from navapp.sim import SimScene
from navapp.tracking.blur_track import (
    blurred_view,
    fit_blurred_tag,
    motion_kernel,
    predicted_tag,
)
from navapp.tracking.body_pose import fuse_joint
from navapp.tracking.detect import Roi, make_detector

FRAME = 77
POINT_20MM = np.array([0.0, 0.0, 0.020])


@pytest.fixture(scope="module")
def smeared():
    scene = SimScene("hard", seed=1)
    cams = {c.name: c for c in scene.rig.cameras}
    images = {n: cv2.cvtColor(scene.render_camera(FRAME, n), cv2.COLOR_BGR2GRAY) for n in cams}
    truth = scene.truth(FRAME)
    T_now = scene.state(FRAME).T_world_body["coil"]
    T_before = scene.state(FRAME - 2).T_world_body["coil"]
    yield scene.rig, cams, images, truth, T_now, T_before
    scene.close()


def test_the_smear_kernel_is_a_centred_line_of_the_given_length():
    k = motion_kernel(np.array([20.0, 0.0]), sigma_px=0.5)
    assert k.sum() == pytest.approx(1.0, abs=1e-5)
    c = k.shape[0] // 2
    row = k[c]
    assert row[c - 8 : c + 9].min() > 0.8 * row[c]  # flat along the smear...
    assert max(row[0], row[-1]) < 0.01 * row[c]  # ...and nothing 2 px beyond its ends
    assert k[c + 3, c] < 0.01 * k[c, c]  # nothing across it
    np.testing.assert_allclose(k, k[::-1, ::-1], atol=1e-7)  # centred


@pytest.mark.slow  # renders the `hard` scene
@pytest.mark.timeout(300)
@pytest.mark.parametrize("camera", ["cam0", "cam1"])
def test_a_smeared_tag_no_detector_reads_is_fitted_within_its_sigma(smeared, camera):
    rig, cams, images, truth, T_now, T_before = smeared
    cam, gray = cams[camera], images[camera]
    coil = rig.bodies["coil"]
    tag = coil.tags[0]
    true_tag = truth[camera].tags[tag.id]
    assert true_tag.state == "full" and true_tag.motion_blur_px > 15
    uv = np.asarray(true_tag.corners_px)
    det = make_detector("apriltag", rig.tag_index().keys())
    window = Roi(*(uv.min(axis=0) - 60).astype(int), *(uv.max(axis=0) + 60).astype(int), True)
    assert tag.id not in {d.tag_id for d in det.detect(gray) + det.detect(gray, [window])}

    corners_pred, smear_pred = predicted_tag(cam, T_before, None, tag)
    assert np.abs(corners_pred - uv).max() > 30  # the prediction is well off
    fit = fit_blurred_tag(gray, cam, tag.id, corners_pred, smear_pred)
    assert fit is not None and fit.accepted
    assert abs(np.hypot(*fit.blur_px) - true_tag.motion_blur_px) < 2.0
    assert np.linalg.norm(fit.corners_px - uv, axis=1).max() < 1.5

    T_ref = inv_T(cam.T_world_cam) @ T_before @ tag.T_body_tag
    pose = fuse_joint(coil, [blurred_view(cam, fit, tag, T_ref)], cams)
    err_mm = 1000 * np.linalg.norm(
        transform_points(pose.T_world_body, POINT_20MM) - transform_points(T_now, POINT_20MM)
    )
    assert err_mm < 3.0
    assert err_mm < 3 * pose.sigma_translation_mm  # an honest sigma...
    assert pose.sigma_translation_mm < 10.0  # ...that still lets the coil be tracked


@pytest.mark.slow  # renders the `hard` scene
@pytest.mark.timeout(300)
def test_a_wrong_prediction_is_rejected(smeared):
    """Another id where the coil's tag is, or the coil's tag where there is none."""
    rig, cams, images, _, _, T_before = smeared
    cam, gray = cams["cam0"], images["cam0"]
    tag = rig.bodies["coil"].tags[0]
    corners_pred, smear_pred = predicted_tag(cam, T_before, None, tag)
    for other_id in (9, 30):
        fit = fit_blurred_tag(gray, cam, other_id, corners_pred, smear_pred)
        assert fit is None or not fit.accepted
    away = corners_pred + np.array([0.0, 260.0])  # below the coil: its handle, the room
    fit = fit_blurred_tag(gray, cam, tag.id, away, smear_pred)
    assert fit is None or not fit.accepted
