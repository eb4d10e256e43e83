"""The front door in a real browser: the token leaves the address bar, and a page of
another site open in the same browser cannot steer the app (Playwright + Debian Chromium)."""

from __future__ import annotations

import http.server
import threading

import pytest

from navapp.devtools import CHROMIUM, chromium
from navapp.server.launch import demo_app
from navapp.server.service.loop_thread import AppThread, wait_until
from navapp.server.web.server import Server

pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(not CHROMIUM.exists(), reason="chromium is not installed"),
]
TOKEN = "tok-browser-1"

# A page of another site: it fires the requests a cross-site attacker can send without
# CORS (a "simple" text/plain POST, a form post) at the app, and reads what it can.
EVIL_PAGE = """<!doctype html><body><script>
const base = "http://127.0.0.1:%(port)d";
window.results = {};
fetch(base + "/api/targets", {method: "POST", mode: "no-cors", credentials: "include",
  headers: {"Content-Type": "text/plain"}, body: JSON.stringify({label: "C4"})})
  .then(() => window.results.post = "sent").catch(e => window.results.post = String(e));
fetch(base + "/api/session/pulses.csv", {credentials: "include"})
  .then(r => r.text()).then(t => window.results.read = t)
  .catch(e => window.results.read = "blocked");
</script></body>"""


def start(token: str | None) -> tuple[AppThread, Server]:
    async def main() -> Server:
        app = demo_app(image_scale=0.25, loop_s=1.0)
        return await Server(app, "127.0.0.1", 0, token=token).start()

    th = AppThread(main)
    server = th.start(timeout_s=60)
    assert wait_until(lambda: server.app.frames_tracked > 3, 60)
    return th, server


def evil_site(port: int) -> tuple[http.server.HTTPServer, int]:
    page = (EVIL_PAGE % {"port": port}).encode()

    class Handler(http.server.BaseHTTPRequestHandler):
        def do_GET(self) -> None:
            self.send_response(200)
            self.send_header("Content-Type", "text/html")
            self.end_headers()
            self.wfile.write(page)

        def log_message(self, *args) -> None:
            pass

    httpd = http.server.HTTPServer(("127.0.0.1", 0), Handler)
    threading.Thread(target=httpd.serve_forever, daemon=True).start()
    return httpd, httpd.server_address[1]


def test_token_leaves_the_address_bar() -> None:
    from playwright.sync_api import sync_playwright

    th, server = start(TOKEN)
    try:
        with sync_playwright() as p:
            browser = chromium(p)
            page = browser.new_page()
            page.set_default_timeout(90_000)  # software WebGL on a loaded 2-core machine
            page.goto(f"http://127.0.0.1:{server.port}/side?token={TOKEN}")
            assert page.url == f"http://127.0.0.1:{server.port}/side"
            status = page.evaluate("fetch('/api/status').then(r => r.status)")
            assert status == 200  # the cookie carries the token now
            page.reload()
            assert page.url == f"http://127.0.0.1:{server.port}/side"
            assert page.evaluate("fetch('/api/targets').then(r => r.status)") == 200
            browser.close()
    finally:
        th.stop()


def test_a_page_of_another_site_cannot_steer_the_app_on_loopback() -> None:
    """Loopback needs no token, so only the Origin check stands between a page of another
    site in the operator's browser and the guidance."""
    from playwright.sync_api import sync_playwright

    th, server = start(None)
    before = th.call(lambda: len(server.app.targets))
    httpd, evil_port = evil_site(server.port)
    try:
        with sync_playwright() as p:
            browser = chromium(p)
            own = browser.new_page()
            own.set_default_timeout(90_000)
            own.goto(f"http://127.0.0.1:{server.port}/")
            assert own.evaluate("fetch('/api/status').then(r => r.status)") == 200
            evil = browser.new_page()
            evil.set_default_timeout(90_000)
            evil.goto(f"http://localhost:{evil_port}/")
            evil.wait_for_function("window.results.post && window.results.read", timeout=60_000)
            results = evil.evaluate("window.results")
            browser.close()
        assert results["read"] == "blocked"  # no CORS: the other site reads nothing
        assert th.call(lambda: len(server.app.targets)) == before
        refusals = [r["why"] for r in server.policy.recent]
        assert f"POST /api/targets: from another origin (http://localhost:{evil_port}) refused" in (
            refusals
        )
        assert "internal error" not in " ".join(server.app.errors)
    finally:
        httpd.shutdown()
        th.stop()
