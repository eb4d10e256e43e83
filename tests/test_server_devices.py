"""Browser cameras as AR devices, live recording, the websocket Origin check and the QR
link, on one simulated service.

The device frames are rendered by the simulator from cameras that are not in the fixed
rig (a tablet with the default field-of-view guess, a phone in portrait with a
calibration file), for the same motion (preset and seed) as the demo's clip.
"""

from __future__ import annotations

import asyncio
import json
import threading
import time
import urllib.error
import urllib.request
from dataclasses import replace

import cv2
import numpy as np
import pytest
import viser
import websockets

from navapp.calibration.intrinsics import CameraIntrinsics, save_calibration
from navapp.cameras.live_recording import LiveRecorder
from navapp.frames import CameraFrame, FrameSet
from navapp.geometry import inv_T, project_points
from navapp.offline import track_to_file
from navapp.recording import Recording
from navapp.server.launch import demo_app
from navapp.server.service.loop_thread import AppThread, wait_until
from navapp.server.web.server import Server
from navapp.sim import SimScene
from navapp.sim.presets import CameraSpec, Events, get_params
from navapp.targeting import stimulation_point

SEED = 1
DEVICES = (
    CameraSpec("tablet", 0.42, -15.0, 40.0, width=640, height=360, hfov_deg=65.0),
    CameraSpec(
        "phone", 0.38, 25.0, 35.0, width=360, height=480, hfov_deg=50.0, dist=(-0.04, 0.01, 0, 0, 0)
    ),
)
FRAMES = (4, 12, 20)


@pytest.fixture(scope="module")
def devices(tmp_path_factory):
    """The device cameras' truth and their rendered frames, as JPEG."""
    params = replace(get_params("paper"), cameras=DEVICES, events=Events())
    scene = SimScene(params, SEED)
    jpegs = {}
    for f in FRAMES:
        for cam, img in scene.render(f).items():
            jpegs[cam, f] = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, 90])[1].tobytes()
    phone = scene.rig.camera("phone")
    cal = tmp_path_factory.mktemp("cal") / "phone.json"
    save_calibration(CameraIntrinsics(phone.width, phone.height, phone.K, phone.dist), cal)
    yield scene, jpegs, cal
    scene.close()


@pytest.fixture(scope="module")
def service(devices):
    _, _, cal = devices

    async def main() -> Server:
        app = demo_app(seed=SEED, image_scale=1 / 3, loop_s=1.0)
        return await Server(app, "127.0.0.1", 0, device_calibrations={"phone": str(cal)}).start()

    th = AppThread(main)
    server = th.start(timeout_s=60)
    assert wait_until(lambda: server.app.frames_tracked > 10, 60)
    yield th, server
    th.stop()


def call(server: Server, path: str, data: bytes | dict | None = None, method: str | None = None):
    if isinstance(data, dict):
        data = json.dumps(data).encode()
    headers = {"Content-Type": "application/json"} if data is not None else {}
    req = urllib.request.Request(
        f"http://127.0.0.1:{server.port}{path}", data, headers, method=method
    )
    try:
        with urllib.request.urlopen(req, timeout=20) as r:
            body = r.read()
            ctype = r.headers["Content-Type"]
            return r.status, json.loads(body) if "json" in ctype else body
    except urllib.error.HTTPError as e:
        return e.code, json.loads(e.read())


def test_device_overlay_matches_simulated_truth(service, devices) -> None:
    _, server = service
    scene, jpegs, _ = devices
    app = server.app
    code, tablet = call(server, "/api/devices", {"name": "tablet", "width": 640, "height": 360})
    assert code == 201 and tablet["intrinsics"].startswith("guess")
    code, phone = call(server, "/api/devices", {"name": "phone", "width": 360, "height": 480})
    assert code == 201 and phone["intrinsics"].startswith("calibration")
    errors_px, pose_mm = [], []
    for name in ("tablet", "phone"):
        spec = next(d for d in DEVICES if d.name == name)
        K = np.array(tablet["K"] if name == "tablet" else phone["K"])
        dist = np.array(tablet["dist"] if name == "tablet" else phone["dist"])
        for f in FRAMES:
            code, v = call(server, f"/api/cameras/{name}/upload", jpegs[name, f], "POST")
            assert code == 200, v
            assert v["tracked"], f"{name} frame {f}: head not found ({v['tags']})"
            assert v["overlay"]["stim_px"] is not None
            # Truth: the stimulation point of the true coil pose of the frame the overlay
            # was drawn from (same registration), seen by the true device camera.
            T_head_coil = scene.state(v["state_source_frame"]).T_head_coil
            stim = stimulation_point(app.anatomy, T_head_coil, app.navigator.T_head_mri)
            T_world_cam = scene.rig.camera(name).T_world_cam
            T_cam_head = inv_T(T_world_cam) @ scene.state(f).T_world_body["head"]
            uv = project_points(K, dist, T_cam_head, stim.point_head)
            errors_px.append(float(np.linalg.norm(np.array(v["overlay"]["stim_px"]) - uv)))
            assert v["T_world_cam"] is not None
            # The fixed rig tracks the head at its own frame: compare where it was then.
            T_wh_live = scene.state(v["state_source_frame"]).T_world_body["head"]
            T_true = T_wh_live @ inv_T(T_cam_head)
            pose_mm.append(
                1000 * float(np.linalg.norm(np.array(v["T_world_cam"])[:3, 3] - T_true[:3, 3]))
            )
        assert spec.name == name
    print(f"device overlay: stim px error max {max(errors_px):.2f}, mean {np.mean(errors_px):.2f}")
    print(f"device pose: position error max {max(pose_mm):.1f} mm")
    assert max(errors_px) < 3.0
    assert max(pose_mm) < 15.0
    code, img = call(server, "/api/devices/tablet/frame.jpg")
    assert code == 200
    assert cv2.imdecode(np.frombuffer(img, np.uint8), cv2.IMREAD_COLOR).shape == (360, 640, 3)
    code, st = call(server, "/api/status")
    assert st["devices"]["tablet"]["tracked"] and st["devices"]["phone"]["frames"] == len(FRAMES)


