"""The viser scene: brain in a see-through scalp, coil, axis, stimulation point, targets,
camera frusta and head tags, the GUI panels, per-client views and clicks.

viser runs its own loop in a thread and listens on loopback only (aiohttp is the front
door). Its callbacks never touch app state: they hand the event to the app's loop with
``app.call_soon``. Updates are written on the app's loop (a locked buffer, ~60 us each).

The headless scene API (``pick_ray``, ``pick_screen``, ``set_view``, ``nodes``,
``client_views``) is what tests drive without a browser; a browser click goes through the
very same ``_click`` path.
"""

from __future__ import annotations

import asyncio
import contextlib
import math
import re
from collections import OrderedDict, deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np
import simplejpeg
import trimesh
import viser
from viser import _messages

from navapp.calibration.boards import BoardError, BoardSpec
from navapp.cameras.frames import now_s
from navapp.config import CameraModel, Rig
from navapp.geometry import quat_wxyz_from_R
from navapp.guidance import guidance_markdown
from navapp.server.live import NavState
from navapp.server.scene.ar import VirtualCamera, Warper, virtual_camera, viser_camera_pose
from navapp.server.service.app import AppError, NavApp, NotFoundError
from navapp.server.web.viser_seal import SealedViser

GREEN = (40, 200, 90)
AMBER = (240, 170, 30)
RED = (220, 50, 50)
GREY = (120, 120, 120)
BLUE = (60, 140, 255)
STIM = (255, 120, 0)
PENDING = (200, 60, 220)  # magenta: no target colour (blue, green, red) and not the stim's
VIEW_3D = "3D"
GUI_PERIOD_S = 0.2
AR_HISTORY = 64
# A browser page's viewer key travels in its URL (``/viser/v/<key>/``); the front door
# opens viser's websocket on this path with it, so a reconnect can be recognised.
VIEWER_PATH = "/navapp-viewer/"
VIEWER_KEY_RE = re.compile(r"^[A-Za-z0-9_-]{1,40}$")
MAX_SAVED_VIEWS = 256
HEAD_FILL = 0.75  # the head's bounding sphere spans this much of the viewport's short side
INITIAL_FOV_RAD = math.radians(75.0)  # viser's (three.js's) default vertical fov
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
# viser's buttons are 2em (28 px) high and its inputs 26 px, with no size option: a style
# in the panel raises every control of the page to the 44 px a finger needs (WCAG 2.5.5).
TOUCH_CSS = (
    "<style>.mantine-Button-root{min-height:44px;height:auto!important}"
    ".mantine-Input-input{min-height:44px!important}"
    ".mantine-Tabs-tab,[role=tab]{min-height:44px!important}"
    ".mantine-ActionIcon-root,.mantine-CloseButton-root{min-width:44px!important;"
    "min-height:44px!important}</style>"
)


def _wxyz(R: np.ndarray) -> np.ndarray:
    return quat_wxyz_from_R(R)


