"""A handheld tracked through its own tag by the fixed rig (``navapp/device_pose.py``,
``server/service/device_rig.py``): rig.json's device bodies, the learned tag-to-camera
offset, the fusion with the device's own view, and the overlay carried by the rig while
the device's camera sees no head tag (rendered by the simulator, known truth)."""

from __future__ import annotations

import re
import zlib
from dataclasses import replace

import cv2
import numpy as np
import pytest
from apiclient import send

from navapp.anatomy import Anatomy
from navapp.cameras.browser import BrowserCameras
from navapp.cli import main
from navapp.config import RigError, rig_from_dict, save_rig
from navapp.device_pose import (
    OffsetLearner,
    PoseEstimate,
    RigOffset,
    RigSample,
    fuse,
    rig_T_cam_head,
)
from navapp.devtools import start_demo
from navapp.frames import CameraFrame, FrameSet
from navapp.geometry import inv_T, look_at_T_world_cam, make_T, project_points, so3_exp
from navapp.pipeline import NavigationPipeline
from navapp.server.service.device_rig import DeviceRigLink, RigPoses
from navapp.server.service.devices import DeviceTracker
from navapp.server.service.loop_thread import wait_until
from navapp.sim import SimScene
from navapp.sim.digitization import simulated_registration
from navapp.sim.handheld import (
    BODY,
    DEMO_PATH,
    NAME,
    HandheldFeed,
    SimHandheld,
    add_handheld,
)
from navapp.sim.presets import Events, get_params
from navapp.targeting import stimulation_point
from navapp.tracking.body_pose import right_perturb

K = np.array([[500.0, 0.0, 319.5], [0.0, 500.0, 179.5], [0.0, 0.0, 1.0]])
POINT_HEAD = np.array([-0.04, 0.02, 0.085])  # a scalp point where a coil would be (m)
DEG = np.pi / 180


def device_rig(rig_dict: dict, device: dict) -> dict:
    """``rig_dict`` with the ``device`` bodies added (a copy)."""
    return {**rig_dict, "bodies": {**rig_dict["bodies"], **device}}


# ------------------------------------------------------------------------------- rig.json


def test_a_device_tag_that_clashes_with_the_head_is_a_one_line_error(rig_dict) -> None:
    eye = np.eye(4).tolist()
    bad = device_rig(rig_dict, {"device": {"tags": [{"id": 0, "size_m": 0.04, "T_body_tag": eye}]}})
    with pytest.raises(RigError) as e:
        rig_from_dict(bad)
    msg = str(e.value)
    assert "\n" not in msg
    assert msg == "rig.json: bodies.device.tags[0].id: tag 0 is already declared in bodies.head"


def test_device_body_names_and_offsets_are_checked(rig_dict) -> None:
    eye = np.eye(4).tolist()
    tag = {"tags": [{"id": 20, "size_m": 0.04, "T_body_tag": eye}]}
    with pytest.raises(RigError, match=r"bodies\.device:a b: a device body is 'device' or"):
        rig_from_dict(device_rig(rig_dict, {"device:a b": tag}))
    ok = device_rig(rig_dict, {"device:tab1": tag})
    rig = rig_from_dict({**ok, "device_offsets": {"device:tab1": eye}})
    assert rig.device_body("tab1") == "device:tab1" and rig.device_body("phone") is None
    assert np.array_equal(rig.device_offset("device:tab1"), np.eye(4))
    with pytest.raises(RigError, match=r"device_offsets\.device:x: no device body"):
        rig_from_dict({**ok, "device_offsets": {"device:x": eye}})
    with pytest.raises(RigError, match=r"device_offsets\.device:tab1: expected shape"):
        rig_from_dict({**ok, "device_offsets": {"device:tab1": [1, 2]}})
    any_device = rig_from_dict(device_rig(rig_dict, {"device": tag}))
    assert any_device.device_body("phone") == "device"


