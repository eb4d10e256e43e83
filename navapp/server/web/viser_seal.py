"""viser behind the front door only: its server on a private Unix socket, with a secret.

viser binds a TCP port and serves the scene (and takes GUI events) from any websocket, any
origin, with no token. Any process on the machine could then read the patient's scene or
press buttons without passing the front door's Host, Origin and token checks. Sealed here:

- viser listens on a Unix socket in a fresh ``0700`` folder, not on TCP: no port to find;
- every request on that socket (page files and the websocket) must carry a per-launch
  secret header that only the front door knows (the folder's mode already keeps other
  users out; the secret keeps out anything that guesses the path under the same user).

How viser is made to listen there relies on its internals: ``viser_on_unix_socket`` in
``navapp/server/viser_private.py`` (pinned to the viser version by its test).
"""

from __future__ import annotations

import contextlib
import hmac
import http
import io
import secrets
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

from websockets.datastructures import Headers
from websockets.http11 import Response

from navapp.server.viser_private import viser_on_unix_socket

SECRET_HEADER = "X-Navapp-Scene-Secret"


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
        self.server = viser_on_unix_socket(
            self.socket_path, lambda inner: _secret_checker(self.secret, inner)
        )

    @property
    def headers(self) -> dict[str, str]:
        """What the front door adds to every request it forwards to viser."""
        return {SECRET_HEADER: self.secret}

    def stop(self) -> None:
        with contextlib.redirect_stdout(io.StringIO()):
            self.server.stop()
        shutil.rmtree(self.folder, ignore_errors=True)