def test_device_bad_input_gets_clear_errors(service, devices) -> None:
    _, server = service
    _, jpegs, _ = devices
    call(server, "/api/devices", {"name": "tablet", "width": 640, "height": 360})
    small = cv2.imencode(".jpg", np.zeros((180, 320, 3), np.uint8))[1].tobytes()
    code, body = call(server, "/api/cameras/tablet/upload", small, "POST")
    assert code == 400 and "320x180" in body["error"] and "640x360" in body["error"]
    code, body = call(server, "/api/cameras/tablet/upload", b"not a jpeg at all", "POST")
    assert code == 400 and "JPEG" in body["error"]
    code, body = call(server, "/api/cameras/ghost/upload", jpegs["tablet", 4], "POST")
    assert code == 404 and "ghost" in body["error"]
    code, body = call(server, "/api/cameras/cam0/upload", jpegs["tablet", 4], "POST")
    assert code == 400 and "fixed camera" in body["error"]
    code, body = call(server, "/api/devices", {"name": "../x", "width": 640, "height": 360})
    assert code == 400 and "name" in body["error"]
    code, body = call(server, "/api/devices", {"name": "cam1", "width": 640, "height": 360})
    assert code == 400 and "fixed camera" in body["error"]
    code, body = call(server, "/api/devices", {"name": "phone", "width": 640, "height": 480})
    assert code == 400 and "calibrated at 360x480" in body["error"]
    code, body = call(server, "/api/devices", {"name": "t2", "width": "wide", "height": 360})
    assert code == 400 and "width" in body["error"]
    code, st = call(server, "/api/status")
    assert code == 200 and st["devices"]["tablet"]["refused"] >= 2


def test_recording_of_the_demo_retracks_offline(service, tmp_path) -> None:
    _, server = service
    app = server.app
    n0 = app.frames_tracked
    t0 = time.monotonic()
    code, rec = call(server, "/api/recording/start", {"name": "take1"})
    assert code == 201 and rec["recording"]
    code, body = call(server, "/api/recording/start", {})
    assert code == 400 and "already recording" in body["error"]
    assert wait_until(lambda: app.recorder is not None and app.recorder.written >= 45, 30)
    code, done = call(server, "/api/recording/stop", {})
    rate = (app.frames_tracked - n0) / (time.monotonic() - t0)
    assert code == 200 and not done["recording"]
    last = done["last"]
    print(
        f"recorded {last['frames_written']} frame sets, dropped {last['frames_dropped']}; "
        f"tracking meanwhile {rate:.1f} fps"
    )
    rec_dir = app.session_dir / "recordings" / "take1"
    assert Recording.open(rec_dir).frames[-1].index == last["frames_written"] - 1
    summary = track_to_file(rec_dir, tmp_path / "poses.jsonl", progress=False)
    assert summary.frames == last["frames_written"] and summary.skipped_images == 0
    assert summary.frames_with["head"] == summary.frames
    # The coil's one tag is small in these reduced frames, and the simulated hand passes
    # in front of the camera that sees it best for about a second: 1.5 s of recording
    # always holds some coil frames, not always half.
    print(f"re-tracked: coil in {summary.frames_with['coil']}/{summary.frames} frames")
    assert summary.frames_with["coil"] >= 0.2 * summary.frames
    lines = [json.loads(x) for x in (tmp_path / "poses.jsonl").read_text().splitlines()]
    assert lines[0]["timestamp_s"] == 0.0 and lines[-1]["timestamp_s"] > 1.0
    code, body = call(server, "/api/recording/stop", {})
    assert code == 400 and "not recording" in body["error"]


