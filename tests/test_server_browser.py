"""The real thing: headless Chromium opens the page, renders the scene, clicks the brain
(Playwright's Python API driving Debian's Chromium).

Skips when Debian's chromium is not installed (``.ci/run`` installs it).
"""

from __future__ import annotations

import time

import cv2
import numpy as np
import pytest

from navapp.devtools import CHROMIUM, chromium
from navapp.geometry import look_at_T_world_cam
from navapp.server.launch import demo_app
from navapp.server.scene.ar import viser_camera_pose
from navapp.server.service.loop_thread import AppThread, wait_until
from navapp.server.viser_private import client_camera
from navapp.server.web.server import Server

pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(not CHROMIUM.exists(), reason="chromium is not installed"),
]
W, H = 1000, 700


class Browser:
    """One page of a headless Chromium under Playwright, at a viewport of ``width x height``."""

    def __init__(self, url: str, width: int = W, height: int = H) -> None:
        from playwright.sync_api import sync_playwright

        self._pw = sync_playwright().start()
        self._browser = chromium(self._pw)
        self.page = self._browser.new_page(viewport={"width": width, "height": height})
        self.page.set_default_timeout(120_000)  # software WebGL on a loaded machine
        self.page.goto(url)

    def evaluate(self, expression: str):
        return self.page.evaluate(expression)

    def screenshot(self) -> bytes:
        return self.page.screenshot()

    def click(self, x: float, y: float) -> None:
        self.page.mouse.click(x, y)

    def press(self, key: str) -> None:
        self.page.keyboard.press(key)

    def close(self) -> None:
        self._browser.close()
        self._pw.stop()


@pytest.fixture(scope="module")
def service():
    async def main() -> Server:
        return await Server(demo_app(image_scale=1 / 3, loop_s=1.0), "127.0.0.1", 0).start()

    th = AppThread(main)
    server = th.start(timeout_s=60)
    assert wait_until(lambda: server.app.frames_tracked > 5, 60)
    yield th, server
    th.stop()


def test_browser_renders_scene_and_click_proposes_a_target(service, tmp_path) -> None:
    th, server = service
    artifacts = tmp_path
    scene = server.scene
    browser = Browser(f"http://127.0.0.1:{server.port}/viser/")
    try:
        assert wait_until(
            lambda: any(client_camera(v.client).image_height for v in scene.views.values()), 30
        ), "the page never connected to the scene"
        _cid, view = next(iter(scene.views.items()))
        # Look straight down at the tracked head from 35 cm, so the brain fills the centre.
        st = server.app.state
        c = st.T_world_head[:3, 3] + 0.03 * st.T_world_head[:3, 2]
        T = look_at_T_world_cam(c + 0.35 * st.T_world_head[:3, 2], c, st.T_world_head[:3, 1])
        pose = viser_camera_pose(T, 0.35)

        def aim() -> None:
            cam = view.client.camera
            cam.position = pose["position"]
            cam.look_at = pose["look_at"]
            cam.up_direction = pose["up"]

        time.sleep(4.0)  # the client fades the scene in; software WebGL is slow
        for _ in range(2):  # aim after the client settled its initial camera
            th.call(aim)
            time.sleep(1.5)

        def shot() -> np.ndarray:
            png = browser.screenshot()
            return cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)

        def middle(img: np.ndarray) -> np.ndarray:
            h, w = img.shape[:2]  # the viewport (the window less what headless reserves)
            return img[h // 2 - 30 : h // 2 + 30, w // 2 - 30 : w // 2 + 30].astype(int)

        deadline = time.monotonic() + 40  # the scene fades in slowly with software WebGL
        img = shot()

        def brain_in_middle(img: np.ndarray) -> bool:
            return bool(np.mean(middle(img).sum(axis=2) < 720) > 0.5)

        while not brain_in_middle(img) and time.monotonic() < deadline:
            time.sleep(1.0)
            img = shot()
        cv2.imwrite(str(artifacts / "browser_top_view.png"), img)
        h, w = img.shape[:2]
        centre = middle(img)
        assert img.std() > 10 and centre.std() > 5, "the canvas looks blank"
        assert brain_in_middle(img), "no brain at the centre of the view"

        n, active = len(server.app.targets), server.app.active_id
        browser.click(w / 2, h / 2)
        assert wait_until(lambda: server.app.pending is not None, 10), "the click proposed nothing"
        # A click proposes: no target is added, the active one stays, until it is confirmed.
        assert len(server.app.targets) == n and server.app.active_id == active
        st = server.app.state
        T_world_mri = st.T_world_head @ st.T_head_mri
        point_mri = server.app.pending.target.point_mri
        got = T_world_mri[:3, :3] @ point_mri + T_world_mri[:3, 3]
        # The click was along the view's axis: the target lies on that line, on the cortex.
        d = T[:3, 2]
        off_axis = np.linalg.norm(np.cross(got - T[:3, 3], d))
        assert off_axis < 0.004
    finally:
        browser.close()


def test_p_key_logs_a_pulse_also_from_the_3d_view(service) -> None:
    th, server = service
    app = server.app
    browser = Browser(f"http://127.0.0.1:{server.port}/", 900, 600)
    try:
        loaded = (
            "(() => { const d = document.getElementById('viewer').contentDocument;"
            " return d?.readyState === 'complete'"
            " && d.location.pathname.startsWith('/viser/v/'); })()"
        )
        assert wait_until(lambda: browser.evaluate(loaded) is True, 30), "index did not load"

        def press() -> None:
            browser.press("p")

        n = len(app.pulses)
        browser.evaluate("document.body.focus()")
        press()
        assert wait_until(lambda: len(app.pulses) == n + 1, 10), "P on the page logged nothing"
        browser.evaluate(
            "const v = document.getElementById('viewer'); v.focus(); v.contentWindow.focus()"
        )
        focused = "document.getElementById('viewer').contentDocument.hasFocus()"
        assert browser.evaluate(focused) is True
        press()
        assert wait_until(lambda: len(app.pulses) == n + 2, 10), "P in the 3D view logged nothing"
        time.sleep(0.5)
        assert len(app.pulses) == n + 2  # one key press, one pulse

        # A reload of the page brings back the view its 3D viewer had.
        scene = server.scene
        key = browser.evaluate("document.getElementById('viewer').contentWindow.location.pathname")
        key = key.strip("/").split("/")[-1]
        assert wait_until(lambda: any(v.key == key for v in scene.views.values()), 20)
        cid = next(c for c, v in scene.views.items() if v.key == key)
        th.call(scene.set_view, cid, "AR cam0")
        browser.evaluate("location.reload()")
        assert wait_until(lambda: cid not in scene.views, 20), "the reload kept the old client"
        assert wait_until(lambda: browser.evaluate(loaded) is True, 30), "index did not reload"
        assert wait_until(
            lambda: any(v.mode == "AR cam0" for v in scene.views.values() if v.key == key), 20
        ), f"view not restored: {[(v.key, v.mode) for v in scene.views.values()]}"
    finally:
        browser.close()
