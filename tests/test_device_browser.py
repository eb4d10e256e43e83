"""The device page (``/camera``) in real headless Chromium: its camera is Chromium's fake
camera playing a clip of the simulated handheld (``navapp/sim/handheld.py``), its frames
go through the device upload path, and the page draws the scene with three.js.

Checked on screenshots against the simulation's truth: the drawn stimulation point, and
the cortex covering where the true device camera sees it. Also the page's OpenCV-to-GL
camera (``static/device_camera.js``) against ``geometry.project_points``, and the page
that says the camera needs https when the page is not a secure context.
"""

from __future__ import annotations

import json
from contextlib import contextmanager
from typing import Any

import cv2
import numpy as np
import pytest

from navapp.devtools import CHROMIUM, chromium, start_demo
from navapp.geometry import inv_T, look_at_T_world_cam, project_points, transform_points
from navapp.server.service.loop_thread import wait_until
from navapp.sim.handheld import HandheldFeed, HandheldPath, SimHandheld, write_y4m

pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(not CHROMIUM.exists(), reason="chromium is not installed"),
]
TIMEOUT_MS = 120_000  # software WebGL on a loaded machine
INSECURE_HOST = "navapp.test"  # mapped to 127.0.0.1: plain http on it is no secure context
CLIP = HandheldPath(views=8, azimuth_deg=(-40.0, -18.0), elevation_deg=(30.0, 35.0))


@pytest.fixture(scope="module")
def clip(tmp_path_factory):
    """The handheld's frames (one sweep of the arc) as a y4m clip, with their true poses."""
    hh = SimHandheld(path=CLIP)
    frames = range(CLIP.views)
    images = [hh.render(f) for f in frames]
    truth = {f: (hh.T_cam_head(f), hh.camera(f).K) for f in frames}
    path = write_y4m(tmp_path_factory.mktemp("clip") / "handheld.y4m", images)
    hh.close()
    return path, images, truth


@pytest.fixture(scope="module")
def pw():
    """One Playwright for the module: a second one cannot start while the first runs."""
    from playwright.sync_api import sync_playwright

    p = sync_playwright().start()
    yield p
    p.stop()


def fake_camera(pw, clip_path, *extra: str):
    """Chromium whose camera plays ``clip_path`` (y4m), granted without asking."""
    return chromium(
        pw,
        [
            "--use-fake-device-for-media-stream",
            "--use-fake-ui-for-media-stream",
            f"--use-file-for-fake-video-capture={clip_path}",
            *extra,
        ],
    )


@contextmanager
def demo_with_camera(pw, clip_path, *extra: str, **demo_kw: Any):
    """The demo tracking, and a Chromium whose camera plays ``clip_path``."""
    th, server = start_demo(image_scale=1 / 3, **demo_kw)
    browser = fake_camera(pw, clip_path, *extra)
    try:
        assert wait_until(lambda: server.app.frames_tracked > 5, 60)
        yield server, browser
    finally:
        browser.close()
        th.stop()


@pytest.fixture(scope="module")
def demo(clip, pw):
    with demo_with_camera(
        pw,
        clip[0],
        f"--host-resolver-rules=MAP {INSECURE_HOST} 127.0.0.1",
        allow_hosts=(INSECURE_HOST,),
        handheld=HandheldFeed(seed=1),
    ) as running:
        yield running


def test_page_camera_projects_as_opencv(demo) -> None:
    """The GL view and projection of a pose and K put points on OpenCV's pixels."""
    server, browser = demo
    rng = np.random.default_rng(3)
    cases = []
    for _ in range(20):
        K = np.array([[rng.uniform(300, 1500), 0, rng.uniform(100, 700)], [0, 0, 0], [0, 0, 1.0]])
        K[1, 1] = K[0, 0] * rng.uniform(0.9, 1.1)
        K[1, 2] = rng.uniform(80, 500)
        eye = rng.normal(0, 0.3, 3)
        T_cam_head = inv_T(look_at_T_world_cam(eye, rng.normal(0, 0.02, 3), np.array([0, 0, 1.0])))
        points = rng.normal(0, 0.05, (5, 3))
        cases.append((K, T_cam_head, points, 800, 600))
    page = browser.new_page()
    page.set_default_timeout(TIMEOUT_MS)
    try:
        page.goto(f"http://127.0.0.1:{server.port}/static/navapp.css")  # any page of the server
        got = page.evaluate(
            """async (cases) => {
              const m = await import('/static/device_camera.js');
              return cases.map(([K, T, pts, w, h]) => {
                const view = m.viewMatrix(T), proj = m.projectionMatrix(K, w, h);
                return pts.map((p) => m.projectPixel(view, proj, w, h, p));
              });
            }""",
            [[K.tolist(), T.tolist(), p.tolist(), w, h] for K, T, p, w, h in cases],
        )
    finally:
        page.close()
    for (K, T, points, _, _), uv in zip(cases, got, strict=True):
        want = project_points(K, np.zeros(5), T, points)
        assert np.abs(np.array(uv) - want).max() < 1e-6, (uv, want)


