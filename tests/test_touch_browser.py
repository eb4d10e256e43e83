"""Every control of the 3D view's panel is a touch target of at least 44 px (WCAG 2.5.5),
on a tablet viewport in real Chromium (Playwright)."""

from __future__ import annotations

import pytest

from navapp.devtools import CHROMIUM, chromium, demo_server
from navapp.server.service.loop_thread import wait_until

pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(not CHROMIUM.exists(), reason="chromium is not installed"),
]
CONTROLS = "button, input, select, [role=tab]"
SIZES = f"""Array.from(document.querySelectorAll('{CONTROLS}')).filter(e => e.offsetParent)
  .map(e => {{const r = e.getBoundingClientRect();
             return [e.innerText || e.value || e.className.slice(0, 40), r.width, r.height]}})"""


@pytest.mark.parametrize("viewport", [(1024, 768), (768, 1024)])
def test_panel_controls_are_touch_sized(viewport) -> None:
    from playwright.sync_api import sync_playwright

    with demo_server(image_scale=0.25) as (_, server), sync_playwright() as p:
        browser = chromium(p)
        page = browser.new_page(viewport={"width": viewport[0], "height": viewport[1]})
        page.set_default_timeout(120_000)
        page.goto(f"http://127.0.0.1:{server.port}/viser/")
        page.wait_for_selector("text=Log pulse")
        assert wait_until(lambda: len(page.evaluate(SIZES)) >= 8, 60, 0.5)
        small = [s for s in page.evaluate(SIZES) if min(s[1], s[2]) < 44]
        browser.close()
    assert not small, small
