"""The pattern fit of a smeared tag (``tracking/blur_track.py``) on the simulator's images.

Frame 77 of ``hard`` (seed 1) catches the coil mid-move: its tag is smeared by 22 px in
cam0 and 17 px in cam1, and the AprilTag detector reads it in neither, not even searching
undecimated around it. The fit starts from the coil's pose two frames earlier (50-80 px
away) with no velocity known, as the tracker does for a coil it has just lost.
"""

import cv2
import numpy as np
import pytest

from navapp.geometry import inv_T, transform_points
from navapp.sim import SimScene
from navapp.tracking.blur_track import (
    DEFAULT_EXPOSURE_S,
    EXPOSURE_PROBE_EVERY,
    MIN_EXPOSURE_S,
    REFIT_BLUR_PX,
    CameraExposure,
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
    images = {n: cv2.cvtColor(img, cv2.COLOR_BGR2GRAY) for n, img in scene.render(FRAME).items()}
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


def _fitted_view(smeared, camera: str):
    """The coil tag's view fitted in ``camera`` from the pose two frames earlier, and the
    tag's truth there."""
    rig, cams, images, truth, _, T_before = smeared
    cam, tag = cams[camera], rig.bodies["coil"].tags[0]
    corners_pred, smear_pred = predicted_tag(cam, T_before, None, tag)
    fit = fit_blurred_tag(images[camera], cam, tag.id, corners_pred, smear_pred)
    T_ref = inv_T(cam.T_world_cam) @ T_before @ tag.T_body_tag
    view = None if fit is None else blurred_view(cam, fit, tag, T_ref)
    return fit, view, truth[camera].tags[tag.id], corners_pred


def _point_error_mm(pose, T_true) -> float:
    return 1000 * float(
        np.linalg.norm(
            transform_points(pose.T_world_body, POINT_20MM) - transform_points(T_true, POINT_20MM)
        )
    )


@pytest.mark.slow  # renders the `hard` scene
@pytest.mark.timeout(300)
@pytest.mark.parametrize("camera", ["cam0", "cam1"])
def test_a_smeared_tag_no_detector_reads_is_fitted_within_its_sigma(smeared, camera):
    rig, cams, images, _, T_now, _ = smeared
    coil = rig.bodies["coil"]
    fit, view, true_tag, corners_pred = _fitted_view(smeared, camera)
    assert true_tag.state == "full" and true_tag.motion_blur_px > 15
    uv = np.asarray(true_tag.corners_px)
    det = make_detector("apriltag", rig.tag_index().keys())
    window = Roi(*(uv.min(axis=0) - 60).astype(int), *(uv.max(axis=0) + 60).astype(int), True)
    found = det.detect(images[camera]) + det.detect(images[camera], [window])
    assert coil.tags[0].id not in {d.tag_id for d in found}
    assert np.abs(corners_pred - uv).max() > 30  # the prediction is well off

    assert fit is not None and fit.accepted
    assert abs(np.hypot(*fit.blur_px) - true_tag.motion_blur_px) < 2.0
    corner_err_px = np.linalg.norm(fit.corners_px - uv, axis=1)
    assert corner_err_px.max() < 1.5
    assert corner_err_px.max() < 3 * view.corner_sigma_px
    pose = fuse_joint(coil, [view], cams)
    assert _point_error_mm(pose, T_now) < 3 * pose.sigma_translation_mm  # an honest sigma


@pytest.mark.slow  # renders the `hard` scene
@pytest.mark.timeout(300)
def test_the_two_fitted_views_track_the_coil(smeared):
    """Fused as the tracker fuses them: within 2 mm, inside its sigma, and tracked."""
    rig, cams, _, _, T_now, T_before = smeared
    views = [_fitted_view(smeared, c)[1] for c in ("cam0", "cam1")]
    pose = fuse_joint(rig.bodies["coil"], views, cams, T_before)
    err_mm = _point_error_mm(pose, T_now)
    assert err_mm < 2.0
    assert err_mm < 3 * pose.sigma_translation_mm
    assert pose.sigma_translation_mm < 10.0  # tracker.MAX_SIGMA_MM: it is output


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


def test_a_camera_that_exposes_briefly_stops_being_refitted_and_is_probed_again() -> None:
    """The exposure a camera's fits measure replaces the default guess: a sharp camera's
    moving tags are then not fitted in vain, yet one candidate in EXPOSURE_PROBE_EVERY is,
    so a camera whose exposure grows is learned again."""
    e = CameraExposure()
    assert e.should_fit(2 * REFIT_BLUR_PX)
    for _ in range(40):  # predicted 12 px at the learned exposure, the image shows 1 px
        predicted = 12.0 * e.exposure_s / DEFAULT_EXPOSURE_S
        e.learn(predicted, 1.0)
    assert MIN_EXPOSURE_S <= e.exposure_s < 0.1 * DEFAULT_EXPOSURE_S
    smear_now = 12.0 * e.exposure_s / DEFAULT_EXPOSURE_S  # what that tag predicts now
    fits = [e.should_fit(smear_now) for _ in range(3 * EXPOSURE_PROBE_EVERY)]
    assert sum(fits) == 3  # probes only
    assert not CameraExposure().should_fit(0.5 * REFIT_BLUR_PX)  # no smear at the default
    for _ in range(40):  # the light dims: the probes measure a long smear
        e.learn(12.0 * e.exposure_s / DEFAULT_EXPOSURE_S, 24.0)
    assert e.exposure_s > DEFAULT_EXPOSURE_S
