"""Per-client views: what each browser shows ("3D" or "AR <camera>"), what was last sent
to it, and the view a reloaded page gets back.

A browser page's viewer key travels in its URL (``/viser/v/<key>/``); the front door
opens viser's websocket on ``VIEWER_PATH`` + key, so a reconnect (a new viser client)
is recognised and restored to the view that page had.
"""

from __future__ import annotations

import re
from collections import OrderedDict, deque
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import viser

from navapp.server.service.app import NavApp
from navapp.server.service.errors import AppError, NotFoundError
from navapp.server.viser_private import connection_path

VIEW_3D = "3D"
AR_HISTORY = 64
VIEWER_PATH = "/navapp-viewer/"
VIEWER_KEY_RE = re.compile(r"^[A-Za-z0-9_-]{1,40}$")
MAX_SAVED_VIEWS = 256


@dataclass
class ClientView:
    """What one browser shows and what was last sent to it (read back by tests)."""

    client: Any
    mode: str = VIEW_3D  # "3D" or "AR <camera>"
    key: str | None = None  # the browser page's viewer key, if it sent one
    sent: dict[str, Any] = field(default_factory=dict)
    ar_history: deque[dict] = field(default_factory=lambda: deque(maxlen=AR_HISTORY))
    background: np.ndarray | None = None  # the last warped frame sent (RGB)
    dropdown: Any = None

    @property
    def ar_camera(self) -> str | None:
        return self.mode[3:] if self.mode.startswith("AR ") else None


class ClientViews:
    """The connected clients' views; ``on_3d_client(client_id)`` frames a new 3D one."""

    def __init__(
        self, server: viser.ViserServer, app: NavApp, on_3d_client: Callable[[int], None]
    ) -> None:
        self.server = server
        self.app = app
        self._on_3d_client = on_3d_client
        self.views: dict[int, ClientView] = {}
        # Last view per viewer key: a reload or reconnect is a new client with the same key.
        self.saved_views: OrderedDict[str, str] = OrderedDict()

    def view(self, client_id: int) -> ClientView:
        view = self.views.get(client_id)
        if view is None:
            raise NotFoundError(f"no client {client_id}")
        return view

    def view_options(self) -> tuple[str, ...]:
        return (VIEW_3D, *(f"AR {c}" for c in self.app.rig.camera_names))

    def viewer_key(self, client_id: int) -> str | None:
        """The viewer key in the path viser's websocket was opened on (``web/viser_proxy.py``)."""
        path = connection_path(self.server, client_id)
        if not path.startswith(VIEWER_PATH):
            return None
        key = path[len(VIEWER_PATH) :].partition("?")[0]
        return key if VIEWER_KEY_RE.match(key) else None

    def on_connect(self, client: Any) -> None:
        """viser's thread: the client's View menu, then its view restored (app loop)."""
        key = self.viewer_key(client.client_id)
        mode = self.saved_views.get(key, VIEW_3D) if key else VIEW_3D
        if mode not in self.view_options():
            mode = VIEW_3D
        view = ClientView(client, key=key)
        view.dropdown = client.gui.add_dropdown(
            "View", options=self.view_options(), initial_value=mode
        )
        view.dropdown.on_update(
            lambda e: self.app.call_soon(self._set_view_safe, client.client_id, e.target.value)
        )
        self.app.call_soon(self.views.__setitem__, client.client_id, view)
        if mode != VIEW_3D:  # restore the view this page had before its reload
            self.app.call_soon(self._set_view_safe, client.client_id, mode)
        else:
            self.app.call_soon(self._on_3d_client, client.client_id)

    def on_disconnect(self, client: Any) -> None:
        self.app.call_soon(self.views.pop, client.client_id, None)

    def _set_view_safe(self, client_id: int, mode: str) -> None:
        try:
            self.set_view(client_id, mode)
        except AppError as e:
            self.app.errors.append(str(e))

    def set_view(self, client_id: int, mode: str) -> None:
        """Switch one client between "3D" and "AR <camera>" (headless API too)."""
        view = self.view(client_id)
        if mode not in self.view_options():
            raise AppError(f"unknown view {mode!r} (choose {', '.join(self.view_options())})")
        if view.key is not None:
            self.saved_views[view.key] = mode
            self.saved_views.move_to_end(view.key)
            while len(self.saved_views) > MAX_SAVED_VIEWS:
                self.saved_views.popitem(last=False)
        if mode == view.mode:
            return
        view.mode = mode
        if view.dropdown is not None and view.dropdown.value != mode:
            view.dropdown.value = mode
        if mode == VIEW_3D:
            view.client.scene.set_background_image(None)
            view.background = None
            view.sent.pop("ar", None)
