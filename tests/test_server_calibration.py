"""Calibration as steps of the running app (``server/service/calibrate.py``).

Intrinsics: a webcam (an MJPG video of a rendered board with known K and distortion
standing in for the device) feeds the live capture; the calibration recovers K, is
applied to the running rig, kept in the session folder, and taken up again on restart.
Extrinsics: the demo rig at full resolution with one camera's pose in the rig bumped
(as if the camera had been knocked); the camera check finds it through the web API,
re-estimates it and tracking goes on with the fixed rig.
"""

from __future__ import annotations

import json
import urllib.error
import urllib.request

import cv2
import numpy as np
import pytest

from navapp.anatomy import Anatomy
from navapp.calibration.intrinsics import load_intrinsics
from navapp.cameras.webcam import WebcamSource, WebcamSpec
from navapp.config import rig_from_dict
from navapp.geometry import inv_T, make_T, rotation_angle_rad, so3_exp
from navapp.server.launch import demo_app
from navapp.server.service.app import NavApp
from navapp.server.service.errors import AppError
from navapp.server.service.loop_thread import AppThread, wait_until
from navapp.server.web.server import Server
from tests.conftest import RIG_DICT
from tests.test_intrinsics import CHESS, K_TRUE, ChessboardCamera, H, W


@pytest.fixture(scope="module")
def anatomy() -> Anatomy:
    return Anatomy.load_template()


@pytest.fixture(scope="module")
def board_video(tmp_path_factory) -> str:
    """A 6 s video of the board waved before the camera (loops when the source reopens)."""
    camera, rng = ChessboardCamera(), np.random.default_rng(11)
    path = tmp_path_factory.mktemp("board") / "board.avi"
    out = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 30, (W, H), False)
    for _ in range(60):
        img = camera.render(*camera.pose(rng, 45, 0.75), rng)
        for _ in range(3):  # each pose held for 0.1 s, as a hand would
            out.write(img)
    out.release()
    return str(path)


def _board_app(video: str, anatomy: Anatomy, session_dir) -> NavApp:
    rig = rig_from_dict(RIG_DICT)
    src = WebcamSource(rig, [WebcamSpec("cam0", video, W, H, 30.0)])
    app = NavApp(src, anatomy, session_dir=session_dir)
    app.calibration.min_interval_s = 0.0  # every frame the worker can take
    return app


def test_live_intrinsics_capture_calibrate_apply_and_restart(board_video, anatomy, tmp_path):
    session = tmp_path / "session"

    async def main() -> NavApp:
        app = _board_app(board_video, anatomy, session)
        await app.start()
        return app

    th = AppThread(main)
    app = th.start()
    try:
        with pytest.raises(AppError, match="start an intrinsics capture first"):
            th.call(app.calibration.calibrate_intrinsics)
        with pytest.raises(AppError, match="unknown camera 'cam9'"):
            th.call(app.calibration.start_intrinsics, "cam9", CHESS)
        th.call(app.calibration.start_intrinsics, "cam0", CHESS)
        step = app.calibration.intrinsics
        assert wait_until(lambda: step.status().views_kept >= 25, 60), step.status()
        st = step.status()
        assert st.frames_with_board <= st.frames_seen and st.coverage > 0.5
        preview = step.preview()
        assert preview is not None and preview.shape[1] == 480 and preview.shape[2] == 3
        st = th.call(app.calibration.calibrate_intrinsics, timeout_s=120)
        got = step.result.intrinsics
        print("live calibration:", *st.result, sep="\n  ")
        assert abs(got.fx / K_TRUE[0, 0] - 1) < 0.005
        assert np.allclose(got.K[:2, 2], K_TRUE[:2, 2], atol=2.0)
        old_tracker = app.navigator.tracker
        out = th.call(app.calibration.apply_intrinsics, timeout_s=30)
        assert np.allclose(app.rig.camera("cam0").K, got.K)
        assert app.navigator.tracker is not old_tracker
        assert np.allclose(app.navigator.tracker.rig.camera("cam0").K, got.K)
        saved = load_intrinsics(out["file"], expected_size=(W, H))
        assert np.allclose(saved.K, got.K, rtol=1e-6)
        assert (session / "calibrations" / "cam0-intrinsics.yml").is_file()
        on_disk = json.loads((session / "rig.json").read_text())
        assert np.allclose(on_disk["cameras"][0]["K"], got.K)
        assert app.calibration.intrinsics is None
        assert "intrinsics cam0" in app.status_json()["calibration"]["applied"][0]
    finally:
        th.call(app.stop)
        th.stop()
    # A restart with the same configuration keeps the calibration made in the app.
    again = _board_app(board_video, anatomy, session)
    try:
        assert np.allclose(again.rig.camera("cam0").K, got.K)
        assert np.allclose(again.navigator.tracker.rig.camera("cam0").K, got.K)
        assert not any("differs" in e for e in again.errors), list(again.errors)
    finally:
        again.session.close()
        again.source.close()


