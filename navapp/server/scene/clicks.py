"""Clicks on the brain: a ray from a client's camera through the clicked point proposes
the pending target where it meets the cortex; the operator confirms or cancels it in the
Targets tab. A browser click and the headless ``pick_screen`` take the same path."""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import viser

from navapp.server.scene.clients import ClientViews
from navapp.server.scene.notify import guarded, notify
from navapp.server.service.app import NavApp
from navapp.server.service.errors import AppError
from navapp.server.viser_private import client_camera


class Clicks:
    """Clicks and screen points of the clients, turned into pending targets (app loop)."""

    def __init__(self, app: NavApp, clients: ClientViews) -> None:
        self.app = app
        self.clients = clients

    def on_click(self, event: Any) -> None:
        """viser's thread: hand the click over to the app's loop."""
        self.app.call_soon(
            self.click,
            np.asarray(event.ray_origin, float),
            np.asarray(event.ray_direction, float),
            event.client,
        )

    def click(self, origin: np.ndarray, direction: np.ndarray, client: Any) -> Any:
        p = guarded(client, self.pick_ray, origin, direction)
        if p is not None:
            notify(client, "Pending target", f"near {p.near}: confirm or cancel in Targets")
        return p

    def pick_ray(self, origin: np.ndarray, direction: np.ndarray) -> Any:
        """Propose a target where a world ray meets the brain: the pending target, which
        the operator confirms or cancels (headless API; app loop)."""
        return self.app.propose_target_ray(origin, direction)

    def screen_ray(self, client_id: int, uv: tuple[float, float]) -> tuple[np.ndarray, np.ndarray]:
        """World ray through a screen point (0-1, OpenCV convention) of a client's camera."""
        view = self.clients.view(client_id)
        st = client_camera(view.client)
        if not st.image_height:
            raise AppError(f"client {client_id} has not reported its camera yet")
        t = math.tan(st.fov_rad / 2.0)
        aspect = st.image_width / st.image_height
        d_cam = np.array([(2 * uv[0] - 1) * t * aspect, (2 * uv[1] - 1) * t, 1.0])
        R = viser.transforms.SO3(np.asarray(st.wxyz)).as_matrix()
        d = R @ d_cam
        return np.asarray(st.position, float), d / np.linalg.norm(d)

    def pick_screen(self, client_id: int, uv: tuple[float, float]) -> Any:
        """Propose a target under a screen point of a client's camera (headless API)."""
        return self.pick_ray(*self.screen_ray(client_id, uv))
