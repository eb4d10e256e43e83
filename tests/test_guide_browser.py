"""The guide page in a real browser (Playwright + Debian Chromium) on the live demo, at a
tablet's landscape and portrait sizes: it shows what /api/status says for the same frame,
big enough, at the tracking rate, always with a reason when off, "not tracked" as soon as
the coil is lost, and never a number older than 200 ms as current."""

from __future__ import annotations

import asyncio
import json
import urllib.request
from concurrent.futures import ThreadPoolExecutor

import pytest

from navapp.devtools import CHROMIUM, chromium
from navapp.server.launch import demo_app
from navapp.server.service.loop_thread import AppThread, wait_until
from navapp.server.web.server import Server

pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(not CHROMIUM.exists(), reason="chromium is not installed"),
]
VIEWPORTS = [(1024, 768), (768, 1024)]
TIMEOUT_MS = 90_000  # a loaded 2-core machine


@pytest.fixture(scope="module")
def demo():
    from playwright.sync_api import sync_playwright

    async def main() -> Server:
        return await Server(demo_app(image_scale=0.25, loop_s=1.0), "127.0.0.1", 0).start()

    th = AppThread(main)
    server = th.start(timeout_s=120)
    assert wait_until(lambda: server.app.frames_tracked > 10, 90)
    with sync_playwright() as p:
        browser = chromium(p)
        yield th, server, browser
        browser.close()
    th.stop()


def open_guide(browser, server, size, route=None):
    page = browser.new_page(viewport={"width": size[0], "height": size[1]})
    page.set_default_timeout(TIMEOUT_MS)
    if route is not None:
        page.route_web_socket("**/api/live", route)
    page.goto(f"http://127.0.0.1:{server.port}/guide")
    page.wait_for_function("window.guideLog && window.guideLog.length > 5")
    return page


def status(server) -> dict:
    with urllib.request.urlopen(f"http://127.0.0.1:{server.port}/api/status", timeout=30) as r:
        return json.load(r)


def guide_log(page) -> list[dict]:
    return page.evaluate("window.guideLog")


@pytest.mark.parametrize("size", VIEWPORTS)
def test_guide_shows_the_status_distance_big_and_in_view(demo, size) -> None:
    _th, server, browser = demo
    page = open_guide(browser, server, size)
    try:
        truth: dict[int, float] = {}
        matched: list[tuple[int, float, float]] = []
        for _ in range(20):  # until enough frames were seen by both
            for _ in range(15):
                nav = status(server)["navigation"]
                if nav["guidance"] is not None:
                    truth[nav["frame"]] = nav["guidance"]["distance_mm"]
            shown = {
                e["frame"]: float(e["distance"])
                for e in guide_log(page)
                if e["fresh"] and e["distance"] != "—"
            }
            matched = [(f, shown[f], d) for f, d in truth.items() if f in shown]
            if len(matched) >= 3:
                break
            page.wait_for_timeout(200)
        assert len(matched) >= 3, (len(truth), len(shown))
        for f, on_page, d in matched:
            assert abs(on_page - d) <= 0.05 + 1e-9, (f, on_page, d)
        box = page.evaluate(
            """() => { const e = document.querySelector('[data-guide="distance_mm"]');
                const r = e.getBoundingClientRect();
                return {font: parseFloat(getComputedStyle(e).fontSize), h: innerHeight,
                        w: innerWidth, top: r.top, bottom: r.bottom, left: r.left,
                        right: r.right}; }"""
        )
        assert box["font"] >= 0.1 * box["h"], box
        assert box["top"] >= 0 and box["bottom"] <= box["h"], box  # on screen, not cut off
        assert box["left"] >= 0 and box["right"] <= box["w"], box
        for hook in ("tilt_deg", "handle_deg", "gap_mm", "state", "reason"):
            assert page.locator(f'[data-guide="{hook}"]').is_visible(), hook
    finally:
        page.close()


