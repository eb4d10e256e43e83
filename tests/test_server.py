"""The live app without a browser: one simulated service shared by the tests of this module.

A raw websocket client (viser's own protocol, through the aiohttp proxy) stands in for a
browser: it reports a camera, which makes it a viser client whose screen can be clicked.
"""

from __future__ import annotations

import asyncio
import json
import math
import urllib.error
import urllib.request

import cv2
import msgspec
import numpy as np
import pytest
import trimesh
import viser
import websockets

from navapp.devtools import demo_server
from navapp.geometry import (
    inv_T,
    look_at_T_world_cam,
    project_points,
    quat_wxyz_from_R,
)
from navapp.server.scene.ar import three_js_pixel, virtual_camera
from navapp.server.service.errors import AppError
from navapp.server.service.latency import TrackingRate
from navapp.server.service.loop_thread import AppThread, wait_until
from navapp.server.service.mailbox import Broadcast, Mailbox
from navapp.server.service.views import TAG_BGR, annotate
from navapp.server.web.live_channel import state_message
from navapp.server.web.server import Server, build_web_app
from navapp.sim.detections import visible_tag_corners


def test_mailbox_keeps_only_the_latest() -> None:
    async def main() -> None:
        box: Mailbox[int] = Mailbox()
        for i in range(5):
            box.put(i)
        assert await box.get() == 4
        assert box.dropped == 4
        with pytest.raises(asyncio.TimeoutError):
            await asyncio.wait_for(box.get(), 0.05)
        b: Broadcast[int] = Broadcast()
        slow, fast = b.subscribe(), b.subscribe()
        for i in range(3):
            b.publish(i)
            assert await fast.get() == i
        assert await slow.get() == 2

    asyncio.run(main())


class FakeViewer:
    """A viser client over the real websocket: reports a camera, drains what it receives."""

    def __init__(self, url: str, T_world_cam: np.ndarray, size=(800, 600), fov=0.8) -> None:
        self.url, self.T, self.size, self.fov = url, T_world_cam, size, fov
        self.received = 0
        self.thread = AppThread(self._main)

    async def _main(self) -> FakeViewer:
        self.ws = await websockets.connect(
            self.url, subprotocols=[f"viser-v{viser.__version__}"], max_size=None
        )
        await self.report(self.T)
        asyncio.get_running_loop().create_task(self._drain())
        return self

    async def report(self, T_world_cam: np.ndarray) -> None:
        """Send the camera pose, as a browser does when its user moves the view."""
        R, p = T_world_cam[:3, :3], T_world_cam[:3, 3]
        msg = {
            "type": "ViewerCameraMessage",
            "wxyz": quat_wxyz_from_R(R).tolist(),
            "position": p.tolist(),
            "fov": self.fov,
            "near": 0.01,
            "far": 100.0,
            "image_width": self.size[0],
            "image_height": self.size[1],
            "look_at": (p + 0.4 * R[:, 2]).tolist(),
            "up_direction": (-R[:, 1]).tolist(),
        }
        await self.ws.send(msgspec.msgpack.encode(msg))

    async def _drain(self) -> None:
        async for _ in self.ws:
            self.received += 1

    async def close(self) -> None:
        await self.ws.close()


@pytest.fixture(scope="module")
def service():
    with demo_server(image_scale=1 / 3, min_frames=11) as running:
        yield running


def get(server: Server, path: str, data: bytes | None = None, method: str | None = None):
    headers = {"Content-Type": "application/json"} if data is not None else {}
    req = urllib.request.Request(
        f"http://127.0.0.1:{server.port}{path}", data, headers, method=method
    )
    try:
        with urllib.request.urlopen(req, timeout=10) as r:
            return r.status, json.loads(r.read())
    except urllib.error.HTTPError as e:
        return e.code, json.loads(e.read())


