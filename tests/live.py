"""The demo app running in-process (its own loop in a thread), for tests that talk to it."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

from navapp.server.launch import demo_app
from navapp.server.service.loop_thread import AppThread, wait_until
from navapp.server.web.server import Server


@contextmanager
def demo_server(
    image_scale: float = 1 / 4, loop_s: float = 1.0, min_frames: int = 10, **server_kw: Any
) -> Iterator[tuple[AppThread, Server]]:
    """``(thread, server)`` of a demo on a free loopback port, once it has tracked
    ``min_frames`` frame sets; stopped on exit."""

    async def main() -> Server:
        app = demo_app(image_scale=image_scale, loop_s=loop_s)
        return await Server(app, "127.0.0.1", 0, **server_kw).start()

    th = AppThread(main)
    server = th.start(timeout_s=60)
    try:
        assert wait_until(lambda: server.app.frames_tracked >= min_frames, 60)
        yield th, server
    finally:
        th.stop()
