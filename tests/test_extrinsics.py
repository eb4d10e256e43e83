"""Camera extrinsics from tags: synthetic observations with known truth, then rendered images.

The synthetic scene projects the rig's tag corners with ``geometry.project_points``
and adds Gaussian pixel noise, so the true camera poses are known exactly. A small
homography renderer then checks detection and solver together, and ``navapp.sim``'s
``noextrinsics`` preset the whole path, tracking included. The world of the truth
is never cam0 while the solver's is, so every comparison is of ``T_cam0_camk``.
"""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from navapp.calibration.bundle import ExtrinsicsError, FrameDetections
from navapp.calibration.extrinsics import (
    ExtrinsicsResult,
    detect_frame_set,
    estimate_extrinsics,
    solve_extrinsics,
    spread_frames,
)
from navapp.config import BodySpec, CameraModel, Rig, TagSpec, load_rig
from navapp.geometry import (
    inv_T,
    look_at_T_world_cam,
    make_T,
    rotation_error_deg,
    so3_exp,
    transform_points,
)
from navapp.navigation import coil_in_head
from navapp.recording import FrameInfo, Recording, RecordingWriter
from navapp.sim.detections import synthetic_detections, visible_tag_corners
from navapp.tracking.detect import TagDetection, make_detector
from navapp.tracking.tracker import Tracker

W, H = 1920, 1080


def _tag_on_surface(tag_id: int, size_m: float, origin: np.ndarray, normal: np.ndarray) -> TagSpec:
    """A tag centred at ``origin`` with its face (+z) along ``normal``."""
    z = normal / np.linalg.norm(normal)
    ref = np.array([0.0, 0.0, 1.0]) if abs(z[2]) < 0.9 else np.array([0.0, 1.0, 0.0])
    x = np.cross(ref, z)
    x /= np.linalg.norm(x)
    R = np.column_stack([x, np.cross(z, x), z])
    return TagSpec(tag_id, size_m, make_T(R, origin))


def make_rig(
    scale: float = 1.0, dist: tuple[float, ...] = (-0.06, 0.02, 0.0005, -0.0003, 0.0)
) -> tuple[Rig, dict[str, np.ndarray]]:
    """Three cameras in front of a tagged head, a tagged coil; returns the rig and true poses.

    ``scale`` scales the image size and focal length together (the same view, fewer pixels).
    """
    head_tags = []
    for i, (az, el) in enumerate([(0, 15), (-35, 10), (35, 10), (0, 45), (-65, 20), (65, 20)]):
        a, e = np.radians(az), np.radians(el)
        n = np.array([np.sin(a) * np.cos(e), np.cos(a) * np.cos(e), np.sin(e)])
        head_tags.append(_tag_on_surface(i, 0.024, 0.09 * n, n))
    coil_tags = []
    for j, (x, tilt) in enumerate([(-0.045, -25.0), (0.0, 0.0), (0.045, 25.0)]):
        # Coil +z points into the head, so its tags face -z, tilted along the handle.
        n = np.array([np.sin(np.radians(tilt)), 0.0, -np.cos(np.radians(tilt))])
        coil_tags.append(_tag_on_surface(10 + j, 0.030, np.array([x, 0.0, -0.03]), n))
    w, h, f = round(W * scale), round(H * scale), 1400.0 * scale
    K = np.array([[f, 0.0, w / 2 - 3.5], [0.0, f, h / 2 + 2.0], [0.0, 0.0, 1.0]])
    truth = {}
    cams = []
    for k, az in enumerate([-50.0, 0.0, 50.0]):
        a = np.radians(az)
        eye = 0.65 * np.array([np.sin(a), np.cos(a), 0.35]) + np.array([0.0, 0.0, 0.05])
        truth[f"cam{k}"] = look_at_T_world_cam(eye, np.zeros(3), np.array([0.0, 0.0, 1.0]))
        cams.append(CameraModel(f"cam{k}", w, h, K.copy(), np.array(dist, float), None))
    bodies = {
        "head": BodySpec("head", tuple(head_tags)),
        "coil": BodySpec("coil", tuple(coil_tags)),
    }
    return Rig("tag36h11", tuple(cams), bodies), truth


