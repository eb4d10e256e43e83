"""The synthetic rig: truth equals projection, real detectors agree with the truth, the
occlusion truth matches the pixels, and the recording reads back."""

from __future__ import annotations

import json
import os
from dataclasses import replace

import cv2
import numpy as np
import pytest
import trimesh

from navapp.coilmesh import MeshPart
from navapp.config import TagSpec, load_rig
from navapp.geometry import inv_T, make_T, project_points, tag_corners_tag, transform_points
from navapp.recording import Recording
from navapp.sim import SimScene, get_params, simulate
from navapp.sim.presets import CoilTargetSpec, Motion

ARUCO_DICT = cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_APRILTAG_36h11)


@pytest.fixture(scope="module")
def paper() -> SimScene:
    with SimScene("paper", 1) as scene:
        yield scene


@pytest.fixture(scope="module")
def paper_half() -> SimScene:
    with SimScene("paper", 1, image_scale=0.5) as scene:
        yield scene


@pytest.fixture(scope="module")
def apriltag():
    """One long-lived detector for the module (making one builds the decode tables)."""
    pyapriltags = pytest.importorskip("pyapriltags")
    return pyapriltags.Detector(families="tag36h11", quad_decimate=1.0, refine_edges=True)


def jpeg_gray(img: np.ndarray, quality: int) -> np.ndarray:
    """What a tracker reads from a recording: the JPEG-compressed image, in grey."""
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, quality])
    assert ok
    return cv2.imdecode(buf, cv2.IMREAD_GRAYSCALE)


def apriltag_corners(detector, gray: np.ndarray) -> dict[int, np.ndarray]:
    """AprilTag 3 corners converted to OpenCV's order and pixel convention (docs/design.md)."""
    return {d.tag_id: d.corners[[1, 0, 3, 2]] - 0.5 for d in detector.detect(gray)}


def aruco_corners(gray: np.ndarray, subpix: bool) -> dict[int, np.ndarray]:
    params = cv2.aruco.DetectorParameters()
    if subpix:
        params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    corners, ids, _ = cv2.aruco.ArucoDetector(ARUCO_DICT, params).detectMarkers(gray)
    if ids is None:
        return {}
    return {int(i): c.reshape(4, 2) for c, i in zip(corners, ids.ravel(), strict=True)}


def min_edge_px(corners: np.ndarray) -> float:
    return float(np.min(np.linalg.norm(corners - np.roll(corners, 1, axis=0), axis=1)))


def test_truth_corners_are_the_projected_tag_corners(paper_half):
    sc = paper_half
    seen = 0
    for f in (0, 37, 80, 161):
        st, truth = sc.state(f), sc.truth(f)
        for cam in sc.rig.cameras:
            T_cam_world = inv_T(cam.T_world_cam)
            for body in sc.rig.bodies.values():
                for tag in body.tags:
                    T_world_tag = st.T_world_body[body.name] @ tag.T_body_tag
                    p_world = transform_points(T_world_tag, tag_corners_tag(tag.size_m))
                    uv = project_points(cam.K, cam.dist, T_cam_world, p_world)
                    t = truth[cam.name].tags[tag.id]
                    in_image = np.all((uv >= -0.5) & (uv <= [cam.width - 0.5, cam.height - 0.5]))
                    front = np.all(transform_points(T_cam_world, p_world)[:, 2] > 0)
                    if t.corners_px is None:
                        assert not (in_image and front), (f, cam.name, tag.id)
                    else:
                        np.testing.assert_allclose(t.corners_px, uv, atol=1e-9)
                        seen += 1
                    if t.state == "full":
                        assert t.angle_deg < 80 and t.visible_fraction == 1.0
    assert seen > 20


