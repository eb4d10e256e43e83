"""The viser scene: one viser server showing the tracked bodies and the anatomy, the GUI
panels, each client's own view (3D, AR through a rig camera, camera views of the head)
and clicks on the brain; each tracked state mirrored into it.

viser runs its own loop in a thread and is reached through the front door only
(``web/viser_seal.py``). Its callbacks never touch app state: they hand the event to the
app's loop with ``app.call_soon``. Updates are written on the app's loop (a locked
buffer, ~60 us each).

The parts, each its own module: ``bodies`` (nodes and their per-state update),
``panels`` (with ``targets_panel`` and ``calibration_panel``), ``clients`` (per-client
views), ``camera_views``, ``ar_views`` and ``clicks``. The headless API here
(``pick_ray``, ``pick_screen``, ``set_view``, ``set_camera_view``, ``nodes``,
``client_views``) is what tests drive without a browser; a browser click goes through the
very same path.
"""

from __future__ import annotations

import asyncio
from typing import Any

import numpy as np
import viser

from navapp.clock import now_s
from navapp.pipeline import NavState
from navapp.server.scene.ar_views import ARViews
from navapp.server.scene.bodies import BodyNodes
from navapp.server.scene.camera_views import CameraViews
from navapp.server.scene.clicks import Clicks
from navapp.server.scene.clients import ClientView, ClientViews
from navapp.server.scene.motor_map import MotorMapNodes
from navapp.server.scene.panels import Panels
from navapp.server.service.app import NavApp


class SceneView:
    """Puts the scene's parts on ``server`` and mirrors every ``NavState`` into them."""

    def __init__(self, app: NavApp, server: viser.ViserServer, jpeg_quality: int = 75) -> None:
        self.app = app
        self.server = server
        self._task: asyncio.Task | None = None
        self.updates = 0
        self.bodies = BodyNodes(server, app)
        self.clients = ClientViews(server, app, self._frame_new_client)
        self.cameras = CameraViews(
            app, self.clients, self.bodies.head_centre_mri, self.bodies.head_radius_m
        )
        self.ar = ARViews(app, self.clients, self.bodies, jpeg_quality)
        self.clicks = Clicks(app, self.clients)
        self.panels = Panels(server.gui, app, self.cameras.button)
        self.motor = MotorMapNodes(server, app)
        self.refresh_motor_map()  # a restarted session's pulses
        self.bodies.rebuild_targets()  # those a restarted session or the demo holds already
        self.bodies.rebuild_pending()
        server.on_client_connect(self.clients.on_connect)
        server.on_client_disconnect(self.clients.on_disconnect)
        server.scene.on_click()(self.clicks.on_click)
        app.listeners.append(self._on_app_change)

    @property
    def views(self) -> dict[int, ClientView]:
        """The connected clients' views by client id (app loop)."""
        return self.clients.views

    def _frame_new_client(self, client_id: int) -> None:
        self.cameras.frame_new_client(client_id)

    def refresh_motor_map(self) -> None:
        """The map's nodes, colour bar and text from the pulses so far (app loop)."""
        view = self.app.motor_map()
        self.motor.rebuild(view)
        self.panels.motor.refresh(view, self.motor.top_uv)

    def _on_app_change(self, what: str) -> None:
        if what in ("pulse", "mep", "intensity", "registration"):
            self.refresh_motor_map()
        if what == "targets":
            self.panels.targets.refresh_targets()
            self.bodies.rebuild_targets()
        elif what == "pending":
            self.panels.targets.refresh_pending()
            self.bodies.rebuild_pending()
        elif what == "registration":
            self.bodies.set_mri_frame(self.app.navigator.T_head_mri)
            self.bodies.rebuild_targets()
            self.bodies.rebuild_pending()
            self.panels.refresh_registration()
        elif what == "calibration":
            self.panels.calibration.refresh()
        elif what == "rig":
            self.bodies.move_cameras()

    # ---- per-frame update ---------------------------------------------------------------
    def start(self) -> None:
        self._task = self.app.spawn(self._run(), "scene")

    async def _run(self) -> None:
        """Each state: AR frames warped and encoded first (workers), then the scene's poses
        and every AR client's frame written in one tick of the loop, so an AR client never
        gets a head pose of one frame set with the image of another."""
        box = self.app.states.subscribe()
        loop = asyncio.get_running_loop()
        while True:
            st = await box.get()
            ar = [v for v in self.views.values() if v.ar_camera is not None]
            frames = await asyncio.gather(
                *(loop.run_in_executor(self.app.view_pool, self.ar.prepare, v, st) for v in ar),
                return_exceptions=True,
            )
            self.update(st)
            self.app.latency.add("scene", 1000.0 * (now_s() - st.timestamp_s))
            for view, fr in zip(ar, frames, strict=True):
                self.ar.send(view, st, fr)

    def update(self, st: NavState) -> None:
        """Mirror one state into the scene (app loop; ~1 ms), then the panel's text."""
        self.bodies.mirror(st)
        self.updates += 1
        self.panels.tick(st)

    # ---- headless API (app loop) ----------------------------------------------------------
    def set_view(self, client_id: int, mode: str) -> None:
        """Switch one client between "3D" and "AR <camera>"."""
        self.clients.set_view(client_id, mode)

    def set_camera_view(self, client_id: int, name: str) -> None:
        """Point one client's 3D camera at the head from ``name`` (``CAMERA_VIEWS``)."""
        self.cameras.set_camera_view(client_id, name)

    def pick_ray(self, origin: np.ndarray, direction: np.ndarray) -> Any:
        """Propose the pending target where a world ray meets the brain."""
        return self.clicks.pick_ray(origin, direction)

    def pick_screen(self, client_id: int, uv: tuple[float, float]) -> Any:
        """Propose the pending target under a screen point (0-1) of a client's camera."""
        return self.clicks.pick_screen(client_id, uv)

    def nodes(self) -> dict[str, dict]:
        """Scene nodes this view manages: pose, visibility and colour where they have one."""
        return self.bodies.read_back()

    def client_views(self) -> dict[int, ClientView]:
        return dict(self.views)