def test_recorder_drops_instead_of_blocking(tmp_path) -> None:
    """With the disk held (the writer waits on a gate), every offer returns at once:
    one frame set in the writer, ``pending`` in the buffer, the rest dropped and counted."""
    rig = SimScene("paper", 0, image_scale=0.25).rig
    jpeg = cv2.imencode(".jpg", np.zeros((270, 480, 3), np.uint8))[1].tobytes()
    rec = LiveRecorder(tmp_path / "r", rig, pending=1)
    disk = threading.Event()
    write_frame = rec.writer.write_frame

    def held_write(*args) -> None:
        disk.wait()
        write_frame(*args)

    rec.writer.write_frame = held_write
    taken = []
    for i in range(300):
        fs = FrameSet(i, i / 30, {c: CameraFrame(c, i / 30, jpeg=jpeg) for c in rig.camera_names})
        taken.append(rec.offer(fs))  # a blocking offer would hang here, the disk being held
    assert 1 <= sum(taken) <= 2 and taken[0]
    assert rec.dropped == 300 - sum(taken)
    disk.set()
    st = rec.stop()
    assert st.frames_written == sum(taken) and st.frames_dropped == 300 - sum(taken)
    assert len(Recording.open(tmp_path / "r").frames) == st.frames_written


def test_viser_websocket_refuses_other_origins(service) -> None:
    _, server = service
    url = f"ws://127.0.0.1:{server.port}/viser/"

    async def try_origin(origin: str | None) -> bool:
        try:
            ws = await websockets.connect(
                url, origin=origin, open_timeout=10, subprotocols=[f"viser-v{viser.__version__}"]
            )
        except websockets.exceptions.InvalidStatus as e:
            assert e.response.status_code == 403
            return False
        await ws.close()
        return True

    assert asyncio.run(try_origin(f"http://127.0.0.1:{server.port}"))
    assert not asyncio.run(try_origin("http://evil.example"))
    assert not asyncio.run(try_origin(f"https://127.0.0.1:{server.port}"))


def test_qr_code_carries_the_link(service) -> None:
    _, server = service
    code, png = call(server, "/api/qr.png")
    assert code == 200
    img = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_GRAYSCALE)
    text, _, _ = cv2.QRCodeDetector().detectAndDecode(img)
    assert text == server.url


def test_device_overlay_paints_the_brain_from_the_device_pose(service, devices) -> None:
    """The brain in a device's overlay lies where the full cortex projects through that
    device's true pose and intrinsics (simulator truth), in the JSON and in the frame."""
    _, server = service
    scene, jpegs, _ = devices
    app = server.app
    cortex = app.anatomy.cortex
    centroid_px, iou, brain_ms = [], [], []
    for name, size in (("tablet", (640, 360)), ("phone", (360, 480))):
        code, dev = call(
            server, "/api/devices", {"name": name, "width": size[0], "height": size[1]}
        )
        assert code == 201
        K, dist = np.array(dev["K"]), np.array(dev["dist"])
        for f in FRAMES:
            code, v = call(server, f"/api/cameras/{name}/upload", jpegs[name, f], "POST")
            assert code == 200 and v["tracked"], v
            T_cam_head = (
                inv_T(scene.rig.camera(name).T_world_cam) @ scene.state(f).T_world_body["head"]
            )
            uv = project_points(K, dist, T_cam_head @ app.navigator.T_head_mri, cortex.vertices)
            truth = np.zeros((size[1], size[0]), np.uint8)
            for tri in np.round(uv[cortex.faces] * 16).astype(np.int32):
                cv2.fillConvexPoly(truth, tri, 1, cv2.LINE_8, 4)
            got = np.zeros_like(truth)
            polys = [np.array(p, np.int32) for p in v["overlay"]["brain_outline_px"]]
            assert polys, "no brain outline in the overlay"
            cv2.fillPoly(got, polys, 1)

            def centroid(m: np.ndarray) -> np.ndarray:
                ys, xs = np.nonzero(m)
                return np.array([xs.mean(), ys.mean()])

            centroid_px.append(float(np.linalg.norm(centroid(got) - centroid(truth))))
            iou.append(float((got & truth).sum() / (got | truth).sum()))
            brain_ms.append(v["brain_ms"])
        # The returned frame: the brain tints the image inside the outline, not outside.
        code, img = call(server, f"/api/devices/{name}/frame.jpg")
        assert code == 200
        shown = cv2.imdecode(np.frombuffer(img, np.uint8), cv2.IMREAD_COLOR).astype(int)
        raw = cv2.imdecode(np.frombuffer(jpegs[name, FRAMES[-1]], np.uint8), cv2.IMREAD_COLOR)
        diff = np.abs(shown - raw.astype(int)).sum(axis=2)
        k = np.ones((9, 9), np.uint8)
        assert np.median(diff[cv2.erode(truth, k) > 0]) > 30
        assert np.median(diff[cv2.dilate(truth, k) == 0]) < 10
    print(
        f"device brain: centroid error max {max(centroid_px):.2f} px, IoU min {min(iou):.3f}, "
        f"render {np.median(brain_ms):.1f} ms median, {max(brain_ms):.1f} ms max"
    )
    assert max(centroid_px) < 3.0
    assert min(iou) > 0.85  # speed is for benchmarks/bench_server_latency.py, not a test