def _random_rotation(rng: np.random.Generator, max_deg: float) -> np.ndarray:
    axis = rng.normal(size=3)
    return so3_exp(axis / np.linalg.norm(axis) * np.radians(rng.uniform(0, max_deg)))


def body_poses(rng: np.random.Generator, n_frames: int) -> list[dict[str, np.ndarray]]:
    """Per frame, T_world_head and T_world_coil: a head that turns, a coil on its scalp."""
    out = []
    for _ in range(n_frames):
        T_wh = make_T(_random_rotation(rng, 20.0), rng.uniform(-0.03, 0.03, 3))
        a, e = np.radians(rng.uniform(-40, 40)), np.radians(rng.uniform(25, 60))
        n = np.array([np.sin(a) * np.cos(e), np.cos(a) * np.cos(e), np.sin(e)])
        z = -n  # into the head
        x = np.cross(np.array([0.0, 0.0, 1.0]), z)
        x /= np.linalg.norm(x)
        R = np.column_stack([x, np.cross(z, x), z]) @ so3_exp(np.array([0, 0, rng.uniform(-1, 1)]))
        T_hc = make_T(R, 0.1 * n)
        out.append({"head": T_wh, "coil": T_wh @ T_hc})
    return out


def synthesize(
    rig: Rig,
    T_world_cam: dict[str, np.ndarray],
    poses: list[dict[str, np.ndarray]],
    noise_px: float,
    rng: np.random.Generator,
) -> list[FrameDetections]:
    """Detections of every visible tag in every camera and frame, with Gaussian noise."""
    return [
        FrameDetections(
            f,
            {
                cam.name: synthetic_detections(
                    cam, inv_T(T_world_cam[cam.name]), T_wb, rig.bodies, noise_px, rng
                )
                for cam in rig.cameras
            },
        )
        for f, T_wb in enumerate(poses)
    ]


def render_image(
    rig: Rig,
    cam: CameraModel,
    T_cam_world: np.ndarray,
    T_world_body: dict[str, np.ndarray],
    supersample: int = 3,
) -> np.ndarray:
    """A grey image of the visible tags (white border of one cell), for a lens without distortion.

    Each tag is warped by its plane homography at ``supersample`` times the resolution,
    then area-averaged down; far tags are painted first.
    """
    assert not np.any(cam.dist), "homography rendering needs a distortion-free camera"
    f = supersample
    img = np.full((cam.height * f, cam.width * f), 110, np.uint8)
    S = np.array([[f, 0, 0.5 * (f - 1)], [0, f, 0.5 * (f - 1)], [0, 0, 1.0]])  # low -> high px
    dictionary = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11)
    tags = sorted(
        visible_tag_corners(cam, T_cam_world, T_world_body, rig.bodies), key=lambda v: -v[1][2, 3]
    )
    for tag, T_ct, _ in tags:
        cell = 12  # marker pixels per cell; 8 cells black square, 1 white cell around
        marker = cv2.aruco.generateImageMarker(dictionary, tag.id, 8 * cell)
        marker = cv2.copyMakeBorder(marker, cell, cell, cell, cell, cv2.BORDER_CONSTANT, value=255)
        s = tag.size_m / (8 * cell)  # metres per marker pixel
        # Marker pixel (col, row) centre -> tag plane (x, y): x right, y up, origin at the centre.
        A = np.array([[s, 0, s * (0.5 - 5 * cell)], [0, -s, -s * (0.5 - 5 * cell)], [0, 0, 1]])
        H_tag = cam.K @ np.column_stack([T_ct[:3, 0], T_ct[:3, 1], T_ct[:3, 3]])
        Hm = S @ H_tag @ A
        quad = cv2.perspectiveTransform(
            np.array([[[0, 0], [10 * cell, 0], [10 * cell, 10 * cell], [0, 10 * cell]]], float)
            - 0.5,
            Hm,
        )[0]
        x0, y0 = np.floor(quad.min(axis=0)).astype(int) - 2
        x1, y1 = np.ceil(quad.max(axis=0)).astype(int) + 3
        x0, y0 = max(x0, 0), max(y0, 0)
        x1, y1 = min(x1, img.shape[1]), min(y1, img.shape[0])
        Hroi = np.array([[1, 0, -x0], [0, 1, -y0], [0, 0, 1.0]]) @ Hm
        size = (x1 - x0, y1 - y0)
        warped = cv2.warpPerspective(marker, Hroi, size, flags=cv2.INTER_AREA)
        mask = cv2.warpPerspective(np.full_like(marker, 255), Hroi, size, flags=cv2.INTER_NEAREST)
        roi = img[y0:y1, x0:x1]
        roi[mask > 0] = warped[mask > 0]
    return cv2.resize(img, (cam.width, cam.height), interpolation=cv2.INTER_AREA)


