"""Camera views of the head for one client: front, left, right, top, a default, and down
the coil, each at the distance that frames the head (headless API too)."""

from __future__ import annotations

import contextlib
from typing import Any

import numpy as np

from navapp.pipeline import NavState
from navapp.server.scene.clients import VIEW_3D, ClientViews
from navapp.server.scene.framing import framing_distance_m
from navapp.server.scene.notify import guarded
from navapp.server.service.app import NavApp
from navapp.server.service.errors import AppError

# Camera views of the head: (direction from the head centre to the eye, screen up), both in
# the MRI frame (RAS: +x right, +y anterior, +z superior), so they follow the head.
HEAD_VIEWS: dict[str, tuple[tuple[float, float, float], tuple[float, float, float]]] = {
    "default": ((-0.35, 0.75, 0.55), (0.0, 0.0, 1.0)),  # front-left, above: C3 and F3 in view
    "front": ((0.0, 1.0, 0.0), (0.0, 0.0, 1.0)),
    "left": ((-1.0, 0.0, 0.0), (0.0, 0.0, 1.0)),
    "right": ((1.0, 0.0, 0.0), (0.0, 0.0, 1.0)),
    "top": ((0.0, 0.0, 1.0), (0.0, 1.0, 0.0)),
}
CAMERA_VIEWS = (*HEAD_VIEWS, "coil")


class CameraViews:
    """Points clients' 3D cameras at the head (centre and radius in the MRI frame, m)."""

    def __init__(
        self, app: NavApp, clients: ClientViews, head_centre_mri: np.ndarray, head_radius_m: float
    ) -> None:
        self.app = app
        self.clients = clients
        self.head_centre_mri = head_centre_mri
        self.head_radius_m = head_radius_m

    def button(self, name: str, client: Any) -> None:
        """A 3D view button (app loop)."""
        guarded(client, self.set_camera_view, client.client_id, name)

    def set_camera_view(self, client_id: int, name: str) -> None:
        """Point one client's 3D camera at the head from ``name`` (``CAMERA_VIEWS``), at a
        distance that frames it; ``coil``: from behind the coil along its axis (headless
        API too). An AR client goes back to the 3D view."""
        view = self.clients.view(client_id)
        if name not in CAMERA_VIEWS:
            raise AppError(f"view: unknown view {name!r:.40} (choose {', '.join(CAMERA_VIEWS)})")
        st = self.app.state
        if st is None or st.T_world_head is None:
            raise AppError("the head is not tracked: no view of it to set")
        cam = view.client.camera
        aspect = cam.image_width / cam.image_height if cam.image_height else 1.0
        dist = framing_distance_m(self.head_radius_m, cam.fov, aspect)
        if name == "coil":
            if st.T_world_coil is None:
                raise AppError("the coil is not tracked: no view down it")
            T = st.T_world_coil
            eye, look, up = T[:3, 3] - dist * T[:3, 2], T[:3, 3] + 0.03 * T[:3, 2], -T[:3, 0]
        else:
            eye, look, up = self._head_view(st, name, dist)
        self.clients.set_view(client_id, VIEW_3D)
        with view.client.atomic():
            cam.position = eye
            cam.look_at = look
            cam.up_direction = up
        view.client.flush()
        view.sent["camera_view"] = name

    def _head_view(self, st: NavState, name: str, dist: float) -> tuple[np.ndarray, ...]:
        """Eye, look-at point and up of a head view (world frame)."""
        T = st.T_world_head @ st.T_head_mri
        R = T[:3, :3] / np.linalg.norm(T[:3, :3], axis=0)  # the registration may scale
        centre = T[:3, :3] @ self.head_centre_mri + T[:3, 3]
        towards, up = (np.asarray(v, float) for v in HEAD_VIEWS[name])
        towards = R @ (towards / np.linalg.norm(towards))
        scale = float(np.max(np.linalg.norm(T[:3, :3], axis=0)))
        return centre + scale * dist * towards, centre, R @ up

    def frame_new_client(self, client_id: int) -> None:
        """A new 3D client starts on the default view of the head, if it is tracked."""
        view = self.clients.views.get(client_id)
        if view is None or view.mode != VIEW_3D:
            return
        with contextlib.suppress(AppError):
            self.set_camera_view(client_id, "default")