def test_device_answer_carries_its_camera_and_head_frame_scene(service, devices) -> None:
    """What the device page draws a frame with comes in that frame's answer: the pose, the
    intrinsics it was fitted with, and the coil and stimulation point in the head frame."""
    _, server = service
    _, jpegs, _ = devices
    _, tablet = call(server, "/api/devices", {"name": "tablet", "width": 640, "height": 360})
    call(server, "/api/devices", {"name": "phone", "width": 360, "height": 480})
    answers = []
    for f in FRAMES:
        for name in ("tablet", "phone"):
            code, v = call(server, f"/api/cameras/{name}/upload", jpegs[name, f], "POST")
            assert code == 200, v
            answers.append(v)
    for v in answers:
        cam = v["camera"]
        assert cam["calibrated"] is (v["device"] == "phone")
        assert (cam["width"], cam["height"]) == (
            (640, 360) if v["device"] == "tablet" else (360, 480)
        )
        assert v["tracked"] and v["reprojection_px"] == v["residual_px"] < 2
        sc = v["scene"]
        assert set(sc) >= {"T_head_coil", "stim_head", "target_id", "on_target"}
    assert answers[0]["camera"]["K"] == tablet["K"]
    # The scene is the state the 2D marks were drawn from: the same stimulation point
    # (the tablet has no lens distortion). The rig tracks the coil most of the time.
    with_stim = [v for v in answers if v["device"] == "tablet" and v["scene"]["stim_head"]]
    for i in range(60):
        if with_stim:
            break
        time.sleep(0.1)
        _, v = call(server, "/api/cameras/tablet/upload", jpegs["tablet", FRAMES[i % 3]], "POST")
        with_stim = [v] if v["tracked"] and v["scene"]["stim_head"] else []
    v = with_stim[0]
    K = np.array(v["camera"]["K"])
    uv = project_points(
        K, np.zeros(5), np.array(v["T_cam_head"]), np.array(v["scene"]["stim_head"])
    )
    assert np.allclose(uv, v["overlay"]["stim_px"], atol=1e-6)
    code, st = call(server, "/api/status")
    for name, calibrated in (("tablet", False), ("phone", True)):
        d = st["devices"][name]
        assert d["tracked"] and d["calibrated"] is calibrated and d["reprojection_px"] < 2
        assert d["fps"] > 0  # three answers, none two seconds old


def test_device_scene_is_the_3d_views_own(service) -> None:
    """``/api/scene/head.glb`` holds the 3D view's own cortex (its sulcal shading), scalp
    and coil; ``/api/scene/state`` the registration and the targets in the head frame."""
    import io

    import trimesh

    from navapp.server.scene.bodies import brain_mesh

    _, server = service
    app = server.app
    code, glb = call(server, "/api/scene/head.glb")
    assert code == 200
    scene = trimesh.load(io.BytesIO(glb), file_type="glb")
    assert {"cortex", "scalp", "coil_wing_left", "coil_handle"} <= set(scene.geometry)
    a = app.anatomy
    cortex = scene.geometry["cortex"]
    assert np.allclose(cortex.vertices, a.cortex.vertices, atol=1e-6)
    want = brain_mesh(a.cortex.vertices, a.cortex.faces, a.cortex_sulc).visual.vertex_colors
    assert np.array_equal(cortex.visual.vertex_colors, want)
    assert len(np.unique(want[:, 0])) > 20  # shaded, not one grey
    code, again = call(server, "/api/scene/head.glb")
    assert again == glb
    code, st = call(server, "/api/scene/state")
    assert code == 200
    assert np.allclose(st["T_head_mri"], app.navigator.T_head_mri)
    assert [t["id"] for t in st["targets"]] == list(app.targets)
    for t in st["targets"]:
        th = app.targets[t["id"]].in_head(app.navigator.T_head_mri)
        assert np.allclose(t["point_head"], th.point_head) and t["active"] == (
            t["id"] == app.active_id
        )
    assert st["style"]["scalp"]["opacity"] < 0.5
    code, body = call(server, "/api/sim/handheld.jpg")
    assert code == 404 and "--device sim" in body["error"]
