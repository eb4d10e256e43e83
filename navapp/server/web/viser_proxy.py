"""viser through the front door: its page files and its websocket under ``/viser/``,
forwarded to its private Unix socket with the scene secret (``viser_seal.py``), after the
guard has checked the Host, the Origin and the token."""

from __future__ import annotations

import asyncio
import secrets
from typing import Any

import aiohttp
from aiohttp import web

from navapp.server.scene.clients import VIEWER_KEY_RE, VIEWER_PATH
from navapp.server.service.errors import NotFoundError
from navapp.server.web.request import HTTP_KEY, json_error

SCENE_URL = "http://viser"  # the host is a placeholder: the connector's Unix socket decides


async def viser_page(request: web.Request) -> web.StreamResponse:
    """viser's page under ``/viser/v/<key>/``: the key in the page's own URL survives a
    reload, and the websocket carries it, so the scene restores that page's view."""
    tail = request.match_info.get("tail", "")
    key = None
    if tail.startswith("v/"):
        key, _, tail = tail[2:].partition("/")
        if not VIEWER_KEY_RE.match(key):
            raise NotFoundError("viewer key: 1-40 letters, digits, '-' or '_'")
    if request.headers.get("Upgrade", "").lower() == "websocket":
        return await viser_ws(request, key)
    if key is None and tail in ("", "index.html"):
        q = f"?{request.query_string}" if request.query_string else ""
        raise web.HTTPFound(f"/viser/v/{secrets.token_urlsafe(9)}/{q}")
    tail = tail or "index.html"
    if ".." in tail.split("/"):
        raise NotFoundError("no such file")
    session: aiohttp.ClientSession = request.app[HTTP_KEY]
    async with session.get(f"{SCENE_URL}/{tail}") as r:
        body = await r.read()
        if r.status != 200:
            return json_error(r.status, f"viser: {tail} not found")
        return web.Response(body=body, content_type=r.content_type)


async def viser_ws(request: web.Request, key: str | None = None) -> web.StreamResponse:
    """Pipe a browser's websocket to viser's; each direction awaits its own writes, so a
    browser that stops reading stalls only its own pipe (viser coalesces meanwhile). The
    guard has checked the Host, the Origin and the token already."""
    offered = [p.strip() for p in request.headers.get("Sec-WebSocket-Protocol", "").split(",")]
    protos = tuple(p for p in offered if p)
    ws = web.WebSocketResponse(protocols=protos, max_msg_size=0, compress=False, heartbeat=None)
    await ws.prepare(request)
    session: aiohttp.ClientSession = request.app[HTTP_KEY]
    path = f"{VIEWER_PATH}{key}" if key else "/"
    try:
        upstream = await session.ws_connect(
            f"{SCENE_URL}{path}",
            protocols=(ws.ws_protocol,) if ws.ws_protocol else (),
            max_msg_size=0,
            compress=0,
            autoping=True,
        )
    except aiohttp.ClientError as e:
        await ws.close(code=1011, message=f"viser unavailable: {e}".encode()[:120])
        return ws

    async def pump(src: Any, dst: Any) -> None:
        async for msg in src:
            if msg.type == aiohttp.WSMsgType.BINARY:
                await dst.send_bytes(msg.data)
            elif msg.type == aiohttp.WSMsgType.TEXT:
                await dst.send_str(msg.data)
            else:
                break

    tasks = [asyncio.create_task(pump(ws, upstream)), asyncio.create_task(pump(upstream, ws))]
    try:
        await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
    finally:
        for t in tasks:
            t.cancel()
        await upstream.close()
        await ws.close()
    return ws


async def redirect_viser(request: web.Request) -> web.StreamResponse:
    """The viser client opens its websocket on the page's path without the slash."""
    if request.headers.get("Upgrade", "").lower() == "websocket":
        return await viser_ws(request)
    raise web.HTTPFound("/viser/")