def test_detectors_agree_with_truth_corners(paper, apriltag):
    """Full-resolution paper preset, through JPEG: corner order and sub-pixel position.

    AprilTag 3 is the reference (~0.06 px median); OpenCV's aruco without refinement puts
    corners ~0.5 px inside each edge (its boundary-pixel convention), with sub-pixel
    refinement it is within ~0.5 px.
    """
    q = paper.params.sensor.jpeg_quality
    err = {"apriltag": [], "aruco_subpix": [], "aruco_inward": []}
    n_full = 0
    for f in (0, 66):
        images, truth = paper.render_with_truth(f)
        for cam, img in images.items():
            gray = jpeg_gray(img, q)
            full = {i: t for i, t in truth[cam].tags.items() if t.state == "full"}
            n_full += len(full)
            at = apriltag_corners(apriltag, gray)
            sp = aruco_corners(gray, subpix=True)
            raw = aruco_corners(gray, subpix=False)
            for i, t in full.items():
                assert i in at and i in sp and i in raw, (f, cam, i)
                err["apriltag"] += list(np.linalg.norm(at[i] - t.corners_px, axis=1))
                err["aruco_subpix"] += list(np.linalg.norm(sp[i] - t.corners_px, axis=1))
                outward = t.corners_px - t.corners_px.mean(axis=0)
                outward /= np.linalg.norm(outward, axis=1, keepdims=True)
                err["aruco_inward"] += list(np.sum((raw[i] - t.corners_px) * outward, axis=1))
    assert n_full >= 8
    at, sp, inward = (np.array(err[k]) for k in ("apriltag", "aruco_subpix", "aruco_inward"))
    assert np.median(at) < 0.12 and np.max(at) < 0.4, (np.median(at), np.max(at))
    # The front camera sees the cheek tags at 72 deg: aruco's refined corners are off by up
    # to 1.24 px there (under 0.6 px on the earlier rig).
    assert np.median(sp) < 0.45 and np.max(sp) < 1.3, (np.median(sp), np.max(sp))
    # 0.5 px inside both edges is 0.71 px along the diagonal of a square tag.
    assert -0.9 < np.median(inward) < -0.35, np.median(inward)


def test_full_tags_are_detected_and_hidden_ones_are_not(paper_half, apriltag):
    """The visibility truth is what the pixels show, including hand and camera blocking."""
    sc = paper_half
    q = sc.params.sensor.jpeg_quality
    counts = {"full": 0, "full_detected": 0, "hidden_facing": 0}
    for f in (0, 14, 22, 30, 50, 90, 140, 200, 232):
        images, truth = sc.render_with_truth(f)
        for cam, img in images.items():
            found = apriltag_corners(apriltag, jpeg_gray(img, q))
            for i, t in truth[cam].tags.items():
                if t.state == "full":
                    counts["full"] += 1
                    counts["full_detected"] += i in found
                    if t.angle_deg < 65 and min_edge_px(t.corners_px) >= 20:
                        assert i in found, (f, cam, i, t)
                elif t.state == "hidden":
                    assert i not in found, (f, cam, i, t)
                    counts["hidden_facing"] += t.angle_deg < 80 and t.corners_px is not None
    assert counts["full_detected"] >= 0.9 * counts["full"], counts
    assert counts["hidden_facing"] > 0, "no occlusion in the sampled frames"


def test_blocked_camera_yields_no_detections(paper_half, apriltag):
    sc = paper_half
    blocked = [e for e in sc.events.in_range(0, 60) if e.kind == "blocked"]
    assert blocked, "the paper preset blocks a camera in its first two seconds"
    ev = blocked[0]
    f = (ev.start + ev.stop) // 2
    name = sc.rig.cameras[ev.camera].name
    images, truth = sc.render_with_truth(f)
    assert truth[name].blocked
    assert all(t.state == "hidden" for t in truth[name].tags.values())
    gray = jpeg_gray(images[name], 90)
    assert gray.mean() < 40
    assert not apriltag_corners(apriltag, gray)
    assert not aruco_corners(gray, subpix=False)
    others = [c for c in truth if c != name]
    assert any(t.state == "full" for c in others for t in truth[c].tags.values())


def test_coil_hides_the_head_tag_under_it(apriltag):
    """Coil parked on the forehead tag: in view geometrically, but covered by the coil.

    Only slivers show through the V-shaped gap between the wings, as they would.
    """
    p = get_params("static")
    forehead = next(t for t in p.head_tags if t.name == "forehead")
    target = CoilTargetSpec("on_forehead", forehead.direction_head, (-1.0, -1.0, 0.0))
    p = replace(p, coil_targets=(target,))
    with SimScene(p, 0, image_scale=0.5) as sc:
        images, truth = sc.render_with_truth(0)
    facing = 0
    for cam, img in images.items():
        t = truth[cam].tags[forehead.id]
        assert t.state != "full" and t.visible_fraction < 0.1, (cam, t)
        facing += t.angle_deg < 80 and t.corners_px is not None
        assert forehead.id not in apriltag_corners(apriltag, jpeg_gray(img, 95))
    assert facing >= 1