@pytest.mark.parametrize("size", VIEWPORTS)
def test_guide_keeps_up_with_tracking(demo, size) -> None:
    _th, server, browser = demo
    app = server.app
    page = open_guide(browser, server, size)
    try:
        page.evaluate(
            """() => { window.seenFrames = new Set();
                new MutationObserver(() => window.seenFrames.add(
                    document.documentElement.getAttribute('data-guide-frame')))
                .observe(document.documentElement, {attributes: true,
                         attributeFilter: ['data-guide-frame']}); }"""
        )
        n0 = app.frames_tracked
        for _ in range(600):  # a window of 60 tracked frames, however long it lasts
            if app.frames_tracked - n0 >= 60:
                break
            page.wait_for_timeout(100)  # (lets Playwright run meanwhile)
        seen = page.evaluate("window.seenFrames.size")
        n = app.frames_tracked - n0
        assert n >= 60, n
        # At least every other tracked frame reaches the page: 15/s while tracking runs at 30.
        assert seen >= 0.5 * n, (seen, n)
    finally:
        page.close()


def test_off_always_shows_a_reason(demo) -> None:
    th, server, browser = demo
    app = server.app
    before = app.active_id
    far = th.call(app.add_target_label, "O1", "far away")  # the coil stays over C3
    th.call(app.set_active, far)  # adding a target does not make it the active one
    page = open_guide(browser, server, VIEWPORTS[0])
    try:
        page.wait_for_function(
            "window.guideLog.filter(e => e.state === 'off' && e.fresh).length > 10"
        )
        offs = [e for e in guide_log(page) if e["state"] == "off"]
        assert offs and all(e["reason"].strip() for e in offs)
        assert any("distance" in e["reason"] and " > " in e["reason"] for e in offs)
        assert page.locator('[data-guide="state"]').text_content() in ("off", "not-tracked")
    finally:
        page.close()
        th.call(app.delete_target, far)
        th.call(app.set_active, before)


def test_lost_coil_turns_the_guide_not_tracked_within_300_ms(demo) -> None:
    """Every camera stops delivering (cables pulled): from the first state without the
    coil, the page shows "not tracked" for a frame captured at most 300 ms later (the
    app's capture timestamps), and nothing after it as on or off."""
    th, server, browser = demo
    app, src = server.app, server.app.source
    states: list[tuple[int, float, bool, str]] = []

    async def record() -> None:
        box = app.states.subscribe()
        try:
            while True:
                st = await box.get()
                g = st.guidance
                states.append((st.index, g.time_unix, g.bodies.get("coil", False), g.state))
        finally:
            app.states.unsubscribe(box)

    task = th.call(lambda: asyncio.get_running_loop().create_task(record()))
    page = open_guide(browser, server, VIEWPORTS[1])
    try:
        page.wait_for_function("window.guideLog.some(e => e.state !== 'not-tracked')")
        mark = len(states)
        for cam in app.rig.camera_names:
            src.stall(cam)
        assert wait_until(lambda: any(not c for _, _, c, _ in states[mark:]), 30)
        lost = next(s for s in states[mark:] if not s[2])
        page.wait_for_function(
            f"window.guideLog.some(e => e.frame >= {lost[0]} && e.state === 'not-tracked')"
        )
        after = [e for e in guide_log(page) if e["frame"] >= lost[0]]
        first = next(e for e in after if e["state"] == "not-tracked")
        assert first["captureUnix"] - lost[1] <= 0.3, (first, lost)
        assert all(e["state"] == "not-tracked" for e in after), after[:5]
        page.wait_for_function(  # the reason of a fresh state (a late one says "late")
            f"window.guideLog.some(e => e.frame >= {lost[0]} && e.fresh)"
        )
        told = [e["reason"] for e in guide_log(page) if e["frame"] >= lost[0] and e["fresh"]]
        assert all("not seen" in r or "no camera" in r for r in told), told[:5]
        assert page.locator('[data-guide="distance_mm"]').text_content() == "—"
    finally:
        for cam in app.rig.camera_names:
            src.resume(cam)
        th.call(task.cancel)
        page.close()
    assert wait_until(lambda: app.state.bodies["coil"].tracked, 30)