def head_viewer_pose(server: Server) -> np.ndarray:
    """A viewer 40 cm above and in front of the tracked head, looking at its centre."""
    st = server.app.state
    c = st.T_world_head[:3, 3]
    up = st.T_world_head[:3, 2]
    eye = c + 0.4 * up + 0.15 * st.T_world_head[:3, 1]
    return look_at_T_world_cam(eye, c, st.T_world_head[:3, 1])


def test_status_reports_cameras_and_bodies(service) -> None:
    _, server = service
    code, st = get(server, "/api/status")
    assert code == 200
    assert set(st["cameras"]) == {"cam0", "cam1", "cam2"}
    assert all("state" in c for c in st["cameras"].values())
    assert st["bodies"]["head"]["tracked"] is True
    assert st["registration"]["source"].startswith("simulated")
    code, page = 0, urllib.request.urlopen(f"http://127.0.0.1:{server.port}/").read()
    assert b"/viser/" in page
    # The footer's figures: the rate and the drops, in the status and on the live channel.
    assert st["tracking_hz"] > 0 and st["frames_dropped"] >= 0
    msg = state_message(server.app, server.app.state)
    assert msg["tracking_hz"] > 0 and msg["frames_dropped"] == server.app.frames.dropped


def test_tracking_rate_counts_the_last_window_and_falls_to_zero() -> None:
    rate = TrackingRate(window_s=2.0)
    assert rate.hz(0.0) == 0.0
    for k in range(100):  # 25 frame sets/s for 4 s
        rate.tracked(k * 0.04)
    assert rate.hz(3.96) == pytest.approx(25.0)
    for k in range(10):  # then 5/s
        rate.tracked(4.0 + k * 0.2)
    assert rate.hz(6.0) == pytest.approx(5.0)  # the window holds only the last 10
    assert rate.hz(8.0) == 0.0  # nothing tracked for 2 s