def _open_device_page(browser, server, size: tuple[int, int]):
    page = browser.new_page(viewport={"width": size[0], "height": size[1]})
    page.set_default_timeout(TIMEOUT_MS)
    page.goto(f"http://127.0.0.1:{server.port}/camera?autostart=1")
    page.wait_for_function(
        "window.navappDevice && navappDevice.scene && navappDevice.drawn"
        " && navappDevice.drawn.tracked && navappDevice.drawn.scene.stim_head"
    )
    return page


def _frozen(page) -> dict:
    """Stop the page's capture and drawing on a tracked frame with a stimulation point;
    what it drew then."""
    for _ in range(40):
        page.evaluate("navappDevice.paused = true")
        page.wait_for_timeout(300)  # an upload in flight lands in `next`, never drawn
        d = page.evaluate("navappDevice.drawn")
        if d["tracked"] and d["scene"]["stim_head"] is not None:
            # The header and footer change with every state of the rig: out of the way, so
            # that the view stays where it was measured between two screenshots.
            page.evaluate(
                "for (const e of document.querySelectorAll('header, footer'))"
                " e.style.display = 'none'"
            )
            page.wait_for_timeout(200)
            return d
        page.evaluate("navappDevice.paused = false")
        page.wait_for_function(f"navappDevice.drawn.frame > {d['frame']}")
    raise AssertionError("the page drew no tracked frame with a stimulation point")


def _shot(page) -> tuple[np.ndarray, np.ndarray]:
    """The screen within the video frame's box (image, 3D layer, marks), cut at whole
    pixels, and where that box's corner falls in the cut (a fraction of a pixel)."""
    box = page.evaluate(
        "(() => { const r = document.getElementById('video-frame').getBoundingClientRect();"
        " return [r.x, r.y, r.width, r.height]; })()"
    )
    full = cv2.imdecode(np.frombuffer(page.screenshot(), np.uint8), cv2.IMREAD_COLOR)
    x, y, w, h = box
    x0, y0 = round(x), round(y)
    return full[y0 : y0 + int(h), x0 : x0 + int(w)], np.array([x - x0, y - y0])


def _which_frame(truth: dict, T_cam_head: np.ndarray) -> int:
    """The clip frame the page drew: the true pose nearest the tracked one."""
    return min(truth, key=lambda f: np.linalg.norm(truth[f][0][:3, 3] - T_cam_head[:3, 3]))


def _to_shot(uv: np.ndarray, shot: tuple, size: tuple[int, int]) -> np.ndarray:
    """Image pixels (OpenCV convention) to pixels of ``shot`` (``_shot``)."""
    h, w = shot[0].shape[:2]
    return shot[1] + (uv + 0.5) * np.array([w / size[0], h / size[1]]) - 0.5