def test_determinism_and_random_access():
    with SimScene("paper", 3, image_scale=0.25) as a, SimScene("paper", 3, image_scale=0.25) as b:
        img_a = a.render(7)
        b.render(30)
        img_b = b.render(7)
        for cam in img_a:
            np.testing.assert_array_equal(img_a[cam], img_b[cam])
        np.testing.assert_array_equal(a.state(123).T_head_coil, b.state(123).T_head_coil)
        assert a.truth(7)["cam0"].to_json() == b.truth(7)["cam0"].to_json()
    with SimScene("paper", 4, image_scale=0.25) as c:
        assert not np.array_equal(c.render(7)["cam0"], img_a["cam0"])
        assert not np.allclose(c.state(50).T_world_body["head"], a.state(50).T_world_body["head"])


def test_static_preset_only_noise_varies():
    with SimScene("static", 2, image_scale=0.5) as sc:
        s0, s1 = sc.state(0), sc.state(17)
        for body in s0.T_world_body:
            np.testing.assert_array_equal(s0.T_world_body[body], s1.T_world_body[body])
        i0, i1 = sc.render(0)["cam0"], sc.render(17)["cam0"]
    diff = i0.astype(float) - i1.astype(float)
    assert 1.0 < diff.std() < 10.0  # sensor noise, nothing else
    assert abs(diff.mean()) < 0.5


def test_coil_touches_the_scalp_with_the_handle_backwards():
    with SimScene("static", 0, image_scale=0.25) as sc:
        T = sc.state(0).T_head_coil
        p, n = sc.head.surface(T[:3, 3])
    np.testing.assert_allclose(T[:3, 3], p, atol=1e-9)  # origin on the scalp
    np.testing.assert_allclose(T[:3, 2], -n, atol=1e-9)  # +z into the head
    handle = T[:3, 0]
    assert handle[1] < -0.3  # +x along the handle, pointing backwards (-y of the head)
    horizontal = handle[:2] / np.linalg.norm(handle[:2])
    assert np.degrees(np.arccos(-horizontal[1])) == pytest.approx(45.0, abs=1.0)  # from above


def test_head_tags_are_tangent_and_clear_of_the_skin(paper_half):
    sc = paper_half
    for tag in sc.rig.bodies["head"].tags:
        c = tag.T_body_tag[:3, 3]
        _, n = sc.head.surface(c)
        assert np.degrees(np.arccos(np.clip(n @ tag.T_body_tag[:3, 2], -1, 1))) < 5.0
        _, gap, _ = trimesh.proximity.closest_point(sc.head.mesh, c[None])
        assert 0.002 - 1e-6 <= gap[0] < 0.01
        assert tag.T_body_tag[2, 1] > 0.5  # y of the printed image points up the head


def test_moving_coil_and_swaying_head(paper_half):
    sc = paper_half
    heads = np.array([sc.state(f).T_world_body["head"][:3, 3] for f in range(0, 600, 10)])
    spread = heads.max(axis=0) - heads.min(axis=0)
    assert 0.005 < spread.max() < 0.05
    coils = np.array([sc.state(f).T_head_coil[:3, 3] for f in range(0, 600, 10)])
    assert np.ptp(coils, axis=0).max() > 0.05  # visits several targets
    st = sc.state(75)
    np.testing.assert_allclose(
        st.T_head_coil, inv_T(st.T_world_body["head"]) @ st.T_world_body["coil"], atol=1e-12
    )