def test_click_on_screen_marks_target_on_cortex_under_pixel(service) -> None:
    th, server = service
    scene = server.scene
    T = head_viewer_pose(server)
    viewer = FakeViewer(f"ws://127.0.0.1:{server.port}/viser/", T)
    viewer.thread.start()
    try:
        assert wait_until(
            lambda: any(v.sent.get("camera_view") == "default" for v in scene.views.values()), 10
        )
        cid = next(iter(scene.views))
        # The new client was framed on the head; the user moves the view to T.
        viewer.thread.call(viewer.report, T)
        assert wait_until(lambda: np.allclose(scene.views[cid].client.camera.position, T[:3, 3]))
        uv = (0.47, 0.42)
        n_before, active = len(server.app.targets), server.app.active_id
        # State and pick in one call on the app loop: the head pose cannot change between.
        st, pending = th.call(lambda: (server.app.state, scene.pick_screen(cid, uv)))
        # A click proposes: no target is added and the active one stays.
        assert len(server.app.targets) == n_before and server.app.active_id == active
        assert server.app.pending.to_json() == pending.to_json() and pending.near is not None
        assert pending.target.name.startswith("target ") and f"(near {pending.near})" in (
            pending.target.name
        )
        # Independent answer: the ray through that pixel of the viewer's pinhole camera, cast
        # by trimesh on the cortex mesh placed in the world with the same head pose.
        t = math.tan(0.8 / 2)
        d_cam = np.array([(2 * uv[0] - 1) * t * 800 / 600, (2 * uv[1] - 1) * t, 1.0])
        d = T[:3, :3] @ d_cam / np.linalg.norm(d_cam)
        T_world_mri = st.T_world_head @ st.T_head_mri
        brain = server.app.anatomy.cortex.copy()
        brain.apply_transform(T_world_mri)
        locs, _, _ = brain.ray.intersects_location([T[:3, 3]], [d], multiple_hits=True)
        expected = locs[np.argmin(np.linalg.norm(locs - T[:3, 3], axis=1))]
        got = T_world_mri[:3, :3] @ pending.target.point_mri + T_world_mri[:3, 3]
        assert np.linalg.norm(got - expected) < 1e-3
        assert scene.nodes()["/head/pending"]["color"] == (200, 60, 220)
        assert "/head/pending/label" in scene.nodes()
        # A click past the head is refused with a message and changes nothing.
        with pytest.raises(AppError, match="missed"):
            th.call(scene.pick_screen, cid, (0.01, 0.01))
        assert server.app.pending.to_json() == pending.to_json()
        # The operator confirms it with a name: a target, not the active one.
        code, body = get(server, "/api/targets/pending/confirm", b'{"name": "M1 test"}', "POST")
        assert code == 201 and body["name"] == "M1 test" and server.app.active_id == active
        tid = body["id"]
        assert server.app.pending is None and "/head/pending" not in scene.nodes()
        # Chosen as the active one, the scene paints it by the on-target state.
        assert get(server, "/api/active", json.dumps({"id": tid}).encode(), "POST")[0] == 200
        node = f"/head/targets/{tid}"
        assert wait_until(
            lambda: scene.nodes()[node].get("color") in {(40, 200, 90), (220, 50, 50)}, 5
        )

        # The AR view: frame and pose of cam0 sent to this client; overlay within 2 px.
        th.call(scene.set_view, cid, "AR cam0")
        view = scene.views[cid]
        assert wait_until(lambda: "ar" in view.sent, 10)
        sent = view.sent["ar"]
        v = sent["virtual"]
        assert view.background.shape == (v.height, v.width, 3)
        assert abs(v.width / v.height - 800 / 600) < 0.01
        cam = server.app.rig.camera("cam0")
        p_world = st.T_world_head[:3, 3] + 0.02 * st.T_world_head[:3, 2]
        uv_img = project_points(cam.K, cam.dist, inv_T(cam.T_world_cam), p_world)
        blob = np.zeros((cam.height, cam.width, 3), np.uint8)
        yy, xx = np.mgrid[: cam.height, : cam.width]
        g = np.exp(-((xx - uv_img[0]) ** 2 + (yy - uv_img[1]) ** 2) / (2 * 2.0**2))
        blob[..., 1] = np.round(255 * g)
        warped = scene.ar.warper.warp(cam, blob, v)[..., 1].astype(float)
        ys, xs = np.mgrid[: v.height, : v.width]
        centroid = np.array([(warped * xs).sum(), (warped * ys).sum()]) / warped.sum()
        rendered = three_js_pixel(sent["fov_rad"], v.width, v.height, cam.T_world_cam, p_world)
        assert np.linalg.norm(centroid - rendered) < 2.0
        assert view.client.camera.fov == pytest.approx(sent["fov_rad"])
        th.call(scene.set_view, cid, "3D")
        with pytest.raises(AppError):
            th.call(scene.set_view, cid, "AR nope")
    finally:
        viewer.thread.stop()
        th.call(server.app.set_active, active)


def test_virtual_camera_keeps_whole_frame() -> None:
    from navapp.sim import SimScene

    cam = SimScene("paper", 1, image_scale=0.25).rig.camera("cam0")
    for aspect in (0.6, 1.0, 16 / 9, 2.5):
        v = virtual_camera(cam, aspect)
        assert abs(v.width / v.height - aspect) < 0.02
        corners = np.array([[0, 0], [cam.width - 1, cam.height - 1]], float)
        rays = cv2.undistortPoints(corners.reshape(-1, 1, 2), cam.K, cam.dist).reshape(-1, 2)
        px = rays * v.f_px + [(v.width - 1) / 2, (v.height - 1) / 2]
        assert np.all(px > -0.6 * v.width) and np.all(px < 1.6 * v.width)