def test_device_page_draws_the_scene_on_the_head(demo, clip, tmp_path) -> None:
    server, browser = demo
    _, images, truth = clip
    clip_h, clip_w = images[0].shape[:2]
    page = _open_device_page(browser, server, (1024, 768))
    try:
        devices = server.app.devices
        assert wait_until(lambda: devices.status()["tablet"]["tracked"], 30)
        assert wait_until(lambda: devices.status()["tablet"]["fps"] > 0, 30)
        status = json.loads(page.evaluate("fetch('/api/status').then((r) => r.text())"))
        dev = status["devices"]["tablet"]
        assert dev["calibrated"] is False and {"tracked", "reprojection_px", "fps"} <= dev.keys()
        assert "UNCALIBRATED" in page.locator("#warnings").text_content()
        drawn = _frozen(page)
        size = (drawn["camera"]["width"], drawn["camera"]["height"])  # what Chromium delivers
        T_cam_head = np.array(drawn["T_cam_head"])
        f = _which_frame(truth, T_cam_head)
        T_true, K_clip = truth[f]
        err_mm = 1000 * np.linalg.norm(T_true[:3, 3] - T_cam_head[:3, 3])
        assert err_mm < 10, f"device pose {err_mm:.1f} mm from the truth of clip frame {f}"
        assert drawn["frame"] == drawn["posed_frame"]  # drawn with its own pose
        assert drawn["reprojection_px"] < 2
        shot = _shot(page)
        full = shot[0]
        cv2.imwrite(str(tmp_path / "overlay.png"), full)

        # The stimulation point: the orange sphere's centre against the head-frame point
        # the page was given, seen by the true handheld camera.
        stim_head = np.array(drawn["scene"]["stim_head"])
        uv_clip = project_points(K_clip, np.zeros(5), T_true, stim_head)
        uv_img = (uv_clip + 0.5) * np.array(size) / np.array([clip_w, clip_h]) - 0.5
        want = _to_shot(uv_img, shot, size)
        b, g, r = (full[..., i].astype(int) for i in range(3))
        orange = (r > 200) & (g > 95) & (g < 145) & (b < 70)
        x0, y0 = (int(round(v)) for v in want)
        win = np.zeros_like(orange)
        win[max(0, y0 - 25) : y0 + 26, max(0, x0 - 25) : x0 + 26] = True
        ys, xs = np.nonzero(orange & win)
        assert len(xs) > 20, f"no stimulation point drawn near {want} (clip frame {f})"
        centre = np.array([xs.mean(), ys.mean()])
        K_dev = np.array(drawn["camera"]["K"])
        as_tracked = _to_shot(project_points(K_dev, np.zeros(5), T_cam_head, stim_head), shot, size)
        print(
            f"stimulation point: drawn {centre}, truth {want}, from the tracked pose "
            f"{as_tracked}; clip frame {f}, pose {err_mm:.1f} mm, image {size}, shot {full.shape}"
        )
        assert np.linalg.norm(centre - as_tracked) < 1.0  # the page's camera is the tracked one
        assert np.linalg.norm(centre - want) < 2.0

        # The cortex: alone (no scalp, coil, marks), against the frame without the 3D layer.
        page.evaluate(
            """(() => { const s = navappDevice.scene;
              s.scene.remove(s.coil, s.targets, s.stim, s.pending);
              s.mri.getObjectByName('scalp').visible = false;
              for (const id of ['warnings', 'stats'])
                document.getElementById(id).style.visibility = 'hidden';
              navappDevice.redraw(); })()"""
        )
        page.wait_for_timeout(300)
        cortex = _shot(page)[0]
        page.evaluate("document.getElementById('gl-overlay').style.visibility = 'hidden'")
        page.wait_for_timeout(300)
        plain = _shot(page)[0]
        h, w = (min(a, b) for a, b in zip(cortex.shape[:2], plain.shape[:2], strict=True))
        cortex, plain = cortex[:h, :w], plain[:h, :w]
        changed = np.abs(cortex.astype(int) - plain.astype(int)).max(axis=2) > 30
        mask = np.zeros((clip_h, clip_w), np.uint8)
        a = server.app.anatomy
        cortex_head = transform_points(server.app.navigator.T_head_mri, a.cortex.vertices)
        tri = project_points(K_clip, np.zeros(5), T_true, cortex_head)[a.cortex.faces]
        for t in np.round(tri * 16).astype(np.int32):  # one by one: overlaps must not cancel
            cv2.fillConvexPoly(mask, t, 1, cv2.LINE_8, shift=4)
        screen = cv2.resize(mask, (w, h), interpolation=cv2.INTER_NEAREST)
        inner = cv2.erode(screen, np.ones((7, 7), np.uint8)).astype(bool)
        outer = cv2.dilate(screen, np.ones((7, 7), np.uint8)).astype(bool)
        covered = (changed & inner).sum() / inner.sum()
        spill = (changed & ~outer).sum() / max(1, changed.sum())
        cv2.imwrite(str(tmp_path / "cortex.png"), cortex)
        cv2.imwrite(str(tmp_path / "plain.png"), plain)
        print(f"cortex: {covered:.3f} of the projected region covered, {spill:.3f} outside it")
        assert inner.sum() > 5000
        assert covered > 0.9 and spill < 0.03
    finally:
        page.close()