def test_add_a_pointer_body(apriltag):
    with SimScene("static", 0, image_scale=0.5) as sc:
        head = sc.state(0).T_world_body["head"]
        cam = sc.rig.cameras[0].T_world_cam
        # A tagged paddle half-way between the head and cam0, facing the camera.
        centre = 0.5 * (head[:3, 3] + cam[:3, 3])
        T_world_pointer = make_T(cam[:3, :3] @ np.diag([1.0, -1.0, -1.0]), centre)
        paddle = trimesh.creation.box(extents=[0.05, 0.05, 0.004])
        part = MeshPart.from_trimesh("paddle", paddle, (0.3, 0.3, 0.3))
        tag = TagSpec(9, 0.03, make_T(np.eye(3), [0.0, 0.0, 0.0025]))
        sc.add_body("pointer", [part], [tag], lambda t: T_world_pointer)
        assert "pointer" in sc.rig.bodies
        images, truth = sc.render_with_truth(0)
        t = truth["cam0"].tags[9]
        assert t.state == "full"
        found = apriltag_corners(apriltag, jpeg_gray(images["cam0"], 95))
        assert 9 in found
        np.testing.assert_allclose(found[9], t.corners_px, atol=0.5)
        with pytest.raises(ValueError, match="already used"):
            sc.add_body("other", [part], [tag], lambda t: T_world_pointer)


def test_hard_preset_renders(apriltag):
    with SimScene("hard", 1, image_scale=0.5) as sc:
        assert sc.params.sensor.motion_blur_exposure_s > 0
        images, truth = sc.render_with_truth(40)
    assert set(images) == {"cam0", "cam1", "cam2"}
    assert all(img.shape == (540, 960, 3) and img.dtype == np.uint8 for img in images.values())
    assert any(t.state == "full" for c in truth.values() for t in c.tags.values())


def test_simulate_writes_a_readable_recording_with_truth(tmp_path):
    out = tmp_path / "rec"
    simulate(out, "paper", 3, 5, image_scale=0.25)
    rec = Recording.open(out)
    assert [fr.index for fr in rec.frames] == [0, 1, 2]
    assert rec.frames[2].timestamp_s == pytest.approx(2 / 30, abs=1e-6)
    assert not rec.warnings
    assert rec.rig.has_extrinsics
    for cam in rec.rig.camera_names:
        assert rec.read_gray(1, cam).shape == (270, 480)
    truth_rig = load_rig(out / "truth" / "rig.json")
    assert set(truth_rig.bodies) == {"head", "coil"}
    poses = [json.loads(line) for line in (out / "truth" / "poses.jsonl").read_text().splitlines()]
    assert [p["frame"] for p in poses] == [0, 1, 2]
    p = poses[1]
    Th, Tc, Thc = (np.array(p[k]) for k in ("T_world_head", "T_world_coil", "T_head_coil"))
    np.testing.assert_allclose(Thc, inv_T(Th) @ Tc, atol=1e-9)
    vis = [
        json.loads(line) for line in (out / "truth" / "visibility.jsonl").read_text().splitlines()
    ]
    assert len(vis) == 3 and set(vis[0]["cameras"]) == set(rec.rig.camera_names)
    states = [t["state"] for c in vis[0]["cameras"].values() for t in c["tags"].values()]
    assert set(states) <= {"full", "partial", "hidden"} and "full" in states
    for c in vis[0]["cameras"].values():
        for t in c["tags"].values():
            if t["state"] == "full":
                assert np.array(t["corners_px"]).shape == (4, 2)
    scene = json.loads((out / "truth" / "scene.json").read_text())
    assert scene["preset"] == "paper" and scene["seed"] == 5 and scene["frames"] == 3
    with pytest.raises(FileExistsError):
        simulate(out, "paper", 3, 5, image_scale=0.25)


def test_noextrinsics_hides_camera_poses_from_the_recording(tmp_path):
    with SimScene("noextrinsics", 1, image_scale=0.25) as sc:
        assert all(c.T_world_cam is None for c in sc.rig_for_recording.cameras)
        assert all(c.T_world_cam is not None for c in sc.rig.cameras)
    out = tmp_path / "rec"
    simulate(out, "noextrinsics", 1, 1, image_scale=0.25)
    raw = json.loads((out / "rig.json").read_text())
    assert all(c["T_world_cam"] is None for c in raw["cameras"])
    assert not Recording.open(out).rig.has_extrinsics
    assert load_rig(out / "truth" / "rig.json").has_extrinsics


def test_unknown_preset_is_named():
    with pytest.raises(ValueError, match="paper"):
        SimScene("nope", 0)