def test_bad_web_input_gets_clear_errors(service) -> None:
    _, server = service
    n = len(server.app.pulses)
    code, body = get(server, "/api/targets", b"{not json", "POST")
    assert code == 400 and "malformed JSON" in body["error"]
    code, body = get(server, "/api/targets", b'{"label": 3}', "POST")
    assert code == 400 and "label" in body["error"]
    code, body = get(server, "/api/targets", b'{"label": "Q99"}', "POST")
    assert code == 400 and "Q99" in body["error"]
    code, body = get(server, "/api/targets/t999", b'{"name": "x"}', "PATCH")
    assert code == 404 and "t999" in body["error"]
    code, body = get(server, "/api/targets/t999", None, "DELETE")
    assert code == 404
    ray = json.dumps({"ray_origin": [0, 0, 10], "ray_direction": [0, 0, 1]}).encode()
    code, body = get(server, "/api/targets", ray, "POST")
    assert code == 400 and "missed" in body["error"]
    code, body = get(server, "/api/cameras/cam0/upload", b"\xff\xd8junk", "POST")
    assert code == 400 and "uploads" in body["error"]
    code, body = get(server, "/api/cameras/nope/frame.jpg")
    assert code == 404
    code, body = get(server, "/api/pulse", b"[1, 2]", "POST")
    assert code == 400
    code, body = get(server, "/api/targets", b'{"label": "C4", "name": "right M1"}', "POST")
    assert code == 201 and body["name"] == "right M1"
    code, ev = get(server, "/api/pulse", b'{"label": "test"}', "POST")
    assert code == 201 and ev["label"] == "test"
    assert len(server.app.pulses) == n + 1
    lines = (server.app.session_dir / "session.jsonl").read_text().splitlines()
    assert json.loads(lines[-1])["data"]["event"]["label"] == "test"
    code, st = get(server, "/api/status")
    assert code == 200 and st["frames_tracked"] > 0


def test_stalled_camera_degrades_and_recovers(service) -> None:
    _, server = service
    src = server.app.source
    src.stall("cam1")
    try:
        assert wait_until(lambda: server.app.state.cameras["cam1"].state == "no frame", 5)
        _code, st = get(server, "/api/status")
        assert st["cameras"]["cam1"]["error"] and st["cameras"]["cam1"]["state"] == "no frame"
        assert wait_until(lambda: server.app.state.bodies["head"].tracked, 5)
        assert "cam1" not in server.app.state.bodies["head"].cameras
    finally:
        src.resume("cam1")
    assert wait_until(lambda: server.app.state.cameras["cam1"].state != "no frame", 5)


class _NoRedirect(urllib.request.HTTPRedirectHandler):
    def redirect_request(self, *args, **kwargs):  # a 303 is the answer under test
        return None


def test_token_is_required_off_loopback(service) -> None:
    """The token: 401 without it; ``?token=`` sets the cookie and redirects to the same
    address without the token (it leaves the address bar); the cookie or a Bearer header
    then carries it."""
    th, server = service
    from aiohttp import web

    from navapp.server.web.guard import DoorPolicy

    policy = DoorPolicy("127.0.0.1", 0, token="s3cret")

    async def start() -> tuple[web.AppRunner, int]:
        runner = web.AppRunner(build_web_app(server.app, server.scene, server.sealed, policy))
        await runner.setup()
        site = web.TCPSite(runner, "127.0.0.1", 0)
        await site.start()
        policy.port = runner.addresses[0][1]
        return runner, policy.port

    runner, port = th.call(start)
    opener = urllib.request.build_opener(_NoRedirect)
    try:
        base = f"http://127.0.0.1:{port}"
        with pytest.raises(urllib.error.HTTPError) as e:
            urllib.request.urlopen(base + "/api/status", timeout=5)
        assert e.value.code == 401
        with pytest.raises(urllib.error.HTTPError) as e:
            opener.open(base + "/side?token=s3cret&x=1", timeout=5)
        assert e.value.code == 303 and e.value.headers["Location"] == "/side?x=1"
        cookie = e.value.headers["Set-Cookie"]
        assert "navapp_token=s3cret" in cookie and "HttpOnly" in cookie
        assert "SameSite=Strict" in cookie and "Secure" not in cookie  # no TLS here
        req = urllib.request.Request(base + "/side?x=1", headers={"Cookie": cookie.split(";")[0]})
        with urllib.request.urlopen(req, timeout=5) as r:
            assert r.status == 200
        req = urllib.request.Request(base + "/", headers={"Authorization": "Bearer s3cret"})
        with urllib.request.urlopen(req, timeout=5) as r:
            assert r.status == 200
        req = urllib.request.Request(base + "/", headers={"Authorization": "Bearer wrong"})
        with pytest.raises(urllib.error.HTTPError) as e:
            urllib.request.urlopen(req, timeout=5)
        assert e.value.code == 401
    finally:
        th.call(runner.cleanup)


