"""Every use of viser's private internals, in one place, checked against one viser version.

viser has no public API for four things the app needs. Each is reached here and nowhere
else, so an upgrade is rechecked in this file alone: ``tests/test_viser_private.py`` fails
unless ``viser.__version__`` is ``VISER_CHECKED``, and exercises each access against a
real ``viser.ViserServer`` (no browser), so an upgrade that breaks one fails there.

1. ``viser_on_unix_socket``: viser binds a TCP port that any local process can reach
   (the scene and its buttons, without the front door's Host, Origin and token checks).
   ``ViserServer.__init__`` starts its server with
   ``websockets.asyncio.server.serve(handler, host, port, **kw)``, the handler defined
   in ``viser.infra._infra``; for the time of that construction the call is redirected
   to a Unix-socket server whose ``process_request`` is wrapped by the caller (the
   front door's secret check, ``web/viser_seal.py``). Public replacement: a
   ``ViserServer`` option to listen on a Unix socket, or a ``process_request`` hook.
2. ``connection_path``: the path a client's websocket was opened on, where the front
   door puts the page's viewer key (``/navapp-viewer/<key>``), so a reloaded page gets
   its view back. Read from ``ViserServer._websock_server._live_connections``.
   Public replacement: the opening request (path, headers) on ``ClientHandle``.
3. ``client_camera``: a client's camera as it last reported it, read from
   ``CameraHandle._state``, which each camera message replaces whole: one read gives
   width, height, fov and pose of the same report (the AR warp reads it on a worker
   thread), and zeros before the first report where the public properties assert.
   Public replacement: a snapshot method on ``CameraHandle``, or keeping one ourselves
   from ``camera.on_update`` callbacks.
4. ``queue_background_jpeg``: an AR background that is already JPEG (encoded on a view
   worker) queued as viser's ``BackgroundImageMessage`` on the client's connection
   (``client.scene._websock_interface``); the public ``set_background_image`` takes an
   array and encodes it again, on the app's loop. Public replacement:
   ``set_background_image`` accepting encoded bytes.
"""

from __future__ import annotations

import contextlib
import io
import threading
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import viser
import websockets.asyncio.server as ws_server
from viser import _messages

VISER_CHECKED = "1.1.1"  # the viser version this module was checked against
VISER_HANDLER_MODULE = "viser.infra._infra"  # where viser's websocket handler is defined

# (connection, request) -> None to go on, or a response to send instead
ProcessRequest = Callable[[Any, Any], Any]
_construct_lock = threading.Lock()


def viser_on_unix_socket(
    path: str, wrap: Callable[[ProcessRequest | None], ProcessRequest]
) -> viser.ViserServer:
    """A ``viser.ViserServer`` listening on the Unix socket ``path`` only, every request
    passing ``wrap(viser's own process_request)`` first."""
    original = ws_server.serve

    def serve(handler: Any, host: Any = None, port: Any = None, **kw: Any) -> Any:
        if getattr(handler, "__module__", "") != VISER_HANDLER_MODULE:
            return original(handler, host, port, **kw)  # someone else's server
        kw["process_request"] = wrap(kw.get("process_request"))
        return original(handler, unix=True, path=path, **kw)  # what unix_serve does

    # viser prints a panel with its (here meaningless) address: never shown.
    with _construct_lock, contextlib.redirect_stdout(io.StringIO()):
        ws_server.serve = serve  # type: ignore[assignment]
        try:
            server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
        finally:
            ws_server.serve = original  # type: ignore[assignment]
    if not Path(path).exists():
        server.stop()
        raise RuntimeError(f"viser {viser.__version__} did not listen on {path}")
    return server


def connection_path(server: viser.ViserServer, client_id: int) -> str:
    """The path (with its query) of the client's websocket request; "" if unknown."""
    conns = getattr(server._websock_server, "_live_connections", {})
    conn = conns.get(client_id)
    return getattr(getattr(conn, "request", None), "path", "") or ""


@dataclass(frozen=True)
class ClientCamera:
    """A client's camera as its last report gave it; zeros before the first report."""

    wxyz: np.ndarray  # (4,) R_world_cam, OpenCV axes (x right, y down, z forward)
    position: np.ndarray  # (3,) the eye in the world frame, m
    fov_rad: float  # vertical field of view
    image_width: int  # the client's canvas, px
    image_height: int


def client_camera(client: viser.ClientHandle) -> ClientCamera:
    """The client's last camera report, all fields from the same one (any thread)."""
    st = client.camera._state
    return ClientCamera(
        np.array(st.wxyz, float),
        np.array(st.position, float),
        float(st.fov),
        int(st.image_width),
        int(st.image_height),
    )


def queue_background_jpeg(client: viser.ClientHandle, jpeg: bytes) -> None:
    """Queue ``jpeg`` as the client's background image, as sent (no re-encoding)."""
    client.scene._websock_interface.queue_message(
        _messages.BackgroundImageMessage("jpeg", jpeg, None)
    )
