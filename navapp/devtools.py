"""What the project's own tests and benchmarks share to drive the live app: Debian's
headless Chromium under Playwright, and the demo app started in-process.

Why in the package and not under ``tests/``: benchmarks must not import from the tests,
and both need the same browser flags (this closed network has no browser download) and
the same way of starting the demo. Nothing in the app itself imports this module.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from navapp.server.launch import demo_app
from navapp.server.service.loop_thread import AppThread, wait_until
from navapp.server.web.server import Server

CHROMIUM = Path("/usr/lib/chromium/chromium")  # Debian's package (`.ci/run` installs it)
CHROMIUM_FLAGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]


def chromium(p: Any, extra_args: list[str] | None = None) -> Any:
    """A headless Debian Chromium under Playwright ``p`` (``sync_playwright()``)."""
    return p.chromium.launch(
        executable_path=str(CHROMIUM), args=[*CHROMIUM_FLAGS, *(extra_args or [])]
    )


def start_demo(
    image_scale: float = 1 / 4,
    loop_s: float = 1.0,
    *,
    start_timeout_s: float = 60.0,
    whole_clip: bool = False,
    handheld_body: bool = False,
    **server_kw: Any,
) -> tuple[AppThread, Server]:
    """``(thread, server)`` of the demo on a free loopback port, its loop in a thread;
    ``handheld_body``: the simulated handheld's tag in the rig (``navapp demo --device sim``).

    With ``whole_clip`` it returns once the simulated clip is rendered and the renderer
    has exited (as in a demo that has run for a minute: what benchmarks measure). The
    caller stops it with ``thread.stop()``.
    """

    async def main() -> Server:
        app = demo_app(image_scale=image_scale, loop_s=loop_s, handheld=handheld_body)
        return await Server(app, "127.0.0.1", 0, **server_kw).start()

    th = AppThread(main)
    server = th.start(timeout_s=start_timeout_s)
    if whole_clip:
        src = server.app.source
        if not src.wait_frames(src.frames_total, 600):
            th.stop()
            raise RuntimeError(f"the demo's clip was not rendered: {src.render_error}")
        wait_until(lambda: src._proc is None or src._proc.poll() is not None, 30)
    return th, server


@contextmanager
def demo_server(
    image_scale: float = 1 / 4, loop_s: float = 1.0, min_frames: int = 10, **server_kw: Any
) -> Iterator[tuple[AppThread, Server]]:
    """``start_demo`` as a context: yields once ``min_frames`` frame sets are tracked."""
    th, server = start_demo(image_scale, loop_s, **server_kw)
    try:
        assert wait_until(lambda: server.app.frames_tracked >= min_frames, 60)
        yield th, server
    finally:
        th.stop()