def test_side_by_side_frame_is_annotated(service) -> None:
    """The outline of each head tag is drawn where the tracked head pose projects its
    corners, and not a few pixels beside it; the endpoint serves that image."""
    _, server = service
    app = server.app
    cam = app.rig.camera("cam0")
    head = {t.id: t for t in app.rig.bodies["head"].tags}

    def seen() -> bool:
        st = app.state
        cr = st.result.cameras.get("cam0") if st is not None else None
        return (
            st.T_world_head is not None
            and st.frameset.bgr("cam0") is not None
            and any(d.tag_id in head for d in (cr.detections if cr else ()))
        )

    assert wait_until(seen, 20)
    st = app.state
    raw = st.frameset.bgr("cam0")
    drawn = annotate(st, cam, raw)
    T_cam_world = inv_T(cam.T_world_cam)

    def share_green(pts: np.ndarray) -> float:
        """Share of points with a pixel of the tag colour within 1 px."""
        hits = 0
        for u, v in np.round(pts).astype(int):
            patch = drawn[max(v - 1, 0) : v + 2, max(u - 1, 0) : u + 2].reshape(-1, 3).astype(int)
            hits += bool(np.any(np.abs(patch - TAG_BGR).max(axis=1) < 40))
        return hits / len(pts)

    ids = {d.tag_id for d in st.result.cameras["cam0"].detections if d.tag_id in head}
    projected = visible_tag_corners(
        cam, T_cam_world, {"head": st.T_world_head}, app.rig.bodies, facing_max_deg=90
    )
    checked = [(tag.id, px) for tag, _, px in projected if tag.id in ids]
    for tag_id, px in checked:
        s = np.linspace(0.1, 0.9, 9)[:, None]
        edges = np.concatenate([px[k] + s * (px[(k + 1) % 4] - px[k]) for k in range(4)])
        centre = px.mean(axis=0)
        out = edges + 8 * (edges - centre) / np.linalg.norm(edges - centre, axis=1)[:, None]
        assert share_green(edges) >= 0.9, (tag_id, share_green(edges))
        assert share_green(out) <= 0.2, (tag_id, share_green(out))
    assert checked and not np.array_equal(drawn, raw)
    with urllib.request.urlopen(f"http://127.0.0.1:{server.port}/api/cameras/cam0/frame.jpg") as r:
        img = cv2.imdecode(np.frombuffer(r.read(), np.uint8), cv2.IMREAD_COLOR)
    assert img.shape == (cam.height, cam.width, 3)
    assert np.any(np.abs(img.reshape(-1, 3).astype(int) - TAG_BGR).max(axis=1) < 40)


def test_trimesh_available_for_checks() -> None:
    assert trimesh.__version__