def _split(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    return _wxyz(T[:3, :3]), T[:3, 3].copy()


def brain_mesh(vertices: np.ndarray, faces: np.ndarray, sulc: np.ndarray | None) -> trimesh.Trimesh:
    """The cortex with grey vertex colours: light gyri, dark sulci (FreeSurfer sulc > 0)."""
    mesh = trimesh.Trimesh(vertices, faces, process=False)
    if sulc is None:
        level = np.full(len(vertices), 160.0)
    else:
        s = np.asarray(sulc, float)
        lim = max(float(np.percentile(np.abs(s), 95)), 1e-9)
        level = 125.0 - 60.0 * np.clip(s / lim, -1.0, 1.0)
    rgba = np.column_stack([level, level * 0.93, level * 0.9, np.full_like(level, 255)])
    mesh.visual = trimesh.visual.ColorVisuals(mesh, vertex_colors=rgba.astype(np.uint8))
    return mesh


def watched_point(cameras: Any) -> np.ndarray:
    """The point nearest all cameras' optical axes: where the head is, to aim the view."""
    A = np.zeros((3, 3))
    b = np.zeros(3)
    for c in cameras:
        d = c.T_world_cam[:3, 2]
        P = np.eye(3) - np.outer(d, d)
        A += P
        b += P @ c.T_world_cam[:3, 3]
    return np.linalg.lstsq(A, b, rcond=None)[0]


def framing_distance_m(radius_m: float, fov_rad: float, aspect: float = 1.0) -> float:
    """Eye-to-centre distance at which a sphere of ``radius_m`` spans ``HEAD_FILL`` of the
    viewport's shorter side (vertical fov ``fov_rad``, width / height ``aspect``)."""
    half = math.tan(fov_rad / 2.0) * min(1.0, aspect)
    return radius_m / (HEAD_FILL * half)


def frustum_fov(cam: CameraModel) -> tuple[float, float]:
    """Vertical fov (rad) and aspect of a calibrated camera, for its frustum."""
    return 2.0 * math.atan(cam.height / 2.0 / cam.K[1, 1]), cam.width / cam.height


@dataclass(frozen=True, eq=False)
class ARFrame:
    """One client's background for one state: the virtual camera, the warped RGB, its JPEG."""

    camera: str
    virtual: VirtualCamera
    rgb: np.ndarray | None
    jpeg: bytes | None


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


class SceneView:
    """Owns the viser server and mirrors ``NavState`` into it."""

    def __init__(self, app: NavApp, jpeg_quality: int = 75) -> None:
        self.app = app
        # Reachable only through the front door (a private socket and a secret).
        self.sealed = SealedViser()
        self.server = self.sealed.server
        self.jpeg_quality = jpeg_quality
        self.warper = Warper()
        self.views: dict[int, ClientView] = {}
        # Last view per viewer key: a reload or reconnect is a new client with the same key.
        self.saved_views: OrderedDict[str, str] = OrderedDict()
        self.h: dict[str, Any] = {}
        self._target_nodes: list[str] = []
        self._last_gui = 0.0
        self._task: asyncio.Task | None = None
        self.updates = 0
        self.scene_frame: int | None = None  # the state whose poses the scene holds now
        self.scene_sent_s = 0.0
        self._build()
        self._build_gui()
        self._rebuild_targets()  # those a restarted session or the demo holds already
        self._rebuild_pending()
        self.server.on_client_connect(self._on_connect)
        self.server.on_client_disconnect(self._on_disconnect)
        self.server.scene.on_click()(self._on_click_event)
        app.listeners.append(self._on_app_change)

    @property
    def rig(self) -> Rig:
        return self.app.rig  # a calibration applied in the app replaces it

    # ---- static scene ---------------------------------------------------------------
    def _build(self) -> None:
        s = self.server.scene
        a = self.app.anatomy
        s.set_up_direction("+z")
        v = a.scalp.vertices
        self.head_centre_mri = (v.min(axis=0) + v.max(axis=0)) / 2.0
        self.head_radius_m = float(np.linalg.norm(v - self.head_centre_mri, axis=1).max())
        centre = watched_point(self.rig.cameras)
        towards = self.rig.cameras[0].T_world_cam[:3, 3] - centre
        towards = towards / np.linalg.norm(towards) + [0.0, 0.0, 0.3]  # a little above
        eye = centre + framing_distance_m(self.head_radius_m, INITIAL_FOV_RAD) * (
            towards / np.linalg.norm(towards)
        )
        self.centre = centre
        self.server.initial_camera.fov = INITIAL_FOV_RAD
        self.server.initial_camera.position = tuple(eye)
        self.server.initial_camera.look_at = tuple(centre)
        self.server.initial_camera.up = (0.0, 0.0, 1.0)
        self.h["/head"] = s.add_frame("/head", show_axes=False, visible=False)
        self.h["/head/mri"] = s.add_frame("/head/mri", show_axes=False)
        self._set_mri_frame(self.app.navigator.T_head_mri)
        self.h["/head/mri/brain"] = s.add_mesh_trimesh(
            "/head/mri/brain",
            brain_mesh(a.cortex.vertices, a.cortex.faces, a.cortex_sulc),
            scale=self._mri_scale,
        )
        self.h["/head/mri/scalp"] = s.add_mesh_simple(
            "/head/mri/scalp",
            a.scalp.vertices,
            a.scalp.faces,
            color=(230, 190, 160),
            opacity=0.18,
            side="double",
            scale=self._mri_scale,
            cast_shadow=False,
            receive_shadow=False,
        )
        for tag in self.rig.bodies.get("head", None).tags if "head" in self.rig.bodies else ():
            name = f"/head/tags/{tag.id}"
            wxyz, pos = _split(tag.T_body_tag)
            self.h[name] = s.add_box(
                name,
                color=GREY,
                dimensions=(tag.size_m, tag.size_m, 0.001),
                wxyz=wxyz,
                position=pos,
            )
        self.h["/head/stim"] = s.add_icosphere(
            "/head/stim", radius=0.0035, color=STIM, visible=False
        )
        self.h["/head/stim_sigma"] = s.add_icosphere(
            "/head/stim_sigma", radius=1.0, color=STIM, opacity=0.35, visible=False, scale=0.001
        )
        self.h["/coil"] = s.add_frame("/coil", show_axes=False, visible=False)
        from navapp.sim.bodies import figure8_coil
        from navapp.sim.presets import CoilSpec

        parts, _ = figure8_coil(CoilSpec())
        for p in parts:
            name = f"/coil/model/{p.name}"
            self.h[name] = s.add_mesh_simple(
                # see-through, so the stimulation point under the wings stays visible
                name,
                p.vertices,
                p.faces,
                color=(60, 60, 70),
                opacity=0.45,
            )
        self.h["/coil/axis"] = s.add_line_segments(
            "/coil/axis",
            np.array([[[0.0, 0.0, -0.03], [0.0, 0.0, 0.09]]]),
            colors=np.array([[STIM, STIM]], dtype=np.uint8),
            thickness=3.0,
            thickness_units="screen",
        )
        for cam in self.rig.cameras:
            fov, aspect = frustum_fov(cam)
            wxyz, pos = _split(cam.T_world_cam)
            name = f"/cameras/{cam.name}"
            self.h[name] = s.add_camera_frustum(
                name,
                fov=fov,
                aspect=aspect,
                scale=0.06,
                thickness=2.0,
                thickness_units="screen",
                color=GREY,
                wxyz=wxyz,
                position=pos,
            )
            self.h[name + "/label"] = s.add_label(name + "/label", cam.name)

    @property
    def _mri_scale(self) -> tuple[float, float, float]:
        T = self.app.navigator.T_head_mri
        return tuple(float(x) for x in np.linalg.norm(T[:3, :3], axis=0))

    def _set_mri_frame(self, T_head_mri: np.ndarray) -> None:
        """``T_head_mri = [R diag(s) | t]``: the frame takes (R, t), the meshes the scale."""
        s = np.linalg.norm(T_head_mri[:3, :3], axis=0)
        R = T_head_mri[:3, :3] / s
        h = self.h["/head/mri"]
        h.wxyz = _wxyz(R)
        h.position = T_head_mri[:3, 3]
        for k in ("/head/mri/brain", "/head/mri/scalp"):
            if k in self.h:
                self.h[k].scale = tuple(float(x) for x in s)

    # ---- GUI ------------------------------------------------------------------------
    def _build_gui(self) -> None:
        g = self.server.gui
        g.configure_theme(control_width="large")
        g.add_html(TOUCH_CSS)
        tabs = g.add_tab_group()
        with tabs.add_tab("Guidance"):
            g.add_markdown("[Treatment screen for the tablet: /guide](/guide)")
            self.gui_guidance = g.add_markdown("waiting for tracking")
            pulse = g.add_button("Log pulse (P)", color="orange")
            pulse.on_click(lambda e: self.app.call_soon(self._pulse, e.client))
            self._build_view_buttons()
        with tabs.add_tab("Targets"):
            self._build_targets_gui()
        with tabs.add_tab("Tracking"):
            self.gui_tracking = g.add_markdown("starting")
        with tabs.add_tab("Registration"):
            self.gui_reg = g.add_markdown("")
            for fid in self.app.anatomy.fiducials_mri:
                b = g.add_button(f"Digitize {fid}")
                b.on_click(lambda e, f=fid: self.app.call_soon(self._reg, "fiducial", f, e.client))
            b = g.add_button("Collect scalp point")
            b.on_click(lambda e: self.app.call_soon(self._reg, "scalp", None, e.client))
            b = g.add_button("Compute")
            b.on_click(lambda e: self.app.call_soon(self._reg, "compute", None, e.client))
            b = g.add_button("Accept", color="green")
            b.on_click(lambda e: self.app.call_soon(self._reg, "accept", None, e.client))
            b = g.add_button("Clear digitized points", color="red")
            b.on_click(lambda e: self.app.call_soon(self._reg, "clear", None, e.client))
        with tabs.add_tab("Calibration"):
            self._build_calibration_gui()
        self._refresh_targets_gui()
        self._refresh_pending_gui()
        self._refresh_registration_gui()

    def _build_view_buttons(self) -> None:
        """Front, left, right, top and down-the-coil views, for the client that asks."""
        g = self.server.gui
        with g.add_folder("3D view"):
            for name in CAMERA_VIEWS[1:]:
                label = "Down the coil" if name == "coil" else name.capitalize()
                b = g.add_button(label)
                b.on_click(lambda e, n=name: self.app.call_soon(self._view_button, n, e.client))

    def _build_targets_gui(self) -> None:
        g = self.server.gui
        self.gui_pending = g.add_markdown("Click on the brain to propose a target there.")
        self.gui_pending_name = g.add_text("New target's name", "", visible=False)
        self.gui_confirm = g.add_button("Confirm target", color="green", visible=False)
        self.gui_confirm.on_click(
            lambda e: self.app.call_soon(self._confirm, self.gui_pending_name.value, e.client)
        )
        self.gui_cancel = g.add_button("Cancel", visible=False)
        self.gui_cancel.on_click(
            lambda e: self.app.call_soon(self._guard, e.client, self.app.cancel_pending)
        )
        self.gui_active = g.add_dropdown("Active", options=("(none)",))
        self.gui_active.on_update(
            lambda e: self.app.call_soon(self._choose_active, e.target.value, e.client)
        )
        self.gui_name = g.add_text("Name", "")
        rename = g.add_button("Rename active")
        rename.on_click(lambda e: self.app.call_soon(self._rename, self.gui_name.value, e.client))
        delete = g.add_button("Delete active", color="red")
        delete.on_click(lambda e: self.app.call_soon(self._delete, e.client))
        self.gui_undo = g.add_button("Undo", disabled=True)
        self.gui_undo.on_click(lambda e: self.app.call_soon(self._undo, e.client))
        self._build_thresholds_gui()
        self.gui_label = g.add_text("10-20 label", "C3")
        add = g.add_button("Add from label")
        add.on_click(lambda e: self.app.call_soon(self._add_label, self.gui_label.value, e.client))

    def _build_thresholds_gui(self) -> None:
        """The active target's on-target limits: enter/leave pairs, gap ranges, dwells."""
        g = self.server.gui
        fields = (
            ("distance_mm", "Distance (mm)", 0.1),
            ("tilt_deg", "Tilt (deg)", 0.5),
            ("handle_deg", "Twist (deg)", 0.5),
            ("gap_on_mm", "Gap to enter (mm)", 0.5),
            ("gap_off_mm", "Gap to leave (mm)", 0.5),
        )
        self.gui_thresholds: dict[str, Any] = {}
        with g.add_folder("On-target limits (active target)", expand_by_default=False):
            self.gui_thresholds_note = g.add_markdown("")
            for key, label, step in fields:
                first, second = ("min", "max") if key.startswith("gap") else ("enter", "leave")
                for i, part in enumerate((first, second)):
                    h = g.add_number(f"{label} {part}", 0.0, step=step)
                    self.gui_thresholds[f"{key}/{i}"] = h
            for key, label in (("dwell_on_s", "Hold to turn on (s)"),
                               ("dwell_off_s", "Hold to turn off (s)")):  # fmt: skip
                self.gui_thresholds[key] = g.add_number(label, 0.0, step=0.05)
            apply = g.add_button("Apply limits", color="green")
            apply.on_click(lambda e: self.app.call_soon(self._apply_thresholds, e.client))
            defaults = g.add_button("Use the default limits")
            defaults.on_click(lambda e: self.app.call_soon(self._default_thresholds, e.client))

    def _build_calibration_gui(self) -> None:
        g = self.server.gui
        g.add_markdown(
            "**Lens (intrinsics)**: hold a printed board (`navapp print-board`) before one "
            "camera, at many positions and tilts, until the green cells cover the image."
        )
        self.gui_cal = {
            "camera": g.add_dropdown("Camera", options=tuple(self.rig.camera_names)),
            "board": g.add_dropdown("Board", options=("chessboard", "charuco")),
            "cols": g.add_number("Columns", 9, min=2, max=60, step=1),
            "rows": g.add_number("Rows", 6, min=2, max=60, step=1),
            "square_mm": g.add_number("Square (mm)", 25.0, min=1.0, max=500.0, step=0.1),
            "marker_mm": g.add_number("Marker (mm, ChArUco)", 18.0, min=1.0, max=500.0, step=0.1),
        }
        for label, action, color in (
            ("Start capture", "intrinsics/start", None),
            ("Calibrate", "intrinsics/calibrate", None),
            ("Apply lens calibration", "intrinsics/apply", "green"),
            ("Cancel capture", "intrinsics/cancel", None),
        ):
            b = g.add_button(label, color=color)
            b.on_click(lambda e, a=action: self.app.call_soon(self._cal, a, e.client))
        self.gui_cal_preview = g.add_image(
            np.zeros((54, 96, 3), np.uint8), label="Coverage", format="jpeg", visible=False
        )
        self.gui_cal_intr = g.add_markdown("")
        g.add_markdown(
            "**Camera poses (extrinsics)**: move the head and coil in view of every camera; "
            "the check says which camera moved and re-estimates it, the others keep theirs."
        )
        for label, action, color in (
            ("Check camera poses", "extrinsics/start", None),
            ("Apply re-estimated poses", "extrinsics/apply", "green"),
        ):
            b = g.add_button(label, color=color)
            b.on_click(lambda e, a=action: self.app.call_soon(self._cal, a, e.client))
        self.gui_cal_ext = g.add_markdown("")

    def _cal(self, action: str, client: Any) -> None:
        """A calibration button (app loop): the slow steps run as tasks of the app."""
        steps = self.app.calibration
        v = {k: h.value for k, h in self.gui_cal.items()}

        async def run() -> None:
            try:
                if action == "intrinsics/start":
                    spec = BoardSpec(
                        str(v["board"]), int(v["cols"]), int(v["rows"]),
                        float(v["square_mm"]) / 1e3,
                        float(v["marker_mm"]) / 1e3 if v["board"] == "charuco" else None,
                    )  # fmt: skip
                    await steps.begin_intrinsics(str(v["camera"]), spec)
                elif action == "intrinsics/calibrate":
                    st = await steps.calibrate_intrinsics()
                    self._notify(client, "Calibrated", (st.result or [""])[-1])
                elif action == "intrinsics/apply":
                    got = await steps.apply_intrinsics()
                    self._notify(client, "Applied", f"{got['applied']}: saved {got['file']}")
                elif action == "intrinsics/cancel":
                    steps.cancel_intrinsics()
                elif action == "extrinsics/start":
                    steps.start_extrinsics()
                    self.app.spawn(self._check_when_collected(client), "camera check")
                elif action == "extrinsics/apply":
                    got = await steps.apply_extrinsics()
                    self._notify(client, "Applied", f"re-estimated: {', '.join(got['applied'])}")
            except (AppError, BoardError) as e:
                self._notify(client, "Not done", str(e), error=True)

        self.app.spawn(run(), f"calibration {action}")

    async def _check_when_collected(self, client: Any) -> None:
        step = self.app.calibration.extrinsics
        while step is not None and step.collecting:
            await asyncio.sleep(0.2)
            if self.app.calibration.extrinsics is not step:
                return  # cancelled or restarted
        try:
            got = await self.app.calibration.check_extrinsics()
        except AppError as e:
            self._notify(client, "Camera check failed", str(e), error=True)
            return
        moved = got["check"]["moved"]
        self._notify(
            client,
            "Camera check",
            f"moved: {', '.join(moved)}" if moved else "no camera has moved",
            error=bool(moved),
        )

    def _refresh_calibration_gui(self) -> None:
        cal = self.app.calibration
        intr, ext = cal.intrinsics, cal.extrinsics
        if intr is None:
            self.gui_cal_preview.visible = False
            self.gui_cal_intr.content = "  \n".join(f"applied: {a}" for a in cal.applied)
        else:
            st = intr.status()
            lines = [
                f"{st.camera}: {st.board}",
                f"{st.frames_seen} frames searched, board in {st.frames_with_board}, "
                f"{st.views_kept} views kept, coverage {100 * st.coverage:.0f} %",
            ]
            lines += st.result or []
            if st.error:
                lines.append(f"⚠ {st.error}")
            self.gui_cal_intr.content = "  \n".join(lines)
            rgb = intr.preview()
            if rgb is not None:
                self.gui_cal_preview.image = rgb
                self.gui_cal_preview.visible = True
        if ext is None:
            self.gui_cal_ext.content = ""
        else:
            j = ext.to_json()
            lines = [f"frames collected: {j['frames']} of {j['frames_wanted']}"]
            if j["check"] is not None:
                lines += j["check"]["lines"]
                moved = j["check"]["moved"]
                lines.append(f"**moved: {', '.join(moved)}**" if moved else "no camera moved")
            if j["error"]:
                lines.append(f"⚠ {j['error']}")
            self.gui_cal_ext.content = "  \n".join(lines)

    def _move_cameras(self) -> None:
        for cam in self.rig.cameras:
            h = self.h.get(f"/cameras/{cam.name}")
            if h is not None:
                h.wxyz, h.position = _split(cam.T_world_cam)

    def _notify(self, client: Any, title: str, body: str, error: bool = False) -> None:
        if client is None:
            return
        with contextlib.suppress(Exception):  # a client that just left
            client.add_notification(
                title, body, auto_close_seconds=4.0, color="red" if error else "green"
            )

    def _guard(self, client: Any, fn: Any, *args: Any) -> Any:
        try:
            return fn(*args)
        except AppError as e:
            self._notify(client, "Not done", str(e), error=True)
            return None

    def _pulse(self, client: Any) -> None:
        ev = self.app.log_pulse()
        err = ev.errors
        msg = (
            "coil not tracked"
            if ev.stim is None
            else (f"{err.distance_mm:.1f} mm from target" if err else "no active target")
        )
        self._notify(client, f"Pulse {len(self.app.pulses)} logged", msg)

    def _choose_active(self, value: str, client: Any) -> None:
        if client is None:  # viser echoes our own refresh (options/value set here): no choice
            return
        tid = value.split(":", 1)[0] if value != "(none)" else None
        if tid != self.app.active_id:
            self._guard(client, self.app.set_active, tid)

    def _rename(self, name: str, client: Any) -> None:
        if self.app.active_id is None:
            self._notify(client, "Not done", "no active target", error=True)
            return
        self._guard(client, self.app.rename_target, self.app.active_id, name)

    def _delete(self, client: Any) -> None:
        if self.app.active_id is None:
            self._notify(client, "Not done", "no active target", error=True)
            return
        tid = self.app.active_id
        name = self.app.targets[tid].name
        self._guard(client, self.app.delete_target, tid)
        if tid not in self.app.targets:
            self._notify(client, "Target deleted", f"{name}: Undo brings it back")

    def _undo(self, client: Any) -> None:
        done = self._guard(client, self.app.undo)
        if done:
            what = {"target_deleted": "delete", "target_renamed": "rename"}
            self._notify(client, "Undone", f"{what.get(done['undone'], 'limits edit')} of "
                         f"{self.app.targets[done['id']].name}")  # fmt: skip

    def _confirm(self, name: str, client: Any) -> None:
        tid = self._guard(client, self.app.confirm_pending, name)
        if tid is not None:
            self._notify(
                client, "Target added", f"{self.app.targets[tid].name}: choose it under Active"
            )

    def _apply_thresholds(self, client: Any) -> None:
        tid = self.app.active_id
        if tid is None:
            self._notify(client, "Not done", "no active target", error=True)
            return
        v = {k: float(h.value) for k, h in self.gui_thresholds.items()}
        patch: dict[str, Any] = {
            k: [v[f"{k}/0"], v[f"{k}/1"]]
            for k in ("distance_mm", "tilt_deg", "handle_deg", "gap_on_mm", "gap_off_mm")
        }
        patch |= {k: v[k] for k in ("dwell_on_s", "dwell_off_s")}
        self._guard(client, self.app.set_thresholds, tid, patch)

    def _default_thresholds(self, client: Any) -> None:
        if self.app.active_id is not None:
            self._guard(client, self.app.set_thresholds, self.app.active_id, None)

    def _add_label(self, label: str, client: Any) -> None:
        self._guard(client, self.app.add_target_label, label)

    def _reg(self, action: str, arg: str | None, client: Any) -> None:
        if action == "compute":  # the ICP runs on a worker: the app's loop never waits
            self.app.spawn(self._compute_registration(client), "registration")
            return
        fn = {
            "fiducial": lambda: self.app.digitize_fiducial(arg),
            "scalp": self.app.collect_scalp_point,
            "accept": self.app.accept_registration,
            "clear": self.app.clear_points,
        }[action]
        self._guard(client, fn)

    async def _compute_registration(self, client: Any) -> None:
        try:
            await self.app.compute_registration()
        except AppError as e:
            self._notify(client, "Not done", str(e), error=True)

    def _on_app_change(self, what: str) -> None:
        if what == "targets":
            self._refresh_targets_gui()
            self._rebuild_targets()
        elif what == "pending":
            self._refresh_pending_gui()
            self._rebuild_pending()
        elif what == "registration":
            self._set_mri_frame(self.app.navigator.T_head_mri)
            self._rebuild_targets()
            self._rebuild_pending()
            self._refresh_registration_gui()
        elif what == "calibration":
            self._refresh_calibration_gui()
        elif what == "rig":
            self._move_cameras()

    def _refresh_targets_gui(self) -> None:
        opts = ["(none)"] + [f"{k}: {t.name}" for k, t in self.app.targets.items()]
        self.gui_active.options = tuple(opts)
        a = self.app.active_id
        self.gui_active.value = next((o for o in opts if o.startswith(f"{a}:")), "(none)")
        u = self.app.undo_json()
        self.gui_undo.disabled = u is None
        what = {"target_deleted": "delete", "target_renamed": "rename"}
        self.gui_undo.label = (
            "Undo" if u is None else f"Undo {what.get(u['kind'], 'limits edit')} of {u['id']}"
        )
        self._refresh_thresholds_gui()

    def _refresh_thresholds_gui(self) -> None:
        """Show the limits the active target uses (its own or the defaults)."""
        t = self.app.targets.get(self.app.active_id) if self.app.active_id else None
        th = self.app.thresholds_for(t).to_json()
        for key, h in self.gui_thresholds.items():
            name, _, i = key.partition("/")
            h.value = th[name][int(i)] if i else th[name]
            h.disabled = t is None
        own = "its own limits" if t is not None and t.thresholds is not None else "the defaults"
        self.gui_thresholds_note.content = "no active target" if t is None else f"uses {own}"

    def _refresh_pending_gui(self) -> None:
        p = self.app.pending
        for h in (self.gui_pending_name, self.gui_confirm, self.gui_cancel):
            h.visible = p is not None
        if p is None:
            self.gui_pending.content = "Click on the brain to propose a target there."
            return
        x, y, z = (1e3 * p.target.point_mri).round(1)
        near = p.near or "-"
        self.gui_pending.content = (
            f"**Pending target** (not yet added): MRI ({x:g}, {y:g}, {z:g}) mm, nearest "
            f"10-10 position **{near}**. Confirm it with a name, cancel it, or click again."
        )
        self.gui_pending_name.value = p.target.name

    def _refresh_registration_gui(self) -> None:
        r = self.app.registration
        lines = [f"**Registration**: {r.source}"]
        if r.accepted_rms_mm is not None:
            lines.append(f"scalp fit RMS {r.accepted_rms_mm:.1f} mm")
        got = ", ".join(r.fiducials_head) or "none"
        lines.append(f"fiducials digitized: {got}; scalp points: {len(r.scalp_points_head)}")
        if r.candidate is not None:
            rms = "-" if r.candidate_rms_mm is None else f"{r.candidate_rms_mm:.1f} mm"
            fre = ", ".join(f"{k} {v:.1f}" for k, v in (r.candidate_fre_mm or {}).items())
            lines.append(f"candidate: RMS {rms}; FRE mm: {fre}")
        self.gui_reg.content = "  \n".join(lines)

    # ---- targets ----------------------------------------------------------------------
    def _rebuild_pending(self) -> None:
        """The pending target: a magenta point with its name (nearest 10-10 label)."""
        for name in ("/head/pending/label", "/head/pending"):
            h = self.h.pop(name, None)
            if h is not None:
                h.remove()
        p = self.app.pending
        if p is None:
            return
        th = p.target.in_head(self.app.navigator.T_head_mri)
        s = self.server.scene
        self.h["/head/pending"] = s.add_icosphere(
            "/head/pending", radius=0.004, color=PENDING, position=th.point_head
        )
        self.h["/head/pending/label"] = s.add_label(
            "/head/pending/label", f"pending: {p.target.name}", position=(0.0, 0.0, 0.012)
        )

    def _rebuild_targets(self) -> None:
        s = self.server.scene
        for name in self._target_nodes:
            h = self.h.pop(name, None)
            if h is not None:
                h.remove()
        self._target_nodes = []
        for tid, t in self.app.targets.items():
            th = t.in_head(self.app.navigator.T_head_mri)
            name = f"/head/targets/{tid}"
            self.h[name] = s.add_icosphere(name, radius=0.003, color=BLUE, position=th.point_head)
            line = np.array([[th.entry_head - 0.03 * th.axis_head, th.point_head]])
            self.h[name + "/axis"] = s.add_line_segments(
                name + "/axis",
                line - th.point_head,
                colors=np.array([[BLUE, BLUE]], dtype=np.uint8),
                thickness=2.0,
                thickness_units="screen",
            )
            self._target_nodes += [name + "/axis", name]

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
                *(loop.run_in_executor(self.app.view_pool, self._prepare_ar, v, st) for v in ar),
                return_exceptions=True,
            )
            self.update(st)
            self.app.latency.add("scene", 1000.0 * (now_s() - st.timestamp_s))
            for view, fr in zip(ar, frames, strict=True):
                self._send_ar(view, st, fr)

    def update(self, st: NavState) -> None:
        """Mirror one state into the scene (app loop; ~1 ms)."""
        h = self.h
        with self.server.atomic():
            if st.T_world_head is not None:
                h["/head"].wxyz, h["/head"].position = _split(st.T_world_head)
            h["/head"].visible = st.T_world_head is not None
            if st.T_world_coil is not None:
                h["/coil"].wxyz, h["/coil"].position = _split(st.T_world_coil)
            h["/coil"].visible = st.T_world_coil is not None and st.T_world_head is not None
            stim = st.stim
            h["/head/stim"].visible = stim is not None
            h["/head/stim_sigma"].visible = st.uncertainty is not None
            if stim is not None:
                h["/head/stim"].position = stim.point_head
                h["/head/stim"].color = STIM if stim.hit else AMBER
            if st.uncertainty is not None and stim is not None:
                u = st.uncertainty
                axes = u.axes_head.copy()
                if np.linalg.det(axes) < 0:
                    axes[:, 2] = -axes[:, 2]
                sig = h["/head/stim_sigma"]
                sig.position = stim.point_head
                sig.wxyz = _wxyz(axes)
                sig.scale = tuple(float(max(a, 0.2)) * 1e-3 for a in u.axes_mm)
            seen = set()
            for c in st.cameras.values():
                seen.update(c.tags)
            for name, handle in h.items():
                if name.startswith("/head/tags/"):
                    handle.color = GREEN if int(name.rsplit("/", 1)[1]) in seen else GREY
            for name, c in st.cameras.items():
                col = {"tracking": GREEN, "no tags": AMBER}.get(c.state, RED)
                h[f"/cameras/{name}"].color = col
            for tid in self.app.targets:
                node = h.get(f"/head/targets/{tid}")
                if node is not None:
                    active = tid == st.target_id
                    node.color = (GREEN if st.on_target else RED) if active else BLUE
        self.server.flush()
        self.scene_frame = st.index
        self.scene_sent_s = now_s()
        self.updates += 1
        if now_s() - self._last_gui > GUI_PERIOD_S:
            self._last_gui = now_s()
            self._update_gui(st)
            if self.app.calibration.intrinsics or self.app.calibration.extrinsics:
                self._refresh_calibration_gui()

    def _update_gui(self, st: NavState) -> None:
        rows = ["| camera | state | tags |", "|---|---|---|"]
        for c in st.cameras.values():
            state = c.state if c.error is None else f"⚠ {c.error}"
            rows.append(f"| {c.name} | {state} | {','.join(map(str, c.tags)) or '-'} |")
        rows += ["", "| body | tags | reproj px | σ mm | σ deg |", "|---|---|---|---|---|"]
        for b in st.bodies.values():
            if b.tracked:
                rows.append(
                    f"| {b.name} | {','.join(map(str, b.tags))} | {b.residual_px:.2f} | "
                    f"{b.sigma_mm:.2f} | {b.sigma_deg:.2f} |"
                )
            else:
                rows.append(f"| {b.name} | ⚠ not tracked | | | |")
        lost = [c.name for c in st.cameras.values() if c.state == "no frame"]
        if lost:
            rows.insert(0, f"**⚠ camera without frames: {', '.join(lost)}**\n")
        self.gui_tracking.content = "\n".join(rows)
        g = guidance_markdown(st.guidance)
        self.gui_guidance.content = g + f"  \npulses logged: {len(self.app.pulses)}"

    # ---- per-client views -------------------------------------------------------------
    def _view_options(self) -> tuple[str, ...]:
        return (VIEW_3D, *(f"AR {c}" for c in self.rig.camera_names))

    def viewer_key(self, client_id: int) -> str | None:
        """The viewer key in the path viser's websocket was opened on (see ``web.py``)."""
        conns = getattr(self.server._websock_server, "_live_connections", {})
        conn = conns.get(client_id)
        path = getattr(getattr(conn, "request", None), "path", "") or ""
        if not path.startswith(VIEWER_PATH):
            return None
        key = path[len(VIEWER_PATH) :].partition("?")[0]
        return key if VIEWER_KEY_RE.match(key) else None

    def _on_connect(self, client: Any) -> None:
        key = self.viewer_key(client.client_id)
        mode = self.saved_views.get(key, VIEW_3D) if key else VIEW_3D
        if mode not in self._view_options():
            mode = VIEW_3D
        view = ClientView(client, key=key)
        view.dropdown = client.gui.add_dropdown(
            "View", options=self._view_options(), initial_value=mode
        )
        view.dropdown.on_update(
            lambda e: self.app.call_soon(self._set_view_safe, client.client_id, e.target.value)
        )
        self.app.call_soon(self.views.__setitem__, client.client_id, view)
        if mode != VIEW_3D:  # restore the view this page had before its reload
            self.app.call_soon(self._set_view_safe, client.client_id, mode)
        else:
            self.app.call_soon(self._frame_new_client, client.client_id)

    def _on_disconnect(self, client: Any) -> None:
        self.app.call_soon(self.views.pop, client.client_id, None)

    def _set_view_safe(self, client_id: int, mode: str) -> None:
        try:
            self.set_view(client_id, mode)
        except AppError as e:
            self.errors_append(str(e))

    def errors_append(self, msg: str) -> None:
        self.app.errors.append(msg)

    def set_view(self, client_id: int, mode: str) -> None:
        """Switch one client between "3D" and "AR <camera>" (headless API too)."""
        view = self.views.get(client_id)
        if view is None:
            raise NotFoundError(f"no client {client_id}")
        if mode not in self._view_options():
            raise AppError(f"unknown view {mode!r} (choose {', '.join(self._view_options())})")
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

    def _prepare_ar(self, view: ClientView, st: NavState) -> ARFrame:
        """Worker thread: this state's frame warped into the client's virtual camera, as
        JPEG (encoding off the loop; the loop only queues the bytes)."""
        cam = self.rig.camera(view.ar_camera or "")
        cs = view.client.camera._state
        w, hgt = cs.image_width, cs.image_height
        v = virtual_camera(cam, (w / hgt) if w and hgt else cam.width / cam.height)
        bgr = st.frameset.bgr(cam.name)
        if bgr is None:
            return ARFrame(cam.name, v, None, None)
        rgb = np.ascontiguousarray(self.warper.warp(cam, bgr, v)[..., ::-1])
        return ARFrame(cam.name, v, rgb, simplejpeg.encode_jpeg(rgb, self.jpeg_quality, "RGB"))

    def _send_ar(self, view: ClientView, st: NavState, fr: ARFrame | BaseException) -> None:
        """App loop, right after ``update(st)``: the client's pose, fov and frame of ``st``."""
        cid = view.client.client_id
        if isinstance(fr, BaseException):
            self.app.errors.append(f"AR view {cid}: {fr!r}")
            return
        if self.views.get(cid) is not view or view.ar_camera != fr.camera:
            return  # left, or switched view while the frame was being warped
        cam = self.rig.camera(fr.camera)
        pose = viser_camera_pose(cam.T_world_cam)
        c = view.client
        try:
            with c.atomic():
                c.camera.fov = fr.virtual.fov_rad
                c.camera.position = pose["position"]
                c.camera.look_at = pose["look_at"]
                c.camera.up_direction = pose["up"]
                if fr.jpeg is not None:
                    c.scene._websock_interface.queue_message(
                        _messages.BackgroundImageMessage("jpeg", fr.jpeg, None)
                    )
            c.flush()
        except Exception as e:  # a viewer that fails degrades itself only
            self.app.errors.append(f"AR view {cid}: {e!r}")
            return
        if fr.rgb is not None:
            view.background = fr.rgb
        sent = {
            "camera": fr.camera,
            "frame": st.index,
            "source_frame": st.frameset.source_frame,
            "scene_frame": self.scene_frame,
            "head_position": np.array(self.h["/head"].position, float),  # a copy: viser mutates
            "T_world_head": st.T_world_head,
            "image": fr.jpeg is not None,
            "virtual": fr.virtual,
            "fov_rad": fr.virtual.fov_rad,
            "T_world_cam": cam.T_world_cam,
            "scene_sent_s": self.scene_sent_s,
            "sent_s": now_s(),
        }
        view.sent["ar"] = sent
        view.ar_history.append(sent)
        self.app.latency.add("ar_sent", 1000.0 * (now_s() - st.timestamp_s))

    # ---- camera views ---------------------------------------------------------------------
    def _view_button(self, name: str, client: Any) -> None:
        self._guard(client, self.set_camera_view, client.client_id, name)

    def set_camera_view(self, client_id: int, name: str) -> None:
        """Point one client's 3D camera at the head from ``name`` (``CAMERA_VIEWS``), at a
        distance that frames it; ``coil``: from behind the coil along its axis (headless
        API too). An AR client goes back to the 3D view."""
        view = self.views.get(client_id)
        if view is None:
            raise NotFoundError(f"no client {client_id}")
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
        self.set_view(client_id, VIEW_3D)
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

    def _frame_new_client(self, client_id: int) -> None:
        """A new 3D client starts on the default view of the head, if it is tracked."""
        view = self.views.get(client_id)
        if view is None or view.mode != VIEW_3D:
            return
        with contextlib.suppress(AppError):
            self.set_camera_view(client_id, "default")

    # ---- clicks -----------------------------------------------------------------------
    def _on_click_event(self, event: Any) -> None:
        self.app.call_soon(
            self._click,
            np.asarray(event.ray_origin, float),
            np.asarray(event.ray_direction, float),
            event.client,
        )

    def _click(self, origin: np.ndarray, direction: np.ndarray, client: Any) -> Any:
        p = self._guard(client, self.pick_ray, origin, direction)
        if p is not None:
            self._notify(client, "Pending target", f"near {p.near}: confirm or cancel in Targets")
        return p

    def pick_ray(self, origin: np.ndarray, direction: np.ndarray) -> Any:
        """Propose a target where a world ray meets the brain: the pending target, which
        the operator confirms or cancels (headless API; app loop)."""
        return self.app.propose_target_ray(origin, direction)

    def screen_ray(self, client_id: int, uv: tuple[float, float]) -> tuple[np.ndarray, np.ndarray]:
        """World ray through a screen point (0-1, OpenCV convention) of a client's camera."""
        view = self.views.get(client_id)
        if view is None:
            raise NotFoundError(f"no client {client_id}")
        cam = view.client.camera
        st = cam._state
        if not st.image_height:
            raise AppError(f"client {client_id} has not reported its camera yet")
        t = math.tan(st.fov / 2.0)
        aspect = st.image_width / st.image_height
        d_cam = np.array([(2 * uv[0] - 1) * t * aspect, (2 * uv[1] - 1) * t, 1.0])
        R = viser.transforms.SO3(np.asarray(st.wxyz)).as_matrix()
        d = R @ d_cam
        return np.asarray(st.position, float), d / np.linalg.norm(d)

    def pick_screen(self, client_id: int, uv: tuple[float, float]) -> Any:
        """Propose a target under a screen point of a client's camera (headless API)."""
        return self.pick_ray(*self.screen_ray(client_id, uv))

    # ---- read-back ------------------------------------------------------------------
    def nodes(self) -> dict[str, dict]:
        """Scene nodes this view manages: pose, visibility and colour where they have one."""
        out = {}
        for name, h in self.h.items():
            d: dict[str, Any] = {
                "position": np.array(h.position, float),
                "wxyz": np.array(h.wxyz, float),
                "visible": bool(h.visible),
            }
            col = getattr(h, "color", None)
            if col is not None and not isinstance(col, np.ndarray | list):
                d["color"] = tuple(int(x) for x in col)
            out[name] = d
        return out

    def client_views(self) -> dict[int, ClientView]:
        return dict(self.views)

    def stop(self) -> None:
        self.sealed.stop()
