"""viser's private internals that the app uses (``navapp/server/viser_private.py``): the
version they were checked against, and each one exercised against a real
``viser.ViserServer`` on a Unix socket, with a raw websocket client for a browser."""

from __future__ import annotations

import asyncio
import http
import time
from collections.abc import Iterator
from pathlib import Path

import aiohttp
import msgspec
import numpy as np
import pytest
import simplejpeg
import viser
import websockets
import zstandard
from websockets.asyncio.client import unix_connect
from websockets.datastructures import Headers
from websockets.http11 import Response

from navapp.server.viser_private import (
    VISER_CHECKED,
    client_camera,
    connection_path,
    queue_background_jpeg,
    viser_on_unix_socket,
)

SUBPROTOCOL = f"viser-v{viser.__version__}"
PASS = "X-Test-Pass"


def test_viser_is_the_version_checked() -> None:
    assert viser.__version__ == VISER_CHECKED, (
        f"viser {viser.__version__}: recheck navapp/server/viser_private.py against its "
        "source, then update the pin"
    )


class Seen:
    """The requests the wrapped ``process_request`` saw, and whether viser's own was kept."""

    def __init__(self) -> None:
        self.paths: list[str] = []
        self.inner: list[object] = []

    def wrap(self, inner):  # the shape viser_on_unix_socket hands its caller
        self.inner.append(inner)

        def check(connection, request):
            self.paths.append(request.path)
            if request.headers.get(PASS) != "yes":
                return Response(http.HTTPStatus.FORBIDDEN, "Forbidden", Headers(), b"no\n")
            return None if inner is None else inner(connection, request)

        return check


@pytest.fixture(scope="module")
def scene(tmp_path_factory) -> Iterator[tuple[viser.ViserServer, str, Seen]]:
    path = str(tmp_path_factory.mktemp("viser") / "viser.sock")
    seen = Seen()
    server = viser_on_unix_socket(path, seen.wrap)
    yield server, path, seen
    server.stop()


def _viser_messages(frame: bytes) -> list[dict]:
    """The messages of one frame viser sends (zstd-compressed msgpack after two lengths)."""
    n_inner = int.from_bytes(frame[:8], "little")
    n_packed = int.from_bytes(frame[8:16], "little")
    inner = zstandard.ZstdDecompressor().decompress(frame[16 : 16 + n_packed], n_inner)
    return list(msgspec.msgpack.decode(inner)["messages"])


async def _camera_report(ws, size=(640, 480), fov=0.9) -> dict:
    msg = {
        "type": "ViewerCameraMessage",
        "wxyz": [1.0, 0.0, 0.0, 0.0],
        "position": [0.1, -0.2, 0.5],
        "fov": fov,
        "near": 0.01,
        "far": 100.0,
        "image_width": size[0],
        "image_height": size[1],
        "look_at": [0.1, -0.2, 0.9],
        "up_direction": [0.0, -1.0, 0.0],
    }
    await ws.send(msgspec.msgpack.encode(msg))
    return msg


def _client(server: viser.ViserServer, known: set[int], timeout_s: float = 10.0):
    """The viser client that connected after ``known`` (it counts once it reports a camera)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        new = {k: c for k, c in server.get_clients().items() if k not in known}
        if new:
            return next(iter(new.values()))
        time.sleep(0.02)
    raise AssertionError("the websocket never became a viser client")


def test_viser_listens_on_the_unix_socket_through_the_wrapped_check(scene) -> None:
    _server, path, seen = scene
    assert Path(path).is_socket()
    assert seen.inner and seen.inner[0] is not None  # viser's own page server is kept

    async def main() -> None:
        async with aiohttp.ClientSession(connector=aiohttp.UnixConnector(path=path)) as s:
            async with s.get("http://viser/index.html") as r:
                assert r.status == 403
            async with s.get("http://viser/index.html", headers={PASS: "yes"}) as r:
                assert r.status == 200 and b"<html" in (await r.read()).lower()
        with pytest.raises(websockets.InvalidStatus) as refused:
            async with unix_connect(path, "ws://viser/", subprotocols=[SUBPROTOCOL]):
                pass
        assert refused.value.response.status_code == 403
        headers = {PASS: "yes"}
        async with unix_connect(
            path, "ws://viser/", subprotocols=[SUBPROTOCOL], additional_headers=headers
        ) as ws:
            assert ws.subprotocol == SUBPROTOCOL

    asyncio.run(main())
    assert seen.paths[-4:] == ["/index.html", "/index.html", "/", "/"]


def test_a_client_reports_its_path_camera_and_takes_a_jpeg_background(scene) -> None:
    server, path, _seen = scene
    jpeg = simplejpeg.encode_jpeg(np.full((8, 16, 3), 200, np.uint8), 90, "RGB")
    got: dict = {}

    async def main() -> None:
        known = set(server.get_clients())
        async with unix_connect(
            path,
            "ws://viser/navapp-viewer/tab-1?x=1",
            subprotocols=[SUBPROTOCOL],
            additional_headers={PASS: "yes"},
            max_size=None,
        ) as ws:
            sent = await _camera_report(ws)
            client = await asyncio.to_thread(_client, server, known)
            got["path"] = connection_path(server, client.client_id)
            got["camera"] = client_camera(client)
            got["sent"] = sent
            with client.atomic():
                queue_background_jpeg(client, jpeg)
            client.flush()
            deadline = time.monotonic() + 10
            while time.monotonic() < deadline and "background" not in got:
                frame = await asyncio.wait_for(ws.recv(), 10)
                for m in _viser_messages(frame):
                    if m.get("type") == "BackgroundImageMessage" and m.get("rgb_data"):
                        got["background"] = m  # viser's scene reset queued one without

    asyncio.run(main())
    assert got["path"] == "/navapp-viewer/tab-1?x=1"
    cam, sent = got["camera"], got["sent"]
    assert (cam.image_width, cam.image_height) == (sent["image_width"], sent["image_height"])
    assert cam.fov_rad == pytest.approx(sent["fov"])
    assert np.allclose(cam.wxyz, sent["wxyz"]) and np.allclose(cam.position, sent["position"])
    bg = got.get("background")
    assert bg is not None, "no background image reached the client"
    assert bg["format"] == "jpeg" and bytes(bg["rgb_data"]) == jpeg and bg["depth_data"] is None