def test_reload_or_reconnect_restores_the_view(service) -> None:
    """A reconnect is a new viser client: the viewer key in the page's URL brings its view
    back, and pages with other keys keep their own."""
    import http.client

    th, server = service
    scene = server.scene
    conn = http.client.HTTPConnection("127.0.0.1", server.port, timeout=10)
    conn.request("GET", "/viser/?hideViserLogo=1")
    r = conn.getresponse()
    r.read()
    assert r.status == 302 and r.headers["Location"].startswith("/viser/v/")
    assert r.headers["Location"].endswith("/?hideViserLogo=1")
    conn.request("GET", r.headers["Location"])
    r = conn.getresponse()
    assert r.status == 200 and b"<html" in r.read().lower()
    conn.request("GET", "/viser/v/bad%20key/")
    r = conn.getresponse()
    r.read()
    assert r.status == 404
    conn.close()

    T = head_viewer_pose(server)
    base = f"ws://127.0.0.1:{server.port}/viser/v/"

    def connect(key: str) -> tuple[FakeViewer, int]:
        known = set(scene.views)
        viewer = FakeViewer(base + key, T)
        viewer.thread.start()
        assert wait_until(
            lambda: any(v.key == key for c, v in scene.views.items() if c not in known), 10
        )
        return viewer, next(c for c, v in scene.views.items() if c not in known and v.key == key)

    a, cid_a = connect("tabA")
    try:
        th.call(scene.set_view, cid_a, "AR cam1")
        assert wait_until(lambda: "ar" in scene.views[cid_a].sent, 10)
    finally:
        a.thread.stop()
    assert wait_until(lambda: cid_a not in scene.views, 10)
    a2, cid_a2 = connect("tabA")
    b, cid_b = connect("tabB")
    try:
        assert cid_a2 != cid_a
        view = scene.views[cid_a2]
        assert wait_until(lambda: view.mode == "AR cam1" and "ar" in view.sent, 10)
        assert view.sent["ar"]["camera"] == "cam1" and view.dropdown.value == "AR cam1"
        assert scene.views[cid_b].mode == "3D" and "ar" not in scene.views[cid_b].sent
        th.call(scene.set_view, cid_a2, "3D")
        assert scene.clients.saved_views["tabA"] == "3D"
    finally:
        a2.thread.stop()
        b.thread.stop()


def test_ar_frame_and_head_pose_come_from_the_same_frame_set(service) -> None:
    """Every AR background goes out in the same loop tick as the scene poses of its own
    frame set: the frame index of the image equals that of the head pose the scene holds."""
    th, server = service
    scene = server.scene
    viewer = FakeViewer(f"ws://127.0.0.1:{server.port}/viser/", head_viewer_pose(server))
    known = set(scene.views)
    viewer.thread.start()
    try:
        assert wait_until(lambda: set(scene.views) - known, 10)
        cid = next(iter(set(scene.views) - known))
        th.call(scene.set_view, cid, "AR cam2")
        view = scene.views[cid]
        assert wait_until(lambda: len(view.ar_history) >= 30, 20)
        sends = [s for s in list(view.ar_history) if s["camera"] == "cam2"]
    finally:
        viewer.thread.stop()
    frames = [s["frame"] for s in sends]
    assert frames == sorted(frames) and len(set(frames)) == len(frames)
    mismatched = [s for s in sends if s["scene_frame"] != s["frame"]]
    assert not mismatched, [(s["frame"], s["scene_frame"]) for s in mismatched]
    for s in sends:
        assert s["image"]
        # The head pose written with this image is this frame set's head pose.
        assert np.allclose(s["head_position"], s["T_world_head"][:3, 3], atol=1e-9)
    gap_ms = [1000 * (s["sent_s"] - s["scene_sent_s"]) for s in sends]
    print(
        f"AR: {len(sends)} frames, image/pose frame mismatches {len(mismatched)}, "
        f"scene-to-image gap median {np.median(gap_ms):.2f} ms, max {max(gap_ms):.2f} ms"
    )  # the pairing is asserted above; the gap (one loop tick) is a figure, not a test


