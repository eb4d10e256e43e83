"""viser behind the front door only: its server on a private Unix socket, with a secret.

viser binds a TCP port and serves the scene (and takes GUI events) from any websocket, any
origin, with no token. Any process on the machine could then read the patient's scene or
press buttons without passing the front door's Host, Origin and token checks. Sealed here:

- viser listens on a Unix socket in a fresh ``0700`` folder, not on TCP: no port to find;
- every request on that socket (page files and the websocket) must carry a per-launch
  secret header that only the front door knows (the folder's mode already keeps other
  users out; the secret keeps out anything that guesses the path under the same user).

How: viser starts its server with ``websockets.asyncio.server.serve(handler, host, port,
**kw)`` inside ``ViserServer.__init__``; for the time of that construction the call is
redirected to a Unix-socket server with a ``process_request`` that checks the secret first. It
relies on viser's internals (pinned by ``tests/test_viser_seal.py`` to the viser version).
"""

from __future__ import annotations

import contextlib
import hmac
import http
import io
import secrets
import shutil
import tempfile
import threading
from collections.abc import Callable
from pathlib import Path
from typing import Any

import viser
import websockets.asyncio.server as ws_server
from websockets.datastructures import Headers
from websockets.http11 import Response

SECRET_HEADER = "X-Navapp-Scene-Secret"
_construct_lock = threading.Lock()


def _secret_checker(secret: str, inner: Callable | None) -> Callable:
    """A ``process_request`` that refuses requests without the secret, then runs viser's."""

    def check(connection: Any, request: Any) -> Any:
        given = request.headers.get(SECRET_HEADER, "")
        if not hmac.compare_digest(given.encode(), secret.encode()):
            return Response(http.HTTPStatus.FORBIDDEN, "Forbidden", Headers(), b"forbidden\n")
        return None if inner is None else inner(connection, request)

    return check


class SealedViser:
    """A ``viser.ViserServer`` reachable only through ``socket_path`` with ``secret``."""

    def __init__(self) -> None:
        self.folder = Path(tempfile.mkdtemp(prefix="navapp-scene-"))  # mode 0700
        self.socket_path = str(self.folder / "viser.sock")
        self.secret = secrets.token_urlsafe(24)
        self.server = self._construct()

    @property
    def headers(self) -> dict[str, str]:
        """What the front door adds to every request it forwards to viser."""
        return {SECRET_HEADER: self.secret}

    def _construct(self) -> viser.ViserServer:
        original = ws_server.serve
        path, secret = self.socket_path, self.secret

        def serve(handler: Any, host: Any = None, port: Any = None, **kw: Any) -> Any:
            if getattr(handler, "__module__", "") != "viser.infra._infra":
                return original(handler, host, port, **kw)  # someone else's server
            kw["process_request"] = _secret_checker(secret, kw.get("process_request"))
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

    def stop(self) -> None:
        with contextlib.redirect_stdout(io.StringIO()):
            self.server.stop()
        shutil.rmtree(self.folder, ignore_errors=True)