def relative_errors(
    result_rig: Rig, truth: dict[str, np.ndarray]
) -> dict[str, tuple[float, float]]:
    """Per camera: (translation error mm, rotation error deg) of T_cam0_camk against truth."""
    T0 = truth["cam0"]
    out = {}
    for cam in result_rig.cameras:
        T_true = inv_T(T0) @ truth[cam.name]
        T_est = cam.T_world_cam
        out[cam.name] = (
            1000.0 * float(np.linalg.norm(T_est[:3, 3] - T_true[:3, 3])),
            rotation_error_deg(T_est[:3, :3], T_true[:3, :3]),
        )
    return out


@pytest.fixture(scope="module")
def scene():
    rig, truth = make_rig()
    rng = np.random.default_rng(7)
    poses = body_poses(rng, 60)
    return rig, truth, poses


def test_recovers_relative_poses_at_low_noise(scene):
    rig, truth, poses = scene
    dets = synthesize(rig, truth, poses, 0.1, np.random.default_rng(1))
    res = solve_extrinsics(rig, dets)
    assert np.allclose(res.rig.cameras[0].T_world_cam, np.eye(4), atol=1e-12)
    for name, (mm, deg) in relative_errors(res.rig, truth).items():  # about 0.06 mm, 0.007 deg
        assert mm < 0.3 and deg < 0.02, (name, mm, deg)
    # RMS of 2-D Gaussian noise of 0.1 px per axis is 0.14 px, a little less after the fit.
    assert 0.10 < res.rms_px < 0.16
    assert all(0.08 < v < 0.18 for v in res.residual_px.values())
    assert res.n_rejected == 0
    assert len(res.frames_used) > 50
    assert all(n > 100 for n in res.n_observations.values())
    assert res.rig.has_extrinsics


def test_errors_scale_with_noise_and_stay_small(scene):
    rig, truth, poses = scene
    dets = synthesize(rig, truth, poses, 0.5, np.random.default_rng(2))
    res = solve_extrinsics(rig, dets)
    for name, (mm, deg) in relative_errors(res.rig, truth).items():
        assert mm < 2.0 and deg < 0.15, (name, mm, deg)
    assert 0.5 < res.rms_px < 0.8


def test_outlier_detections_are_rejected(scene):
    rig, truth, poses = scene
    rng = np.random.default_rng(3)
    dets = synthesize(rig, truth, poses, 0.1, rng)
    corrupted = []
    for fd in dets:
        cams = {}
        for cam, ds in fd.cameras.items():
            out = []
            for d in ds:
                if rng.uniform() < 0.03:  # a corner jumps 20 px: a misfit quad
                    c = d.corners_px.copy()
                    c[rng.integers(4)] += rng.normal(0, 20.0, 2)
                    d = TagDetection(d.tag_id, c, 0, 30.0)
                out.append(d)
            cams[cam] = tuple(out)
        corrupted.append(FrameDetections(fd.frame, cams))
    res = solve_extrinsics(rig, corrupted)
    assert res.n_rejected > 0
    for name, (mm, deg) in relative_errors(res.rig, truth).items():
        assert mm < 1.0 and deg < 0.05, (name, mm, deg)
    assert res.rms_px < 0.2