def test_print_tags_prints_the_devices_kit(rig_dict, tmp_path, capsys) -> None:
    T = make_T(np.eye(3), [0.0, 0.01, 0.0]).tolist()
    rig = rig_from_dict(
        device_rig(
            rig_dict, {"device:tab1": {"tags": [{"id": 20, "size_m": 0.04, "T_body_tag": T}]}}
        )
    )
    save_rig(rig, tmp_path / "rig.json")
    pdf = tmp_path / "device.pdf"
    assert main(["print-tags", "--device", str(tmp_path / "rig.json"), "--out", str(pdf)]) == 0
    assert "handheld's kit" in capsys.readouterr().out
    streams = re.findall(rb"stream\n(.*?)\nendstream", pdf.read_bytes(), re.S)
    text = b"".join(zlib.decompress(s) for s in streams).decode("ascii")
    assert "(id 20  40 mm" in text and "device:tab1" in text and "y +10.0" in text
    save_rig(rig_from_dict(rig_dict), tmp_path / "plain.json")
    assert main(["print-tags", "--device", str(tmp_path / "plain.json"), "--out", str(pdf)]) == 2
    assert "the rig has no 'device' or 'device:<name>' body" in capsys.readouterr().err


# ------------------------------------------------------------------------ synthetic truth


def random_T_cam_head(rng: np.random.Generator) -> np.ndarray:
    """The head 0.25-0.35 m in front of a handheld that looks at it from anywhere around."""
    eye = rng.normal(size=3)
    eye *= rng.uniform(0.25, 0.35) / np.linalg.norm(eye)
    up = np.array([0.0, 0.0, 1.0]) + 0.2 * rng.normal(size=3)
    return inv_T(look_at_T_world_cam(eye, np.zeros(3), up))


def own_cov(T_cam_head: np.ndarray) -> np.ndarray:
    """One camera's pose of a few tags (head frame, right perturbation): the image pins the
    head across the view (0.1 mm) and its roll (0.1 deg); its tilts (0.5 deg) and its
    distance along the view ray (3 mm) are poorly known."""
    R = T_cam_head[:3, :3]  # the camera's axes, seen from the head: R.T
    cov = np.zeros((6, 6))
    cov[:3, :3] = R.T @ np.diag(np.square([0.5 * DEG, 0.5 * DEG, 0.1 * DEG])) @ R
    cov[3:, 3:] = R.T @ np.diag(np.square([0.1e-3, 0.1e-3, 3e-3])) @ R
    return cov


RIG_COV = np.diag(np.square([0.15 * DEG] * 3 + [1.0e-3] * 3))  # the rig path: ~isotropic


def perturbed(T: np.ndarray, cov: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    return right_perturb(T, rng.multivariate_normal(np.zeros(6), cov))


def test_offset_is_learned_to_half_a_millimetre_with_outliers_dropped() -> None:
    rng = np.random.default_rng(3)
    T_body_cam = make_T(so3_exp([0.1, -0.2, 3.0]), [0.01, -0.045, -0.012])
    learner = OffsetLearner()
    outliers = 0
    for i in range(200):
        T_cam_head = random_T_cam_head(rng)
        own = perturbed(T_cam_head, own_cov(T_cam_head), rng)
        rig = perturbed(T_body_cam @ T_cam_head, RIG_COV, rng)
        if i % 10 == 3:  # a flipped tag pose or a badly timed rig pose
            own = right_perturb(own, np.array([0.4, 0.0, 0.0, 0.0, 0.02, 0.0]))
            outliers += 1
        est = learner.add(rig, own)
    assert est is not None and est.frames + est.rejected == 200
    assert est.rejected >= 0.9 * outliers
    err_mm = 1000 * np.linalg.norm(est.T_body_cam[:3, 3] - T_body_cam[:3, 3])
    R = est.T_body_cam[:3, :3].T @ T_body_cam[:3, :3]
    err_deg = np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1)))
    assert err_mm < 0.5 and err_deg < 0.1, (err_mm, err_deg)
    assert 1.0 < est.spread_mm < 10.0  # one camera's depth error dominates each pair
    assert est.to_json()["source"] == "learned"


