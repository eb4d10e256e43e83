"""The device page's camera calibration and live updates in real headless Chromium.

Chromium's fake camera plays a chessboard rendered through known intrinsics
(``tests/test_intrinsics.ChessboardCamera``, as a y4m clip); the page is driven as a
clinician would: "Calibrate camera", the coverage view filling up, "Calibrate", the
result, "Accept", and the UNCALIBRATED warning gone. Screenshots at a phone's 390x844
and a tablet's 1024x768 are written to the test's folder. Also: the scene's state follows
the live channel (a new target arrives as an event, without polling) and the 3D scene is
drawn in the 3D view's own colours.
"""

from __future__ import annotations

import base64
import json
import urllib.request

import cv2
import numpy as np
import pytest

from navapp.devtools import CHROMIUM
from navapp.server.service.device_calibration import READY_VIEWS
from navapp.sim.handheld import write_y4m
from tests import test_device_browser
from tests.test_intrinsics import K_TRUE, ChessboardCamera, H, W

pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(not CHROMIUM.exists(), reason="chromium is not installed"),
]
pw = test_device_browser.pw  # one Playwright for the module (the fixture)
TIMEOUT_MS = 180_000  # software WebGL and board detection on a loaded machine
# The page has its scene's state and follows the channel (then its counts can be read).
LIVE = "window.navappDevice && navappDevice.live && navappDevice.scene?.targetList"


@pytest.fixture(scope="module")
def board_clip(tmp_path_factory):
    """30 board poses, each held for 4 frames (a hand holds the board still a moment)."""
    camera, rng = ChessboardCamera(), np.random.default_rng(9)
    images = []
    for _ in range(30):
        grey = camera.render(*camera.pose(rng, 45, 0.75), rng)
        images += [cv2.cvtColor(grey, cv2.COLOR_GRAY2BGR)] * 4
    return write_y4m(tmp_path_factory.mktemp("clip") / "board.y4m", images, fps=15)


@pytest.fixture(scope="module")
def demo(board_clip, pw):
    with test_device_browser.demo_with_camera(pw, board_clip) as running:
        yield running


def _get(server, path: str) -> dict:
    with urllib.request.urlopen(f"http://127.0.0.1:{server.port}{path}", timeout=30) as r:
        return json.loads(r.read())


def _post(server, path: str, body: dict) -> dict:
    req = urllib.request.Request(
        f"http://127.0.0.1:{server.port}{path}",
        json.dumps(body).encode(),
        {"Content-Type": "application/json"},
    )
    with urllib.request.urlopen(req, timeout=30) as r:
        return json.loads(r.read())


def _open(browser, server, size: tuple[int, int]):
    page = browser.new_page(viewport={"width": size[0], "height": size[1]})
    page.set_default_timeout(TIMEOUT_MS)
    page.goto(f"http://127.0.0.1:{server.port}/camera?autostart=1")
    page.wait_for_function("window.navappDevice && navappDevice.drawn && navappDevice.scene")
    return page


def _canvas_grey(page, canvas_id: str) -> np.ndarray:
    url = page.evaluate(f"document.getElementById('{canvas_id}').toDataURL('image/png')")
    data = np.frombuffer(base64.b64decode(url.split(",", 1)[1]), np.uint8)
    return cv2.imdecode(data, cv2.IMREAD_GRAYSCALE)


def _off_homography_px(grey: np.ndarray) -> float | None:
    """RMS distance (px) of the board's corners from the best homography of the board
    plane: 0 for a pinhole image (up to detection noise), more the more the lens bends."""
    ok, corners = cv2.findChessboardCorners(grey, (9, 6))
    if not ok:
        return None
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 40, 1e-4)
    corners = cv2.cornerSubPix(grey, corners, (5, 5), (-1, -1), crit).reshape(-1, 2)
    board = np.array([(j, i) for i in range(6) for j in range(9)], np.float64)
    Hm, _ = cv2.findHomography(board, corners, 0)
    fit = cv2.perspectiveTransform(board.reshape(-1, 1, 2), Hm).reshape(-1, 2)
    return float(np.sqrt(np.mean(np.sum((fit - corners) ** 2, axis=1))))


def _straightness(page, frames: int = 3) -> tuple[float, float]:
    """Over a few frames the page drew undistorted: the board as captured (``#image``)
    and as drawn under the 3D layer (``#image-gl``), each off its homography (px, mean)."""
    got: list[tuple[float, float]] = []
    last = None
    for _ in range(40):
        page.wait_for_function(
            "(last) => navappDevice.drawn.undistorted && navappDevice.drawn.frame !== last",
            arg=last,
        )
        last = page.evaluate("navappDevice.paused = true; navappDevice.drawn.frame")
        raw = _off_homography_px(_canvas_grey(page, "image"))
        pinhole = _off_homography_px(_canvas_grey(page, "image-gl"))
        page.evaluate("navappDevice.paused = false")
        if raw is not None and pinhole is not None:
            got.append((raw, pinhole))
            if len(got) == frames:
                return tuple(np.mean(got, axis=0))
    raise AssertionError(f"only {len(got)} frames whose board was whole in both images")