def test_side_by_side_mode_shows_the_view_from_the_device(demo) -> None:
    server, browser = demo
    page = _open_device_page(browser, server, (844, 390))
    try:
        page.click("#mode")
        page.wait_for_function("navappDevice.drawn.mode === 'side'")
        assert _frozen(page)["mode"] == "side"
        boxes = [page.locator(s).bounding_box() for s in ("#image", "#gl-side")]
        assert all(b["width"] > 100 for b in boxes)
        assert boxes[0]["x"] + boxes[0]["width"] <= boxes[1]["x"] + 1  # beside, in landscape
        side = cv2.imdecode(np.frombuffer(page.screenshot(), np.uint8), cv2.IMREAD_COLOR)
        x, y, w, h = (int(round(boxes[1][k])) for k in ("x", "y", "width", "height"))
        pane = side[y : y + h, x : x + w]
        assert (pane.max(axis=2) > 60).mean() > 0.05  # the cortex is drawn there
    finally:
        page.close()


def test_plain_http_page_says_the_camera_needs_https(demo) -> None:
    server, browser = demo
    page = browser.new_page(viewport={"width": 390, "height": 844})
    page.set_default_timeout(TIMEOUT_MS)
    try:
        page.goto(f"http://{INSECURE_HOST}:{server.port}/camera?autostart=1")
        box = page.locator("#needs-https")
        box.wait_for(state="visible")
        text = box.text_content()
        assert "The camera needs https" in text
        assert f"https://{INSECURE_HOST}:{server.port}/camera" in text
        assert page.locator("#needs-https img").evaluate("(i) => i.complete && i.naturalWidth > 0")
    finally:
        page.close()


def test_simulated_handheld_goes_through_the_device_path(demo) -> None:
    """``navapp demo --device sim``: the page takes the demo's handheld frames for its
    camera, uploads them, and they are tracked as a device's."""
    server, browser = demo
    page = browser.new_page(viewport={"width": 844, "height": 390})
    page.set_default_timeout(TIMEOUT_MS)
    try:
        page.goto(f"http://127.0.0.1:{server.port}/camera?source=sim&autostart=1")
        page.wait_for_function(
            "window.navappDevice && navappDevice.drawn && navappDevice.drawn.tracked"
        )
        dev = server.app.devices.status()["handheld"]
        assert dev["frames"] > 0 and not dev["calibrated"]
        assert server.handheld.served >= dev["frames"]
    finally:
        page.close()


def test_lost_head_tags_grey_the_last_pose(demo, clip, pw, tmp_path) -> None:
    """Frames without the head after tracked ones: the page says the tags are lost and
    greys the scene it keeps at the last tracked pose, instead of showing it as current."""
    server, _ = demo
    _, images, _ = clip
    blank = np.full_like(images[0], 90)
    path = write_y4m(tmp_path / "lost.y4m", [*images[:4], *[blank] * 4])
    browser = fake_camera(pw, path)
    try:
        page = browser.new_page(viewport={"width": 1024, "height": 768})
        page.set_default_timeout(TIMEOUT_MS)
        page.goto(f"http://127.0.0.1:{server.port}/camera?autostart=1")
        page.wait_for_function(  # and stop there: the next frame could be a tracked one
            """(() => { const d = window.navappDevice && navappDevice.drawn;
              if (!d || d.tracked || d.posed_frame === null) return false;
              navappDevice.paused = true;
              return true; })()"""
        )
        drawn = page.evaluate("navappDevice.drawn")
        assert drawn["posed_frame"] < drawn["frame"]  # the scene stays at an older frame's pose
        assert "HEAD TAGS LOST" in page.locator("#warnings").text_content()
        assert "bad" in page.locator("#warnings").get_attribute("data-warnings")
        grey = page.locator("#gl-overlay").evaluate("(c) => getComputedStyle(c).filter")
        assert "grayscale(1)" in grey, grey
    finally:
        browser.close()