def test_presets_match_the_paper_rig(paper):
    cams = paper.rig.cameras
    assert len(cams) == 3
    for c in cams:
        assert (c.width, c.height) == (1920, 1080)
        assert c.fx == pytest.approx(960 / np.tan(np.radians(32.5)))
        assert 0 < abs(c.K[0, 2] - 959.5) < 10 and len(c.dist) == 5
    head = paper.state(0).T_world_body["head"][:3, 3]
    d = sorted(float(np.linalg.norm(c.T_world_cam[:3, 3] - head)) for c in cams)
    assert d[0] >= 0.3 and d[-1] <= 0.8
    sizes = {b: {t.size_m for t in body.tags} for b, body in paper.rig.bodies.items()}
    assert sizes == {"head": {0.024}, "coil": {0.03}}
    assert len(paper.rig.bodies["head"].tags) == 4
    assert isinstance(get_params("paper").motion, Motion)


def test_ray_cache_inverts_the_lens_model():
    """Pixel -> ray -> pixel is exact over the whole image, even with strong distortion."""
    with SimScene("hard", 0, image_scale=0.25) as sc:
        for r in sc.renderers:
            cam = r.cam
            g = r.rays.corners(0, cam.height, 0, cam.width).astype(float)
            xyz = np.concatenate([g, np.ones(g.shape[:2] + (1,))], axis=2)
            uv = project_points(cam.K, cam.dist, np.eye(4), xyz)
            jj, ii = np.mgrid[0 : cam.height + 1, 0 : cam.width + 1]
            np.testing.assert_allclose(uv[..., 0], ii - 0.5, atol=2e-3)
            np.testing.assert_allclose(uv[..., 1], jj - 0.5, atol=2e-3)
            corner = np.hypot(*g[0, 0])
            assert r.r_valid > corner  # the whole image is inside the one-to-one zone


def test_lens_that_folds_inside_the_image_is_rejected():
    from navapp.sim.render import valid_radius

    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    with pytest.raises(ValueError, match="folds"):
        valid_radius(K, np.array([-0.9, 0.0, 0.0, 0.0, 0.0]), 640, 480)


def test_template_scalp_is_a_drop_in_head(apriltag):
    """The head hook: the anatomy's scalp mesh (head frame, metres) replaces the ellipsoid."""
    from pathlib import Path

    from navapp.sim.presets import HeadSpec

    scalp = Path(__file__).resolve().parents[1] / "assets" / "brain" / "scalp.ply"
    if not scalp.exists():
        pytest.skip("assets/brain/scalp.ply is not present")
    p = replace(get_params("static"), head=HeadSpec(mesh_path=str(scalp)))
    with SimScene(p, 0, image_scale=0.5) as sc:
        assert sc.head.description["kind"] == "mesh"
        T = sc.state(0).T_head_coil
        _, gap, _ = trimesh.proximity.closest_point(sc.head.mesh, T[:3, 3][None])
        assert gap[0] < 1e-6  # the coil touches the template scalp
        images, truth = sc.render_with_truth(0)
    n_full = 0
    for cam, img in images.items():
        found = apriltag_corners(apriltag, jpeg_gray(img, 95))
        for i, t in truth[cam].tags.items():
            if t.state == "full" and t.angle_deg < 65 and min_edge_px(t.corners_px) >= 20:
                n_full += 1
                assert i in found, (cam, i)
    assert n_full >= 4


@pytest.mark.slow  # a subprocess that renders
@pytest.mark.skipif(not hasattr(os, "SCHED_IDLE"), reason="Linux scheduling policy")
def test_demo_clip_renderer_runs_only_on_idle_cpu():
    """The live demo's renderer child must never delay tracking: SCHED_IDLE, every thread."""
    from navapp.sim.live_source import SimLoopSource

    source = SimLoopSource("paper", 1, image_scale=0.25, loop_s=20.0)  # still rendering
    source.start()
    try:
        assert source.wait_frames(1, 120), source.render_error
        pid = source._proc.pid
        threads = [int(t) for t in os.listdir(f"/proc/{pid}/task")]
        assert len(threads) > 1  # the scene renders its cameras in threads of its own
        assert {os.sched_getscheduler(t) for t in threads} == {os.SCHED_IDLE}
    finally:
        source.close()