# ----------------------------------------------------------------------------- extrinsics


def _post(server: Server, path: str, body: dict | None = None) -> tuple[int, dict]:
    data = json.dumps(body or {}).encode()
    headers = {"Content-Type": "application/json"}
    req = urllib.request.Request(
        f"http://127.0.0.1:{server.port}{path}", data, headers, method="POST"
    )
    try:
        with urllib.request.urlopen(req, timeout=60) as r:
            return r.status, json.loads(r.read())
    except urllib.error.HTTPError as e:
        return e.code, json.loads(e.read())


@pytest.mark.slow  # rendered recording
def test_camera_check_finds_the_moved_camera_and_reestimates_it(tmp_path):
    async def main() -> Server:
        app = demo_app(image_scale=1.0, loop_s=1.5, session_dir=tmp_path / "session")
        return await Server(app, "127.0.0.1", 0).start()

    th = AppThread(main)
    server = th.start(timeout_s=120)
    app = server.app
    try:
        assert wait_until(lambda: app.frames_tracked > 5, 120)
        truth = {c.name: c.T_world_cam for c in app.rig.cameras}
        bump = make_T(so3_exp(np.radians([0.5, 0.0, 0.4])), [0.0, 0.010, 0.0])
        bumped = app.rig.with_camera_poses({"cam1": truth["cam1"] @ bump})
        th.call(app.use_rig, bumped)  # the rig now says cam1 is where it no longer is

        assert _post(server, "/api/calibration/extrinsics/apply")[0] == 400
        code, body = _post(server, "/api/calibration/extrinsics/start", {"frames": 2})
        assert code == 400 and "frames: 2" in body["error"]
        # The GUI's button: collects, then checks on its own.
        th.call(server.scene.panels.calibration.press, "extrinsics/start", None)
        step = app.calibration.extrinsics
        assert wait_until(lambda: step.check is not None, 180), step.to_json()
        lines = step.to_json()["check"]["lines"]
        print("camera check:", *lines, sep="\n  ")
        assert step.check.moved == ["cam1"], lines
        panel = server.scene.panels.calibration
        assert wait_until(lambda: "cam1" in panel.gui_cal_ext.content, 10)  # panel tick
        code, body = _post(server, "/api/calibration/extrinsics/apply")
        assert code == 200 and body["applied"] == ["cam1"]
        for name in ("cam0", "cam2"):
            assert np.allclose(app.rig.camera(name).T_world_cam, truth[name])
        D = inv_T(truth["cam1"]) @ app.rig.camera("cam1").T_world_cam
        err_mm, err_deg = 1000 * np.linalg.norm(D[:3, 3]), np.degrees(rotation_angle_rad(D[:3, :3]))
        print(f"re-estimated cam1: {err_mm:.2f} mm, {err_deg:.3f} deg from the truth")
        assert err_mm < 1.0 and err_deg < 0.1
        assert "extrinsics" in app.rig.extra["calibration"]
        # The frusta follow, tracking goes on with the fixed rig.
        pos = server.scene.bodies.h["/cameras/cam1"].position
        assert np.allclose(pos, app.rig.camera("cam1").T_world_cam[:3, 3], atol=1e-6)
        n = app.frames_tracked
        assert wait_until(lambda: app.frames_tracked > n + 5, 30)
        assert app.state.T_world_head is not None
        code, body = _post(server, "/api/calibration/extrinsics/apply")
        assert code == 400 and "start collecting" in body["error"]
        code, body = _post(server, "/api/calibration/lens/start")
        assert code == 404
    finally:
        th.stop()
