"""AR views: a client looking through one of the rig's cameras gets that camera's frame
as its background, warped into a virtual camera viser can reproduce (``ar.py``), with
its own camera put at the real one's pose.

Warping and JPEG encoding run on the app's view workers (``prepare``); the frame is
queued right after the scene's poses of the same state (``send``), so an AR client never
gets a head pose of one frame set with the image of another.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import simplejpeg

from navapp.clock import now_s
from navapp.pipeline import NavState
from navapp.server.scene.ar import VirtualCamera, Warper, virtual_camera, viser_camera_pose
from navapp.server.scene.bodies import BodyNodes
from navapp.server.scene.clients import ClientView, ClientViews
from navapp.server.service.app import NavApp
from navapp.server.viser_private import client_camera, queue_background_jpeg


@dataclass(frozen=True, eq=False)
class ARFrame:
    """One client's background for one state: the virtual camera, the warped RGB, its JPEG."""

    camera: str
    virtual: VirtualCamera
    rgb: np.ndarray | None
    jpeg: bytes | None


class ARViews:
    """The AR clients' backgrounds and cameras, in step with the scene's bodies."""

    def __init__(
        self, app: NavApp, clients: ClientViews, bodies: BodyNodes, jpeg_quality: int = 75
    ) -> None:
        self.app = app
        self.clients = clients
        self.bodies = bodies
        self.jpeg_quality = jpeg_quality
        self.warper = Warper()

    def prepare(self, view: ClientView, st: NavState) -> ARFrame:
        """Worker thread: this state's frame warped into the client's virtual camera, as
        JPEG (encoding off the loop; the loop only queues the bytes)."""
        cam = self.app.rig.camera(view.ar_camera or "")
        cs = client_camera(view.client)
        w, hgt = cs.image_width, cs.image_height
        v = virtual_camera(cam, (w / hgt) if w and hgt else cam.width / cam.height)
        bgr = st.frameset.bgr(cam.name)
        if bgr is None:
            return ARFrame(cam.name, v, None, None)
        rgb = np.ascontiguousarray(self.warper.warp(cam, bgr, v)[..., ::-1])
        return ARFrame(cam.name, v, rgb, simplejpeg.encode_jpeg(rgb, self.jpeg_quality, "RGB"))

    def send(self, view: ClientView, st: NavState, fr: ARFrame | BaseException) -> None:
        """App loop, right after the bodies took ``st``: the client's pose, fov and frame."""
        cid = view.client.client_id
        if isinstance(fr, BaseException):
            self.app.errors.append(f"AR view {cid}: {fr!r}")
            return
        if self.clients.views.get(cid) is not view or view.ar_camera != fr.camera:
            return  # left, or switched view while the frame was being warped
        cam = self.app.rig.camera(fr.camera)
        pose = viser_camera_pose(cam.T_world_cam)
        c = view.client
        try:
            with c.atomic():
                c.camera.fov = fr.virtual.fov_rad
                c.camera.position = pose["position"]
                c.camera.look_at = pose["look_at"]
                c.camera.up_direction = pose["up"]
                if fr.jpeg is not None:
                    queue_background_jpeg(c, fr.jpeg)
            c.flush()
        except Exception as e:  # a viewer that fails degrades itself only
            self.app.errors.append(f"AR view {cid}: {e!r}")
            return
        if fr.rgb is not None:
            view.background = fr.rgb
        head = self.bodies.h["/head"]
        sent = {
            "camera": fr.camera,
            "frame": st.index,
            "source_frame": st.frameset.source_frame,
            "scene_frame": self.bodies.scene_frame,
            "head_position": np.array(head.position, float),  # a copy: viser mutates
            "T_world_head": st.T_world_head,
            "image": fr.jpeg is not None,
            "virtual": fr.virtual,
            "fov_rad": fr.virtual.fov_rad,
            "T_world_cam": cam.T_world_cam,
            "scene_sent_s": self.bodies.scene_sent_s,
            "sent_s": now_s(),
        }
        view.sent["ar"] = sent
        view.ar_history.append(sent)
        self.app.latency.add("ar_sent", 1000.0 * (now_s() - st.timestamp_s))