def test_camera_linked_only_through_another_is_chained(scene):
    rig, truth, poses = scene
    dets = synthesize(rig, truth, poses, 0.1, np.random.default_rng(4))

    # Even frames: cam0 and cam1 only; odd frames: cam1 and cam2 only.
    def kept(cam: str, frame: int) -> bool:
        return cam == "cam1" or cam == ("cam0" if frame % 2 == 0 else "cam2")

    split = [
        FrameDetections(
            fd.frame, {c: d if kept(c, fd.frame) else () for c, d in fd.cameras.items()}
        )
        for fd in dets
    ]
    res = solve_extrinsics(rig, split)
    assert res.tree == (("cam0", "cam1"), ("cam1", "cam2"))
    for name, (mm, deg) in relative_errors(res.rig, truth).items():
        assert mm < 1.0 and deg < 0.05, (name, mm, deg)


def test_camera_that_never_co_sees_raises_one_line_error(scene):
    rig, truth, poses = scene
    dets = synthesize(rig, truth, poses, 0.1, np.random.default_rng(5))
    # cam2 sees tags only in frames where the others see nothing.
    split = [
        FrameDetections(
            fd.frame,
            {c: (d if (c == "cam2") == (fd.frame % 2 == 1) else ()) for c, d in fd.cameras.items()},
        )
        for fd in dets
    ]
    with pytest.raises(ExtrinsicsError) as info:
        solve_extrinsics(rig, split)
    msg = str(info.value)
    assert isinstance(info.value, ValueError)
    assert msg.startswith("cam2: ") and "\n" not in msg
    assert "never sees" in msg


def test_cam0_cut_off_from_the_others_is_the_one_named(scene):
    rig, truth, poses = scene
    dets = synthesize(rig, truth, poses, 0.1, np.random.default_rng(8))
    # cam0 sees tags only in frames where cam1 and cam2 (which co-see) see nothing.
    split = [
        FrameDetections(
            fd.frame,
            {c: (d if (c == "cam0") == (fd.frame % 2 == 1) else ()) for c, d in fd.cameras.items()},
        )
        for fd in dets
    ]
    with pytest.raises(
        ExtrinsicsError,
        match=r"^cam0: never sees a tagged body together with "
        r"cam1, cam2 \(in 0 frames",
    ):
        solve_extrinsics(rig, split)


def test_camera_without_any_detection_raises(scene):
    rig, truth, poses = scene
    dets = synthesize(rig, truth, poses, 0.1, np.random.default_rng(6))
    blind = [
        FrameDetections(fd.frame, {c: (() if c == "cam1" else d) for c, d in fd.cameras.items()})
        for fd in dets
    ]
    with pytest.raises(ExtrinsicsError, match=r"^cam1: no tag"):
        solve_extrinsics(rig, blind)


def test_spread_frames_covers_the_recording():
    frames = [FrameInfo(i, i / 30.0) for i in range(1000)]
    picked = spread_frames(frames, 200)
    assert len(picked) == 200
    assert picked[0].index == 0 and picked[-1].index == 999
    assert spread_frames(frames[:5], 200) == frames[:5]


