"""A simulated handheld camera (a tablet in the clinician's hand) moving around the head,
for the device page without a phone: with ``navapp demo --device sim`` the page takes its
frames from the demo (``HandheldFeed``) instead of a camera and uploads them through the
device path, and the browser test plays them as Chromium's fake camera (``write_y4m``).

The handheld sweeps an arc of viewpoints in front of the head, back and forth, one step
a frame (``HandheldPath``); its image is rendered in a ``SimScene`` with the demo's preset
and seed, so the head and coil move as in the demo's own clip, and the true device pose
of every frame is known (``T_cam_head``).

It also carries a tag that the rig's cameras see (``handheld_body``: a tablet with a
plate above its top edge, the tag facing away from the head): ``add_handheld`` puts it
into a scene as the rig.json body ``device:handheld``, at the pose of the same step, so
the demo's fixed cameras track it and the device page's pose can come from the rig
(``navapp/device_pose.py``). ``HandheldPath.hidden`` covers the head tags from the
handheld for part of each sweep: its own view then loses the head and the rig carries
the overlay.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np
import trimesh

from navapp.coilmesh import MeshPart
from navapp.config import DEVICE_BODY, CameraModel, TagSpec
from navapp.geometry import inv_T, make_T
from navapp.sim.presets import CameraSpec, Events, get_params
from navapp.sim.scene import SimScene, camera_model

NAME = "handheld"  # the device name the simulated handheld registers under
BODY = f"{DEVICE_BODY}:{NAME}"  # its tag body in the rig
TAG_ID = 20  # clear of the head (0-3), coil (4, 7, 8) and pointer (5, 6) tags
TAG_SIZE_M = 0.04
CASE_BGR = (0.16, 0.16, 0.18)


@dataclass(frozen=True)
class HandheldPath:
    """Where the handheld goes: an arc at ``distance_m`` from the head centre, from the
    first to the last azimuth and elevation (degrees, as ``CameraSpec``) in ``views``
    steps, then back. ``hidden``: the part of each back-and-forth (fractions 0..1 of it)
    during which the head tags are covered from the handheld (None: never)."""

    views: int = 16
    # The demo preset's head tags 0 and 2 are both in view from here: a pose from two tags.
    azimuth_deg: tuple[float, float] = (-40.0, -20.0)
    elevation_deg: tuple[float, float] = (30.0, 35.0)
    roll_deg: tuple[float, float] = (-6.0, 4.0)  # a hand does not hold a tablet level
    distance_m: float = 0.42
    width: int = 640
    height: int = 360
    hfov_deg: float = 65.0  # the device page's default guess: the view is "uncalibrated"
    hidden: tuple[float, float] | None = None
    look_offset_head: tuple[float, float, float] = (0.0, 0.0, 0.0)  # aimed here (head frame)

    def along(self, step: float) -> float:
        """How far along the arc (0..1) the handheld is at ``step`` (any real number:
        the rig sees it between frames too), back and forth."""
        n = self.views
        if n <= 1:
            return 0.0
        u = step % (2 * n - 2)
        return (u if u <= n - 1 else 2 * n - 2 - u) / (n - 1)

    def hides_head(self, step: float) -> bool:
        """Whether the head tags are covered from the handheld at ``step``."""
        if self.hidden is None or self.views <= 1:
            return False
        u = (step % (2 * self.views - 2)) / (2 * self.views - 2)
        return self.hidden[0] <= u < self.hidden[1]

    def spec(self, step: float) -> CameraSpec:
        s = self.along(step)
        az, el, roll = (
            a + s * (b - a) for a, b in (self.azimuth_deg, self.elevation_deg, self.roll_deg)
        )
        return CameraSpec(
            NAME,
            self.distance_m,
            az,
            el,
            roll_deg=roll,
            look_offset_head=self.look_offset_head,
            width=self.width,
            height=self.height,
            hfov_deg=self.hfov_deg,
        )


# The demo's handheld: slow enough for a hand (a sweep in 4 s at 30 frames/s), near the
# front camera (cam0 sees its tag at 30-56 deg, and the head tags past it; the handheld
# sees head tags 0 and 2), the head tags covered from it for a quarter of each
# back-and-forth.
DEMO_PATH = HandheldPath(
    views=120,
    azimuth_deg=(-22.0, -10.0),
    elevation_deg=(8.0, 14.0),
    distance_m=0.28,
    hidden=(0.6, 0.85),
    look_offset_head=(0.0, 0.0, 0.025),  # up the head, where the coil is
)


def handheld_body() -> tuple[list[MeshPart], list[TagSpec], np.ndarray]:
    """The tablet's parts and tag in its body frame, and ``T_body_cam``. The body frame is
    the tag's (origin at its centre, z out of its face, away from the head); the tablet
    hangs below the tag's plate, its camera on the back near the top edge, looking along
    -z (image x along the tag's x, image y down it)."""
    case = trimesh.creation.box(
        extents=[0.17, 0.11, 0.008], transform=make_T(np.eye(3), [0.0, -0.085, -0.005])
    )
    plate = trimesh.creation.box(
        extents=[0.055, 0.055, 0.004], transform=make_T(np.eye(3), [0.0, 0.0, -0.0025])
    )
    parts = [
        MeshPart.from_trimesh("tablet", case, CASE_BGR),
        MeshPart.from_trimesh("tag_plate", plate, CASE_BGR),
    ]
    tags = [TagSpec(TAG_ID, TAG_SIZE_M, make_T(np.eye(3), [0.0, 0.0, 0.0002]))]
    T_body_cam = make_T(np.diag([1.0, -1.0, -1.0]), [0.0, -0.045, -0.012])
    return parts, tags, T_body_cam


def add_handheld(scene: SimScene, path: HandheldPath) -> np.ndarray:
    """Put the handheld into ``scene`` as the body ``BODY``, at ``path``'s step of each
    instant (step = time x fps); returns ``T_body_cam``."""
    parts, tags, T_body_cam = handheld_body()
    T_cam_body = inv_T(T_body_cam)
    rest, fps = scene.T_world_head_rest, scene.fps

    def T_world_body(t_s: float) -> np.ndarray:
        return camera_model(path.spec(t_s * fps), rest).T_world_cam @ T_cam_body

    scene.add_body(BODY, parts, tags, T_world_body)
    return T_body_cam


class SimHandheld:
    """The demo's scene (``preset``, ``seed``) as the handheld sees it, frame by frame."""

    def __init__(self, preset: str = "paper", seed: int = 1, path: HandheldPath | None = None):
        self.path = path or HandheldPath()
        params = replace(get_params(preset), cameras=(self.path.spec(0),), events=Events())
        self.scene = SimScene(params, seed)
        self.T_body_cam = add_handheld(self.scene, self.path)
        self._head_tags = tuple(t.id for t in self.scene.rig.bodies["head"].tags)

    def camera(self, frame: int, step: int | None = None) -> CameraModel:
        """The handheld camera at ``step`` of its sweep (default: ``frame``)."""
        spec = self.path.spec(frame if step is None else step)
        return camera_model(spec, self.scene.T_world_head_rest)

    def head_hidden(self, frame: int, step: int | None = None) -> bool:
        """Whether the head tags are covered from the handheld at ``step``."""
        return self.path.hides_head(frame if step is None else step)

    def render(self, frame: int, step: int | None = None) -> np.ndarray:
        """uint8 BGR image of the handheld at ``step`` of its sweep, the head and coil as at
        ``frame`` of the demo's clip (the handheld itself left out of its own view)."""
        r = self.scene.renderers[0].moved(self.camera(frame, step).T_world_cam)
        hidden = self._head_tags if self.head_hidden(frame, step) else ()
        return self.scene.render_view(frame, r, skip_bodies=(BODY,), hidden_tags=hidden)

    def T_cam_head(self, frame: int, step: int | None = None) -> np.ndarray:
        """The true device pose: the head at ``frame`` in the handheld camera at ``step``."""
        T_world_head = self.scene.state(frame).T_world_body["head"]
        return inv_T(self.camera(frame, step).T_world_cam) @ T_world_head

    def close(self) -> None:
        self.scene.close()


class HandheldFeed:
    """The simulated handheld as the demo serves it to a device page (``/camera?source=sim``):
    the handheld at the step of the clip frame the rig is tracking (where the rig's cameras
    see its tag), showing the head and coil of that frame, so the page's uploads are tracked
    as a real device's."""

    def __init__(
        self,
        preset: str = "paper",
        seed: int = 1,
        jpeg_quality: int = 85,
        path: HandheldPath = DEMO_PATH,
    ) -> None:
        self.handheld = SimHandheld(preset, seed, path)
        self.quality = jpeg_quality
        self._lock = threading.Lock()
        self.served = 0  # images served
        self._captured_s: float | None = None  # the capture time of the latest image

    def jpeg(self, frame: int, captured_s: float | None = None) -> bytes:
        """The handheld image (JPEG) of clip ``frame`` (any thread); ``captured_s``: the
        capture time of that clip frame on the session clock (``captured_s()``)."""
        with self._lock:
            img = self.handheld.render(frame)
            self.served += 1
            self._captured_s = captured_s
        ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, self.quality])
        if not ok:
            raise RuntimeError("the handheld image could not be encoded")
        return buf.tobytes()

    def captured_s(self, device: str) -> float | None:
        """When the scene of the latest image served was captured, for an upload of
        ``device`` (None for any other device): the simulated camera's frame time, as a
        real camera's would come with its frame (its upload reaches the server a fetch, a
        re-encode and an upload later, while the handheld and the head move on). The
        device page takes, encodes and uploads one image at a time, so the next upload of
        ``NAME`` is the latest image."""
        if device != NAME:
            return None
        with self._lock:
            return self._captured_s

    def close(self) -> None:
        self.handheld.close()


def write_y4m(path: str | Path, images_bgr: list[np.ndarray], fps: int = 30) -> Path:
    """A raw YUV4MPEG2 clip (I420, square pixels), as Chromium's fake camera plays it."""
    h, w = images_bgr[0].shape[:2]
    if w % 2 or h % 2:
        raise ValueError(f"y4m: 4:2:0 needs even sides, got {w}x{h}")
    path = Path(path)
    with path.open("wb") as f:
        f.write(f"YUV4MPEG2 W{w} H{h} F{fps}:1 Ip A1:1 C420jpeg\n".encode())
        for img in images_bgr:
            if img.shape[:2] != (h, w):
                raise ValueError(
                    f"y4m: every frame must be {w}x{h}, got {img.shape[1]}x{img.shape[0]}"
                )
            f.write(b"FRAME\n")
            f.write(cv2.cvtColor(img, cv2.COLOR_BGR2YUV_I420).tobytes())
    return path