def test_no_number_older_than_200_ms_is_shown(demo) -> None:
    """The channel goes quiet (the page's websocket stops delivering): the numbers blank
    by the time the last state is 200 ms old, and the state says why."""
    _th, server, browser = demo
    forward = {"on": True}

    def route(ws) -> None:
        up = ws.connect_to_server()
        up.on_message(lambda m: ws.send(m) if forward["on"] else None)

    page = open_guide(browser, server, VIEWPORTS[0], route)
    try:
        page.wait_for_function("window.guideLog.some(e => e.fresh && e.distance !== '—')")
        page.evaluate(  # what each painted frame shows, and how old its state is then
            """() => { window.ages = [];
                const sample = () => { const e = window.guideLog[window.guideLog.length - 1];
                  const now = performance.timeOrigin + performance.now();
                  const age = 1000 * (e.sentUnix - e.captureUnix) + (now - e.shownUnixMs);
                  window.ages.push([age, document.querySelector('[data-guide="distance_mm"]')
                                   .textContent]);
                  requestAnimationFrame(sample); };
                requestAnimationFrame(sample); }"""
        )
        page.wait_for_timeout(500)
        forward["on"] = False
        page.wait_for_function(
            "document.querySelector('[data-guide=\"reason\"]').textContent"
            ".startsWith('no update from navapp')"
        )
        page.wait_for_timeout(500)
        ages = page.evaluate("window.ages")
        assert any(a > 400 for a, _ in ages), ages[-3:]
        stale_shown = [(a, t) for a, t in ages if a > 205 and t != "—"]
        assert not stale_shown, stale_shown[:5]
        assert page.locator('[data-guide="state"]').text_content() == "not-tracked"
    finally:
        page.close()


def test_every_screen_shows_the_same_view_of_a_frame(demo) -> None:
    """The pill (here on /camera, a page without the 3D view), the viser panel and the
    channel's JSON all come from the frame's one GuidanceView."""
    import websockets

    from navapp.guidance import guidance_markdown

    th, server, browser = demo
    app = server.app
    views = {}

    async def record() -> None:
        box = app.states.subscribe()
        try:
            while True:
                st = await box.get()
                views[st.index] = st.guidance
        finally:
            app.states.unsubscribe(box)

    async def channel() -> list[dict]:
        url = f"ws://127.0.0.1:{server.port}/api/live"
        origin = f"http://127.0.0.1:{server.port}"
        async with websockets.connect(url, origin=origin) as ws:
            return [json.loads(await asyncio.wait_for(ws.recv(), 30)) for _ in range(5)]

    task = th.call(lambda: asyncio.get_running_loop().create_task(record()))
    page = browser.new_page(viewport={"width": 1024, "height": 768})
    page.set_default_timeout(TIMEOUT_MS)
    try:
        with ThreadPoolExecutor(1) as pool:  # Playwright's loop runs on this thread
            msgs = pool.submit(asyncio.run, channel()).result(60)
        assert msgs[0]["type"] == "hello" and msgs[0]["fresh_s"] == 0.2
        for m in (m for m in msgs if m["type"] == "state"):
            assert views[m["frame"]].to_json().items() <= m.items()
            assert {"pulses", "frames_tracked", "sent_unix"} <= m.keys()
        page.goto(f"http://127.0.0.1:{server.port}/camera")
        page.wait_for_function("document.getElementById('light').dataset.frame")
        pills = panels = 0
        for _ in range(300):  # until both were compared a few times (late states are skipped)
            if pills >= 3 and panels >= 3:
                break
            frame, text, stale = page.evaluate(
                "(() => { const l = document.getElementById('light');"
                " return [Number(l.dataset.frame), l.textContent,"
                " l.classList.contains('stale')]; })()"
            )
            v = views.get(frame)
            if v is not None and v.errors is not None and not stale:
                assert f"{v.errors.distance_mm:.1f} mm" in text, (text, v)
                assert text.startswith("ON TARGET" if v.state == "on" else "off target")
                pills += 1
            panel = server.scene.panels.gui_guidance.content
            shown = int(panel.rsplit("(frame ", 1)[1].split(")")[0])
            if shown in views:
                assert panel.startswith(guidance_markdown(views[shown])), panel
                panels += 1
            page.wait_for_timeout(100)
        assert pills >= 3 and panels >= 3, (pills, panels)
    finally:
        page.close()
        th.call(task.cancel)