@pytest.mark.slow  # rendered recording
def test_rendered_recording_without_extrinsics(tmp_path):
    """Detect -> solve on rendered images: conventions of detection and solver agree."""
    rig, truth = make_rig(scale=2 / 3, dist=(0.0, 0.0, 0.0, 0.0, 0.0))
    poses = body_poses(np.random.default_rng(11), 30)
    with RecordingWriter(tmp_path / "rec", rig, ext=".png") as w:
        for i, T_wb in enumerate(poses):
            images = {c.name: render_image(rig, c, inv_T(truth[c.name]), T_wb) for c in rig.cameras}
            w.write_frame(i, i / 30.0, images)
    (tmp_path / "rec" / "cam1" / "000000.png").unlink()  # a lost image is a warning, no more
    rec = Recording.open(tmp_path / "rec")
    assert not rec.rig.has_extrinsics
    res = estimate_extrinsics(rec, max_frames=25, workers=2)
    names = rig.camera_names
    assert len(res.frames_used) == 25
    assert any("cam1/000000." in w for w in res.warnings)
    for name, (mm, deg) in relative_errors(res.rig, truth).items():
        assert mm < 1.0 and deg < 0.1, (name, mm, deg)
    assert res.rms_px < 0.5
    assert "detect" in res.timings_s
    # A live app's path: its own frame sets through detect_frame_set, then the same solver.
    det = make_detector("apriltag", rig.tag_index().keys())
    live = [
        detect_frame_set(det, rig, f.index, {c: rec.read_gray(f.index, c) for c in names})
        for f in rec.frames[1:13]
    ]
    live_res = solve_extrinsics(rig, live)
    for name, (mm, deg) in relative_errors(live_res.rig, truth).items():
        assert mm < 1.5 and deg < 0.15, (name, mm, deg)


@pytest.fixture(scope="module")
def sim_recording(tmp_path_factory) -> tuple[Recording, Rig, ExtrinsicsResult]:
    """A short rendered ``noextrinsics`` recording (blur, noise, JPEG), true rig, estimate."""
    sim = pytest.importorskip("navapp.sim")
    path = tmp_path_factory.mktemp("sim") / "rec"
    sim.simulate(path, "noextrinsics", 24, 0)
    rec = Recording.open(path)
    return rec, load_rig(path / "truth" / "rig.json"), estimate_extrinsics(rec)


@pytest.mark.slow  # rendered recording
def test_simulated_noextrinsics_recording_matches_truth(sim_recording):
    rec, truth, res = sim_recording
    assert not rec.rig.has_extrinsics
    errors = relative_errors(res.rig, {c.name: c.T_world_cam for c in truth.cameras})
    for name, (mm, deg) in errors.items():
        assert mm < 1.0 and deg < 0.1, (name, mm, deg)
    assert res.rms_px < 0.3
    assert all(res.n_observations[c] >= 20 for c in rec.rig.camera_names)


def _coil_in_head_errors_mm(rec: Recording, rig: Rig) -> tuple[np.ndarray, np.ndarray]:
    """Per tracked frame: coil-in-head translation error and the +20 mm-along-z point error."""
    truth = {}
    for line in (rec.path / "truth" / "poses.jsonl").read_text().splitlines():
        d = json.loads(line)
        truth[d["frame"]] = np.array(d["T_head_coil"])
    tracker = Tracker(rig)
    p_coil = np.array([0.0, 0.0, 0.020])
    trans, point = [], []
    for info in rec.frames:
        images = {c: rec.read_gray(info.index, c) for c in rig.camera_names}
        T, _ = coil_in_head(tracker.process(images, info.index, info.timestamp_s))
        if T is not None:
            T_true = truth[info.index]
            trans.append(np.linalg.norm(T[:3, 3] - T_true[:3, 3]))
            point.append(
                np.linalg.norm(transform_points(T, p_coil) - transform_points(T_true, p_coil))
            )
    return 1000.0 * np.array(trans), 1000.0 * np.array(point)


@pytest.mark.slow  # rendered recording
def test_tracking_without_extrinsics_is_as_accurate_as_with(sim_recording):
    """The issue's acceptance: within a factor 1.5 of tracking with the true extrinsics."""
    rec, truth, res = sim_recording
    trans_true, point_true = _coil_in_head_errors_mm(rec, truth)
    trans_est, point_est = _coil_in_head_errors_mm(rec, res.rig)
    assert len(point_est) == len(point_true) >= 20
    assert np.median(trans_est) <= 1.5 * np.median(trans_true)
    assert np.median(point_est) <= 1.5 * np.median(point_true)
