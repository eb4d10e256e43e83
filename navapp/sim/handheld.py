"""A simulated handheld camera (a tablet in the clinician's hand) moving around the head,
for the device page without a phone: with ``navapp demo --device sim`` the page takes its
frames from the demo (``HandheldFeed``) instead of a camera and uploads them through the
device path, and the browser test plays them as Chromium's fake camera (``write_y4m``).

The handheld sweeps an arc of ``HandheldPath.views`` viewpoints in front of the head, back
and forth, one viewpoint a frame. Each viewpoint is one more camera of a ``SimScene`` with
the demo's preset and seed, so the head and coil move as in the demo's own clip, and the
true device pose of every frame is known (``T_cam_head``).
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, replace
from pathlib import Path

import cv2
import numpy as np

from navapp.config import CameraModel
from navapp.geometry import inv_T
from navapp.sim.presets import CameraSpec, Events, get_params
from navapp.sim.scene import SimScene

NAME = "handheld"  # the device name the simulated handheld registers under


@dataclass(frozen=True)
class HandheldPath:
    """Where the handheld goes: an arc at ``distance_m`` from the head centre, from the
    first to the last azimuth and elevation (degrees, as ``CameraSpec``), in ``views`` steps."""

    views: int = 16
    # The demo preset's head tags 0 and 2 are both in view from here: a pose from two tags.
    azimuth_deg: tuple[float, float] = (-40.0, -20.0)
    elevation_deg: tuple[float, float] = (30.0, 35.0)
    roll_deg: tuple[float, float] = (-6.0, 4.0)  # a hand does not hold a tablet level
    distance_m: float = 0.42
    width: int = 640
    height: int = 360
    hfov_deg: float = 65.0  # the device page's default guess: the view is "uncalibrated"

    def specs(self) -> tuple[CameraSpec, ...]:
        out = []
        for i in range(self.views):
            s = i / max(1, self.views - 1)
            az, el, roll = (
                a + s * (b - a) for a, b in (self.azimuth_deg, self.elevation_deg, self.roll_deg)
            )
            out.append(
                CameraSpec(
                    f"{NAME}{i}",
                    self.distance_m,
                    az,
                    el,
                    roll_deg=roll,
                    width=self.width,
                    height=self.height,
                    hfov_deg=self.hfov_deg,
                )
            )
        return tuple(out)


class SimHandheld:
    """The demo's scene (``preset``, ``seed``) as the handheld sees it, frame by frame."""

    def __init__(self, preset: str = "paper", seed: int = 1, path: HandheldPath | None = None):
        self.path = path or HandheldPath()
        params = replace(get_params(preset), cameras=self.path.specs(), events=Events())
        self.scene = SimScene(params, seed)

    def view(self, frame: int) -> int:
        """The viewpoint of ``frame``: back and forth along the arc."""
        n = self.path.views
        if n == 1:
            return 0
        k = frame % (2 * n - 2)
        return k if k < n else 2 * n - 2 - k

    def camera(self, frame: int, step: int | None = None) -> CameraModel:
        """The handheld camera at ``step`` of its sweep (default: ``frame``)."""
        return self.scene.rig.cameras[self.view(frame if step is None else step)]

    def render(self, frame: int, step: int | None = None) -> np.ndarray:
        """uint8 BGR image of the handheld at ``step`` of its sweep, the head and coil as at
        ``frame`` of the demo's clip."""
        return self.scene.render_camera(frame, self.camera(frame, step).name)

    def T_cam_head(self, frame: int, step: int | None = None) -> np.ndarray:
        """The true device pose: the head at ``frame`` in the handheld camera at ``step``."""
        T_world_head = self.scene.state(frame).T_world_body["head"]
        return inv_T(self.camera(frame, step).T_world_cam) @ T_world_head

    def close(self) -> None:
        self.scene.close()


class HandheldFeed:
    """The simulated handheld as the demo serves it to a device page (``/camera?source=sim``):
    each call is the next step of the sweep, showing the head and coil at the clip frame the
    rig is tracking, so the page's uploads are tracked as a real device's."""

    def __init__(self, preset: str = "paper", seed: int = 1, jpeg_quality: int = 85) -> None:
        self.handheld = SimHandheld(preset, seed)
        self.quality = jpeg_quality
        self.step = 0
        self._lock = threading.Lock()

    def jpeg(self, frame: int) -> bytes:
        """The next handheld image (JPEG), the scene at clip ``frame`` (any thread)."""
        with self._lock:
            step, self.step = self.step, self.step + 1
            img = self.handheld.render(frame, step)
        ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, self.quality])
        if not ok:
            raise RuntimeError("the handheld image could not be encoded")
        return buf.tobytes()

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
