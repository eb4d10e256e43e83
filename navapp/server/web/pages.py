"""The pages (static files), the status, the live channel's door and the QR code."""

from __future__ import annotations

import asyncio
import io
from pathlib import Path
from typing import Any

import segno
from aiohttp import web

from navapp.server.service.errors import AppError, NotFoundError
from navapp.server.web.live_channel import live_socket
from navapp.server.web.request import APP_KEY, POLICY_KEY, SCENE_KEY, URL_KEY

STATIC_DIR = Path(__file__).resolve().parents[3] / "static"


def page(name: str) -> Any:
    """A handler answering with the static page ``name``."""

    async def handler(request: web.Request) -> web.StreamResponse:
        return web.FileResponse(STATIC_DIR / name)

    return handler


async def status(request: web.Request) -> web.Response:
    app = request.app[APP_KEY]
    scene = request.app[SCENE_KEY]
    out = app.status_json()
    out["front_door"] = request.app[POLICY_KEY].to_json()
    out["viewers"] = {
        str(k): {"view": v.mode, "last_ar_frame": v.sent.get("ar", {}).get("frame")}
        for k, v in scene.views.items()
    }
    return web.json_response(out)


async def live(request: web.Request) -> web.StreamResponse:
    """The push channel of every frame's guidance and the app's events (docs/live.md)."""
    if not web.WebSocketResponse().can_prepare(request).ok:
        raise AppError("/api/live: a websocket only (docs/live.md); open it with new WebSocket()")
    return await live_socket(request, request.app[APP_KEY])


async def qr_code(request: web.Request) -> web.Response:
    """The front door's link (with its token) as a QR code for a tablet to scan."""
    url = request.app[URL_KEY]()
    if not url:
        raise NotFoundError("the server's address is not known yet")

    def png() -> bytes:
        buf = io.BytesIO()
        segno.make(url, error="m").save(buf, kind="png", scale=6, border=3)
        return buf.getvalue()

    app = request.app[APP_KEY]
    data = await asyncio.get_running_loop().run_in_executor(app.request_pool, png)
    return web.Response(body=data, content_type="image/png")
