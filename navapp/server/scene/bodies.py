"""The scene's bodies: the brain in a see-through scalp with the head's tags, the
stimulation point and its uncertainty, the targets and the pending target (all in the
head frame), the coil with its axis, and the camera frusta; each state mirrored into them.

Node names are scene paths (``/head/mri/brain``, ``/coil/axis``, ``/cameras/cam0``); the
handles are kept in ``h`` under those names, which is what ``read_back`` reports.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
import trimesh
import viser

from navapp.clock import now_s
from navapp.coilmesh import CoilSpec, MeshPart, coil_for_tags, figure8_coil
from navapp.config import CameraModel, Rig
from navapp.geometry import quat_wxyz_from_R
from navapp.pipeline import NavState
from navapp.server.scene.framing import INITIAL_FOV_RAD, head_extent, initial_eye
from navapp.server.service.app import NavApp

GREEN = (40, 200, 90)
AMBER = (240, 170, 30)
RED = (220, 50, 50)
GREY = (120, 120, 120)
BLUE = (60, 140, 255)
STIM = (255, 120, 0)
PENDING = (200, 60, 220)  # magenta: no target colour (blue, green, red) and not the stim's
SCALP_RGB, SCALP_OPACITY = (230, 190, 160), 0.18  # see-through: the brain shows under it
COIL_RGB, COIL_OPACITY = (60, 60, 70), 0.45  # see-through: the stimulation point under the wings
AXIS_M = (-0.03, 0.09)  # the drawn coil axis, from behind the coil centre into the head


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


def rig_coil(rig: Rig) -> tuple[list[MeshPart], list[MeshPart]]:
    """The coil's parts and tag quads as the rig declares its tags (``coilmesh.coil_for_tags``);
    the one-tag coil's when the rig has no coil body."""
    body = rig.bodies.get("coil")
    if body is None:
        return figure8_coil(CoilSpec())[0], []
    return coil_for_tags([(t.id, t.size_m, t.T_body_tag) for t in body.tags])


def frustum_fov(cam: CameraModel) -> tuple[float, float]:
    """Vertical fov (rad) and aspect of a calibrated camera, for its frustum."""
    return 2.0 * math.atan(cam.height / 2.0 / cam.K[1, 1]), cam.width / cam.height


class BodyNodes:
    """The nodes of the tracked bodies, the anatomy and the targets on one viser server."""

    def __init__(self, server: viser.ViserServer, app: NavApp) -> None:
        self.server = server
        self.app = app
        self.h: dict[str, Any] = {}
        self._target_nodes: list[str] = []
        self._tag_nodes: list[tuple[int, Any]] = []  # (tag id, node): coloured per frame
        self.scene_frame: int | None = None  # the state whose poses the scene holds now
        self.scene_sent_s = 0.0
        self._build()

    @property
    def rig(self) -> Rig:
        return self.app.rig  # a calibration applied in the app replaces it

    def _build(self) -> None:
        """The up direction, a new viewer's camera, then every node (in this order)."""
        s = self.server.scene
        a = self.app.anatomy
        s.set_up_direction("+z")
        self.head_centre_mri, self.head_radius_m = head_extent(a.scalp.vertices)
        eye, centre = initial_eye(self.rig.cameras, self.head_radius_m)
        self.server.initial_camera.fov = INITIAL_FOV_RAD
        self.server.initial_camera.position = tuple(eye)
        self.server.initial_camera.look_at = tuple(centre)
        self.server.initial_camera.up = (0.0, 0.0, 1.0)
        self.h["/head"] = s.add_frame("/head", show_axes=False, visible=False)
        self.h["/head/mri"] = s.add_frame("/head/mri", show_axes=False)
        self.set_mri_frame(self.app.navigator.T_head_mri)
        self.h["/head/mri/brain"] = s.add_mesh_trimesh(
            "/head/mri/brain",
            brain_mesh(a.cortex.vertices, a.cortex.faces, a.cortex_sulc),
            scale=self._mri_scale,
        )
        self.h["/head/mri/scalp"] = s.add_mesh_simple(
            "/head/mri/scalp",
            a.scalp.vertices,
            a.scalp.faces,
            color=SCALP_RGB,
            opacity=SCALP_OPACITY,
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
            self._tag_nodes.append((tag.id, self.h[name]))
        self.h["/head/stim"] = s.add_icosphere(
            "/head/stim", radius=0.0035, color=STIM, visible=False
        )
        self.h["/head/stim_sigma"] = s.add_icosphere(
            "/head/stim_sigma", radius=1.0, color=STIM, opacity=0.35, visible=False, scale=0.001
        )
        self.h["/coil"] = s.add_frame("/coil", show_axes=False, visible=False)
        parts, quads = rig_coil(self.rig)
        for p in parts:
            name = f"/coil/model/{p.name}"
            self.h[name] = s.add_mesh_simple(
                name,
                p.vertices,
                p.faces,
                color=COIL_RGB,
                opacity=COIL_OPACITY,
            )
        for q in quads:  # where rig.json says each sticker is; green while a camera sees it
            tid = q.name.removeprefix("tag_")
            name = f"/coil/tags/{tid}"
            self.h[name] = s.add_mesh_simple(name, q.vertices, q.faces, color=GREY, side="double")
            self._tag_nodes.append((int(tid), self.h[name]))
        self.h["/coil/axis"] = s.add_line_segments(
            "/coil/axis",
            np.array([[[0.0, 0.0, AXIS_M[0]], [0.0, 0.0, AXIS_M[1]]]]),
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

    def set_mri_frame(self, T_head_mri: np.ndarray) -> None:
        """``T_head_mri = [R diag(s) | t]``: the frame takes (R, t), the meshes the scale."""
        s = np.linalg.norm(T_head_mri[:3, :3], axis=0)
        R = T_head_mri[:3, :3] / s
        h = self.h["/head/mri"]
        h.wxyz = _wxyz(R)
        h.position = T_head_mri[:3, 3]
        for k in ("/head/mri/brain", "/head/mri/scalp"):
            if k in self.h:
                self.h[k].scale = tuple(float(x) for x in s)

    def move_cameras(self) -> None:
        """The frusta where the rig now has its cameras (a calibration was applied)."""
        for cam in self.rig.cameras:
            h = self.h.get(f"/cameras/{cam.name}")
            if h is not None:
                h.wxyz, h.position = _split(cam.T_world_cam)

    def rebuild_pending(self) -> None:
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

    def rebuild_targets(self) -> None:
        """Every target as a blue point with its axis to the scalp entry and beyond."""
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

    def mirror(self, st: NavState) -> None:
        """Write one state's poses and colours in one batch, then send it (app loop)."""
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
            for tid, handle in self._tag_nodes:
                handle.color = GREEN if tid in seen else GREY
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

    def read_back(self) -> dict[str, dict]:
        """Pose, visibility and colour (where it has one) of every node kept here."""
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