def test_fusion_is_never_worse_than_the_better_source() -> None:
    """On 400 draws from each source's own covariance, the fused pose's error (pixel of a
    scalp point, head position, head rotation) is at most 2 % above the better source's:
    inverse-covariance weighting keeps each source's good directions."""
    rng = np.random.default_rng(7)
    T_body_cam = make_T(np.diag([1.0, -1.0, -1.0]), [0.0, -0.045, -0.012])
    offset_cov = np.diag(np.square([0.1 * DEG] * 3 + [0.3e-3] * 3))
    errors = {"own": [], "rig": [], "fused": []}
    sources = []
    for _ in range(400):
        T_true = random_T_cam_head(rng)
        C_own = own_cov(T_true)
        own = PoseEstimate(perturbed(T_true, C_own, rng), C_own)
        # The rig path: its own noise and the offset's, through rig_T_cam_head.
        T_body_head = perturbed(T_body_cam @ T_true, RIG_COV, rng)
        learned = RigOffset(perturbed(T_body_cam, offset_cov, rng), offset_cov, 100, 1.0, 0.1)
        rig = rig_T_cam_head(RigSample(0.0, T_body_head, RIG_COV), learned)
        fused, source = fuse(own, rig)
        sources.append(source)
        uv_true = project_points(K, np.zeros(5), T_true, POINT_HEAD)
        for key, est in (("own", own), ("rig", rig), ("fused", fused)):
            px = np.linalg.norm(project_points(K, np.zeros(5), est.T, POINT_HEAD) - uv_true)
            mm = 1000 * np.linalg.norm(est.T[:3, 3] - T_true[:3, 3])
            R = est.T[:3, :3].T @ T_true[:3, :3]
            deg = np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1)))
            errors[key].append((px, mm, deg))
    assert sources.count("fused") >= 0.98 * len(sources)
    mean = {k: np.mean(v, axis=0) for k, v in errors.items()}
    for j, what in enumerate(("px", "mm", "deg")):
        better = min(mean["own"][j], mean["rig"][j])
        assert mean["fused"][j] <= 1.02 * better, (what, mean)


def test_sources_that_disagree_are_not_averaged() -> None:
    T = random_T_cam_head(np.random.default_rng(1))
    own = PoseEstimate(T, own_cov(T))
    far = PoseEstimate(right_perturb(T, np.array([0, 0, 0, 0.02, 0, 0])), RIG_COV)
    assert fuse(own, far) == (own, "own")
    assert fuse(None, far) == (far, "rig")
    assert fuse(None, None) == (None, "none")


# ------------------------------------------------------------------------------ rendered

# Twelve steps one way, then back; the head tags are covered from the handheld for the
# last part of the way back (steps 13-20), after 13 frames in which it learns the offset.
PATH = replace(DEMO_PATH, views=12, hidden=(0.55, 0.95))  # the demo's arc, quicker
LEARN, HIDDEN = range(0, 13), range(13, 21)