def test_scene_follows_the_live_channel_in_the_3d_views_colours(demo) -> None:
    server, browser = demo
    page = _open(browser, server, (1024, 768))
    try:
        page.wait_for_function(f"{LIVE} && navappDevice.live.refreshes.hello >= 1")
        style = _get(server, "/api/scene/state")["style"]
        pal = page.evaluate("navappDevice.scene.palette()")
        assert pal["scalp"] == style["scalp"]["rgb"] and pal["coil"] == style["coil"]["rgb"]
        assert pal["stim"] == style["stim"] and pal["axis"] == style["axis"]
        assert pal["pending"] == style["pending"]
        n = len(page.evaluate("navappDevice.scene.targetList"))
        point = server.app.anatomy.cortex.vertices[100].tolist()
        _post(server, "/api/targets", {"name": "from the test", "point_mri": point})
        page.wait_for_function(f"navappDevice.scene.targetList.length === {n + 1}")
        live = page.evaluate("navappDevice.live")
        assert live["refreshes"]["event"] >= 1 and live["refreshes"]["poll"] == 0, live
        assert live["messages"] > 10  # the guidance states come on the same channel
        pal = page.evaluate("navappDevice.scene.palette()")
        assert style["target"] in pal["targets"] or style["active"] in pal["targets"]
    finally:
        page.close()


# A websocket that never opens and closes at once, as a proxy that drops the channel would.
DEAD_CHANNEL = """window.WebSocket = class {
  constructor() { setTimeout(() => this.onclose && this.onclose(), 50); }
  close() {}
};"""


def test_scene_is_polled_while_the_live_channel_is_down(demo) -> None:
    server, browser = demo
    page = browser.new_page(viewport={"width": 1024, "height": 768})
    page.set_default_timeout(TIMEOUT_MS)
    page.add_init_script(DEAD_CHANNEL)
    try:
        page.goto(f"http://127.0.0.1:{server.port}/camera")
        page.wait_for_function(f"{LIVE} && navappDevice.live.refreshes.poll >= 1")
        n = len(page.evaluate("navappDevice.scene.targetList"))
        point = server.app.anatomy.cortex.vertices[200].tolist()
        _post(server, "/api/targets", {"name": "while polling", "point_mri": point})
        page.wait_for_function(f"navappDevice.scene.targetList.length === {n + 1}")
        live = page.evaluate("navappDevice.live")
        assert live["messages"] == 0 and live["refreshes"]["event"] == 0, live
    finally:
        page.close()


def test_device_page_calibrates_its_camera(demo, tmp_path) -> None:
    server, browser = demo
    page = _open(browser, server, (1024, 768))
    try:
        assert "UNCALIBRATED" in page.locator("#warnings").text_content()
        page.screenshot(path=str(tmp_path / "uncalibrated-1024x768.png"))
        page.locator("#calibrate").click()
        page.wait_for_function(
            "navappDevice.drawn.calibrating && navappDevice.drawn.views_kept >= 3"
        )
        assert page.locator("#calib").is_visible()
        assert "chessboard 9x6" in page.locator("#calib-board").text_content()
        assert page.locator("#calib-go").is_disabled()  # too few views yet
        page.screenshot(path=str(tmp_path / "calibrating-1024x768.png"))
        page.set_viewport_size({"width": 390, "height": 844})
        page.wait_for_timeout(500)
        page.screenshot(path=str(tmp_path / "calibrating-390x844.png"))
        page.set_viewport_size({"width": 1024, "height": 768})
        page.wait_for_function(f"navappDevice.drawn.views_kept >= {READY_VIEWS}")
        page.locator("#calib-go").click()
        page.wait_for_selector("#calib-result:not([hidden])")
        result = page.locator("#calib-result").text_content()
        assert "RMS" in result and "fx" in result, result
        page.screenshot(path=str(tmp_path / "result-1024x768.png"))
        step = server.app.devices.calibration.steps["tablet"]
        fx = step.result.intrinsics.K[0, 0]
        assert abs(fx / K_TRUE[0, 0] - 1) < 0.02, fx  # a JPEG of a browser canvas: 2 %
        page.locator("#calib-accept").click()
        page.wait_for_function(
            """(() => { const d = navappDevice.drawn;
              return d && !d.calibrating && d.camera && d.camera.calibrated; })()"""
        )
        assert "UNCALIBRATED" not in (page.locator("#warnings").text_content() or "")
        assert not page.locator("#calib").is_visible()
        # The lens is strong (k1 -0.28): drawn through the pinhole, the board is straight.
        raw, pinhole = _straightness(page)
        print(f"board off a homography: {raw:.2f} px as captured, {pinhole:.2f} px undistorted")
        assert pinhole < 0.15 and raw > 3 * pinhole
        page.screenshot(path=str(tmp_path / "calibrated-1024x768.png"))
        assert _get(server, "/api/status")["devices"]["tablet"]["calibrated"]
        assert (server.app.session_dir / "calibrations" / f"device-tablet-{W}x{H}.yml").is_file()
    finally:
        page.close()