def head_height_in_view(server: Server, camera) -> float:
    """The head's projected height as a fraction of the viewport's height: the scalp's
    vertices, placed by the tracked head pose, through the client's pinhole camera."""
    st = server.app.state
    T_world_mri = st.T_world_head @ st.T_head_mri
    v = server.app.anatomy.scalp.vertices @ T_world_mri[:3, :3].T + T_world_mri[:3, 3]
    T = look_at_T_world_cam(camera.position, camera.look_at, camera.up_direction)
    p = (v - T[:3, 3]) @ T[:3, :3]
    assert np.all(p[:, 2] > 0), "the head is not all in front of the camera"
    y = p[:, 1] / p[:, 2] / math.tan(camera.fov / 2)  # -1..1 over the viewport height
    return float((y.max() - y.min()) / 2)


def test_default_view_frames_the_head_and_view_buttons_move_the_camera(service) -> None:
    th, server = service
    scene = server.scene
    known = set(scene.views)
    far = head_viewer_pose(server)
    far[:3, 3] += 1.5 * (far[:3, 3] - server.app.state.T_world_head[:3, 3])  # far away
    viewer = FakeViewer(f"ws://127.0.0.1:{server.port}/viser/", far, size=(1024, 768), fov=1.3)
    viewer.thread.start()
    try:
        assert wait_until(lambda: set(scene.views) - known, 10)
        cid = next(iter(set(scene.views) - known))
        view = scene.views[cid]
        assert wait_until(lambda: view.sent.get("camera_view") == "default", 10)
        cam = view.client.camera
        assert head_height_in_view(server, cam) >= 0.5
        st = server.app.state
        T_world_mri = st.T_world_head @ st.T_head_mri
        R = T_world_mri[:3, :3] / np.linalg.norm(T_world_mri[:3, :3], axis=0)
        looks = {}
        for name, towards in [("front", [0, 1, 0]), ("left", [-1, 0, 0]),
                              ("right", [1, 0, 0]), ("top", [0, 0, 1])]:  # fmt: skip
            th.call(scene.set_camera_view, cid, name)
            eye_dir = np.asarray(cam.position) - np.asarray(cam.look_at)
            eye_dir /= np.linalg.norm(eye_dir)
            assert eye_dir @ (R @ np.array(towards, float)) > 0.999, name
            assert head_height_in_view(server, cam) >= 0.5, name
            looks[name] = np.asarray(cam.position).copy()
        assert min(np.linalg.norm(a - b) for a in looks.values() for b in looks.values()
                   if a is not b) > 0.1  # fmt: skip

        # Down the coil: the eye on the coil's axis, behind it, looking along +z.
        def down_the_coil() -> np.ndarray | None:
            """The coil pose the view was set from (the simulated hand hides it at times)."""
            st = server.app.state
            try:
                th.call(scene.set_camera_view, cid, "coil")
            except AppError:
                return None
            return st.T_world_coil if st is server.app.state else None

        poses: list[np.ndarray] = []
        assert wait_until(lambda: poses.append(down_the_coil()) or poses[-1] is not None, 30)
        T_wc = poses[-1]
        look = np.asarray(cam.look_at) - np.asarray(cam.position)
        assert look @ T_wc[:3, 2] / np.linalg.norm(look) > 0.99
        offset = np.asarray(cam.position) - T_wc[:3, 3]
        assert np.linalg.norm(np.cross(offset, T_wc[:3, 2])) < 0.02  # on the axis (moving coil)
        with pytest.raises(AppError, match="unknown view"):
            th.call(scene.set_camera_view, cid, "bottom")
    finally:
        viewer.thread.stop()