@pytest.mark.slow
def test_device_tracked_from_the_rig_while_its_camera_sees_no_head_tag() -> None:
    """The simulated handheld's tag is tracked by the rig's cameras, the offset is learned
    while the handheld sees the head too; then, with the head tags covered from it, its
    overlay's stimulation point comes from the rig and lands within 3 px of the truth."""
    assert [f for f in range(21) if PATH.hides_head(f)] == list(HIDDEN)
    # No operator's hand passing the cameras: each frame must show the handheld's tag.
    rig_scene = SimScene(replace(get_params("paper"), events=Events()), 1, image_scale=1 / 3)
    T_body_cam = add_handheld(rig_scene, PATH)
    hh = SimHandheld(seed=1, path=PATH)
    anatomy = Anatomy.load_template()
    icp, _ = simulated_registration(rig_scene.head, anatomy)
    pipeline = NavigationPipeline(rig_scene.rig, anatomy, icp.T_head_mri)
    poses = RigPoses(rig_scene.rig)
    dev = BrowserCameras().register(NAME, PATH.width, PATH.height, hfov_deg=PATH.hfov_deg)
    link = DeviceRigLink(poses, rig_scene.rig, NAME)
    assert link.body == BODY
    tracker = DeviceTracker(dev, rig_scene.rig, None, link)
    errors_px, sources = [], []
    try:
        for f in [*LEARN, *HIDDEN]:
            t_s = rig_scene.state(f).timestamp_s
            jpeg = {
                c: cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 90])[1].tobytes()
                for c, img in rig_scene.render(f).items()
            }
            st = pipeline.step(
                FrameSet(f, t_s, {c: CameraFrame(c, t_s, jpeg=d) for c, d in jpeg.items()})
            )
            assert st.result.bodies[BODY] is not None, f"frame {f}: the rig lost the handheld"
            poses.remember(st)
            img = hh.render(f)
            data = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 90])[1].tobytes()
            view = tracker.step(CameraFrame(NAME, t_s, jpeg=data), st)
            sources.append(view.source)
            if f in HIDDEN:
                assert view.tags == (), f"frame {f}: the handheld still sees {view.tags}"
                assert view.overlay["stim_px"] is not None, f"frame {f}: no overlay"
                T_head_coil = rig_scene.state(f).T_head_coil
                stim = stimulation_point(anatomy, T_head_coil, icp.T_head_mri)
                uv = project_points(dev.model.K, dev.model.dist, hh.T_cam_head(f), stim.point_head)
                errors_px.append(float(np.linalg.norm(np.array(view.overlay["stim_px"]) - uv)))
    finally:
        rig_scene.close()
        hh.close()
    assert sources[: len(LEARN)].count("own") >= 9  # learning: 10 frames before the offset
    assert "fused" in sources[: len(LEARN)]
    assert sources[len(LEARN) :] == ["rig"] * len(HIDDEN)
    off = link.offset
    assert off is not None and off.frames >= 10
    # The learned offset against the simulated truth: within 3 mm and 1 deg (each pair's
    # own pose is one camera's, up to 2 tags, at 0.28 m).
    err_mm = 1000 * np.linalg.norm(off.T_body_cam[:3, 3] - T_body_cam[:3, 3])
    R = off.T_body_cam[:3, :3].T @ T_body_cam[:3, :3]
    err_deg = np.degrees(np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1)))
    assert err_mm < 3.0 and err_deg < 1.0, (err_mm, err_deg)
    assert max(errors_px) < 3.0, errors_px


@pytest.mark.slow
def test_the_demo_with_the_simulated_handheld_fuses_its_two_poses() -> None:
    """``navapp demo --device sim``: the simulated handheld's images, fetched and uploaded
    as the device page does, are posed from their own view and the rig's, fused once the
    offset is learned, and ``/api/status`` says so."""
    th, server = start_demo(
        image_scale=1 / 3, loop_s=1.0, handheld_body=True, handheld=HandheldFeed(seed=1)
    )
    try:
        app = server.app
        assert BODY in app.rig.bodies
        assert wait_until(lambda: app.frames_tracked > 10, 60)
        port = server.port
        r = send(port, "POST", "/api/devices", {"name": NAME, "width": 640, "height": 360})
        assert r.status == 201, r.body
        sources = []
        for _ in range(30):
            jpeg = send(port, "GET", "/api/sim/handheld.jpg")
            assert jpeg.status == 200
            r = send(port, "POST", f"/api/cameras/{NAME}/upload", jpeg.body, "image/jpeg")
            assert r.status == 200, r.body
            sources.append(r.json["source"])
        device = send(port, "GET", "/api/status").json["devices"][NAME]
    finally:
        th.stop()
    assert sources.count("fused") >= 5, sources
    assert device["source"] in ("own", "rig", "fused")
    offset = device["rig_offset"]
    assert offset["body"] == BODY and offset["source"] == "learned"
    assert offset["frames"] >= 10 and offset["spread_mm"] < 5.0, offset