def test_pending_confirm_cancel_undo_and_thresholds_over_the_api(service) -> None:
    th, server = service
    app = server.app

    def call(path: str, body=None, method: str = "POST"):
        return get(server, path, None if body is None else json.dumps(body).encode(), method)

    active = app.active_id
    c3 = next(t for t in app.targets.values())
    # A pending target from a point, nudged, cancelled; another one confirmed unnamed.
    code, body = call("/api/targets/pending", {"point_mri": c3.point_mri.tolist()})
    assert code == 201 and body["pending"]["near"] and body["pending"]["name"].startswith("target")
    assert call("/api/targets", method="GET")[1]["pending"]["near"] == body["pending"]["near"]
    code, nudged = call("/api/targets/pending", {"nudge_mm": [0, 5, 0]})
    assert code == 201
    moved = np.linalg.norm(
        np.subtract(nudged["pending"]["point_mri"], body["pending"]["point_mri"])
    )
    assert 0.002 < moved < 0.008  # 5 mm, back on the cortex
    assert (
        "nudge_mm: at most 20 mm"
        in call("/api/targets/pending", {"nudge_mm": [0, 50, 0]})[1]["error"]
    )
    assert call("/api/targets/pending/cancel")[0] == 200 and app.pending is None
    code, err = call("/api/targets/pending/confirm")
    assert code == 400 and err["error"].startswith("pending: there is no pending target")
    call("/api/targets/pending", {"point_mri": c3.point_mri.tolist()})
    n = app.session.state.next_id
    code, t = call("/api/targets/pending/confirm")
    assert code == 201 and t["id"] == f"t{n}" and app.active_id == active
    assert t["name"] == f"target {n} (near {body['pending']['near']})"
    tid = t["id"]
    # Thresholds: checked in full, one line naming the field; partial updates.
    code, err = call(f"/api/targets/{tid}", {"thresholds": {"tilt_deg": [6, 5]}}, "PATCH")
    assert code == 400 and err["error"] == "thresholds.tilt_deg: enter 6 must not exceed leave 5"
    bad = {"name": "renamed", "thresholds": {"dwell_on_s": -1}}
    assert call(f"/api/targets/{tid}", bad, "PATCH")[0] == 400
    assert app.targets[tid].name == t["name"]  # nothing applied
    code, got = call(f"/api/targets/{tid}", {"thresholds": {"tilt_deg": [4, 6]}}, "PATCH")
    assert code == 200 and got["thresholds"]["tilt_deg"] == [4, 6]
    demo_gap = app.navigator.default_thresholds.gap_on_mm
    assert got["thresholds"]["gap_on_mm"] == list(demo_gap)  # the rest: what it used before
    listed = call("/api/targets", method="GET")[1]
    assert next(x for x in listed["targets"] if x["id"] == tid)["thresholds"] == got["thresholds"]
    assert listed["undo"] == {"kind": "target_thresholds", "id": tid}
    # The active target's limits are the status's.
    assert call("/api/active", {"id": tid})[0] == 200
    assert wait_until(lambda: app.state.target_id == tid)
    nav = call("/api/status", method="GET")[1]["navigation"]
    assert nav["target"] == tid and nav["thresholds"]["tilt_deg"] == [4, 6]
    # Rename, delete, then undo them one by one, newest first.
    assert call(f"/api/targets/{tid}", {"name": "left M1"}, "PATCH")[0] == 200
    assert call(f"/api/targets/{tid}", method="DELETE")[0] == 200
    assert app.active_id is None  # deleting the active target chooses no other
    code, u = call("/api/targets/undo")
    assert code == 200 and u["undone"] == "target_deleted" and u["active"] == tid
    assert call("/api/targets/undo")[1]["undone"] == "target_renamed"
    assert app.targets[tid].name == t["name"]
    assert call("/api/targets/undo")[1]["undone"] == "target_thresholds"
    assert app.targets[tid].thresholds is None
    # What the journal replays is what the app holds.
    from navapp.session import open_session

    st = open_session(app.session_dir)
    assert list(st.targets) == list(app.targets) and st.active_id == app.active_id
    assert [x.to_json() for x in st.targets.values()] == [x.to_json() for x in app.targets.values()]
    # Pending targets are no targets for the streams either.
    from navapp.streams import unity

    call("/api/targets/pending", {"point_mri": c3.point_mri.tolist()})
    msg = th.call(lambda: unity.targets_message(app.targets, app.active_id, np.eye(4)))
    assert app.pending.target.name not in [x.name for x in msg.targets]
    call("/api/targets/pending/cancel")
    th.call(app.set_active, active)
