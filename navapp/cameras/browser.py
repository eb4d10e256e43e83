"""Browser cameras: a tablet's or phone's camera (getUserMedia) uploading JPEG frames.

Each device is one more camera, named by its page, with its own intrinsics:

- a calibration made on the device page and remembered in the session for that name
  (``remember``): at the resolution it was made for, or scaled to another resolution of
  the same aspect ratio (a browser delivers a smaller mode of one sensor crop as the same
  field of view, downscaled); at a resolution of another shape (the device turned to
  portrait) the device is uncalibrated, and its intrinsics say at which sizes it is not;
- a calibration file given for that name (``navapp calibrate intrinsics --out``), at the
  resolution it was made for (other resolutions are refused: a camera mode crops
  differently, so K does not simply scale);
- otherwise a pinhole guess from the resolution the page reports: centred principal
  point, square pixels, no distortion and a horizontal field of view of
  ``DEFAULT_HFOV_DEG`` (phone main cameras and webcams are 60-75 deg wide), or the
  page's own ``hfov_deg``. A wrong guess scales the device's distance to the head by the
  focal-length error but barely moves the overlay near the head tags, whose images the
  pose is fitted to.

The device's pose is not calibrated: the head tags it sees give it each frame
(``navapp.server.service.devices``). This module only checks what arrives: a known device, a
decodable JPEG, of the device's size.
"""

from __future__ import annotations

import math
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import simplejpeg

from navapp.calibration.intrinsics import CameraIntrinsics, load_intrinsics
from navapp.clock import now_s
from navapp.config import DEVICE_NAME_RE, CameraModel
from navapp.errors import UserError
from navapp.frames import CameraFrame

DEFAULT_HFOV_DEG = 65.0
MAX_SIDE_PX = 4096
MAX_DEVICES = 8
NAME_RE = DEVICE_NAME_RE  # rig.json names a device body after it (device:<name>)
PAGE_RE = re.compile(r"^[A-Za-z0-9_-]{1,40}$")
# A device name that sent a frame this recently (s) belongs to the page that set it up: a
# second tablet opened with the same name is refused rather than silently sharing it (its
# frames would be tracked as one camera's, each resetting the other's size).
DEVICE_HELD_S = 5.0
# A device whose last frame is older than this (s) has stopped sending (its page closed,
# the tablet asleep, the network gone): the status line says so on every page.
DEVICE_STOPPED_S = 3.0
MAX_CAPTURE_AGE_S = 2.0  # a frame's capture time is kept at most this long before its arrival


class UploadError(UserError):
    """A device or frame the server refuses; the message says what was expected."""


class UnknownDeviceError(UploadError):
    """A frame for a device that was never set up."""


class DeviceBusyError(UploadError):
    """The device's previous frame is still being worked on (tracked, or looked at for the
    calibration board): the page sends the next frame after each answer."""


def guessed_intrinsics(width: int, height: int, hfov_deg: float = DEFAULT_HFOV_DEG):
    """Pinhole K for an uncalibrated camera: centred principal point, square pixels."""
    f = (width / 2.0) / math.tan(math.radians(hfov_deg) / 2.0)
    return np.array([[f, 0.0, (width - 1) / 2.0], [0.0, f, (height - 1) / 2.0], [0.0, 0.0, 1.0]])


def scaled_intrinsics(cal: CameraIntrinsics, width: int, height: int) -> CameraIntrinsics:
    """``cal`` for the same field of view at ``width`` x ``height`` (same aspect ratio):
    focal lengths scale, and the principal point with the pixel-centre convention
    (pixel (0, 0) covers [-0.5, 0.5]^2); the lens terms are in normalised coordinates."""
    s = width / cal.width
    K = cal.K.copy()
    K[0, 0], K[1, 1] = s * K[0, 0], s * K[1, 1]
    K[0, 2], K[1, 2] = s * (K[0, 2] + 0.5) - 0.5, s * (K[1, 2] + 0.5) - 0.5
    return CameraIntrinsics(width, height, K, cal.dist.copy(), cal.rms_px, cal.flags)


@dataclass(frozen=True, eq=False)
class DeviceCamera:
    """One browser camera: its model (no pose: it moves) and where its intrinsics came from."""

    model: CameraModel
    # "calibration <file>" (maybe "... scaled from WxH") or "guess: hfov 65.0 deg"
    intrinsics: str
    calibrated_at: tuple[str, ...] = ()  # a guess: the sizes ("WxH") calibrated on its page

    @property
    def name(self) -> str:
        return self.model.name

    def to_json(self) -> dict:
        m = self.model
        return {
            "name": m.name,
            "width": m.width,
            "height": m.height,
            "K": m.K.tolist(),
            "dist": m.dist.tolist(),
            "intrinsics": self.intrinsics,
            "calibrated_at": list(self.calibrated_at),
        }


def jpeg_size(data: bytes) -> tuple[int, int]:
    """(width, height) from a JPEG header, without decoding the image."""
    if len(data) < 4 or data[:2] != b"\xff\xd8":
        raise UploadError("expected a JPEG image (image/jpeg body)")
    try:
        h, w, _, _ = simplejpeg.decode_jpeg_header(data)
    except ValueError as e:
        raise UploadError(f"not a decodable JPEG ({e})") from None
    return int(w), int(h)


class BrowserCameras:
    """The devices set up so far and the checks every uploaded frame passes."""

    kind = "browser"

    def __init__(
        self,
        calibrations: dict[str, str | Path] | None = None,
        reserved: tuple[str, ...] = (),
    ) -> None:
        self.calibrations: dict[str, tuple[str, CameraIntrinsics]] = {
            name: (str(p), load_intrinsics(p)) for name, p in (calibrations or {}).items()
        }
        self.reserved = set(reserved)
        # Calibrations made on the device pages: name -> (width, height) -> (file, intrinsics)
        self.learned: dict[str, dict[tuple[int, int], tuple[str, CameraIntrinsics]]] = {}
        self.devices: dict[str, DeviceCamera] = {}
        self.pages: dict[str, str] = {}  # the page that set each device up, when it said
        self.last_frame_s: dict[str, float] = {}
        self.frames: dict[str, int] = {}
        self.refused: dict[str, int] = {}

    def register(
        self,
        name: str,
        width: int,
        height: int,
        hfov_deg: float | None = None,
        page: str | None = None,
    ):
        """Set up (or re-set after a rotation) a device at the resolution its page reports.
        ``page``: the id of the page asking (one per page load); a name still in use by
        another page (a frame within ``DEVICE_HELD_S``) is refused."""
        if not isinstance(name, str) or not NAME_RE.match(name):
            raise UploadError("name: 1-32 letters, digits, '-' or '_'")
        if page is not None and (not isinstance(page, str) or not PAGE_RE.match(page)):
            raise UploadError("page: 1-40 letters, digits, '-' or '_'")
        owner = self.pages.get(name)
        last = self.last_frame_s.get(name)
        if page is not None and owner not in (None, page) and last is not None:
            age = now_s() - last
            if age < DEVICE_HELD_S:
                raise UploadError(
                    f"name: device {name!r} is in use by another page (its last frame "
                    f"{age:.1f} s ago); give this device another name, or close that page"
                )
        if name in self.reserved:
            raise UploadError(f"name: {name!r} is a fixed camera of the rig; choose another")
        for key, v in (("width", width), ("height", height)):
            if isinstance(v, bool) or not isinstance(v, int) or not 16 <= v <= MAX_SIDE_PX:
                raise UploadError(f"{key}: expected an integer 16..{MAX_SIDE_PX}, got {v!r:.40}")
        if name not in self.devices and len(self.devices) >= MAX_DEVICES:
            raise UploadError(f"at most {MAX_DEVICES} devices")
        learned = self._learned(name, width, height)
        if learned is not None:
            dev = learned
        elif name in self.calibrations:
            path, cal = self.calibrations[name]
            if (width, height) != (cal.width, cal.height):
                raise UploadError(
                    f"device {name!r} is calibrated at {cal.width}x{cal.height} ({path}); "
                    f"its page reports {width}x{height}: open the camera at that resolution"
                )
            dev = DeviceCamera(cal.camera_model(name), f"calibration {path}")
        else:
            hfov = DEFAULT_HFOV_DEG if hfov_deg is None else hfov_deg
            if isinstance(hfov, bool) or not isinstance(hfov, int | float) or not 20 <= hfov <= 150:
                raise UploadError(f"hfov_deg: expected degrees 20..150, got {hfov!r:.40}")
            K = guessed_intrinsics(width, height, float(hfov))
            model = CameraModel(name, width, height, K, np.zeros(5))
            sizes = tuple(f"{w}x{h}" for w, h in sorted(self.learned.get(name, {})))
            only = f" (calibrated at {', '.join(sizes)} only)" if sizes else ""
            dev = DeviceCamera(model, f"guess: hfov {float(hfov):.1f} deg{only}", sizes)
        self.devices[name] = dev
        if page is not None:
            self.pages[name] = page
        return dev

    def _learned(self, name: str, width: int, height: int) -> DeviceCamera | None:
        """The device at this size from a calibration made on its page, if one fits."""
        made = self.learned.get(name, {})
        if (width, height) in made:
            path, cal = made[width, height]
            return DeviceCamera(cal.camera_model(name), f"calibration {path}")
        for (w, h), (path, cal) in sorted(made.items()):
            if w * height == h * width:
                scaled = scaled_intrinsics(cal, width, height)
                how = f"calibration {path} scaled from {w}x{h}"
                return DeviceCamera(scaled.camera_model(name), how)
        return None

    def remember(self, name: str, cal: CameraIntrinsics, path: str) -> DeviceCamera | None:
        """Keep a calibration made for device ``name`` (file ``path``); the device, if set
        up at that size, uses it from now on (returned), and so does every later set-up."""
        self.learned.setdefault(name, {})[cal.width, cal.height] = (path, cal)
        dev = self.devices.get(name)
        if dev is None or (dev.model.width, dev.model.height) != (cal.width, cal.height):
            return None
        self.devices[name] = DeviceCamera(cal.camera_model(name), f"calibration {path}")
        return self.devices[name]

    def device(self, name: str) -> DeviceCamera:
        dev = self.devices.get(name)
        if dev is None:
            known = ", ".join(self.devices) or "none"
            raise UnknownDeviceError(
                f"unknown device {name!r} (set up: {known}); POST /api/devices first"
            )
        return dev

    def accept(self, name: str, data: bytes, captured_s: float | None = None) -> CameraFrame:
        """A checked frame, timestamped on arrival (the session clock) or at ``captured_s``
        when its source knows when it was captured (never later than its arrival, at most
        ``MAX_CAPTURE_AGE_S`` before), or ``UploadError``."""
        dev = self.device(name)
        try:
            w, h = jpeg_size(data)
            m = dev.model
            if (w, h) != (m.width, m.height):
                raise UploadError(
                    f"frame is {w}x{h}, device {name!r} is set up for {m.width}x{m.height} "
                    "(POST /api/devices with the new size after a rotation)"
                )
        except UploadError:
            self.refused[name] = self.refused.get(name, 0) + 1
            raise
        t = now_s()
        self.last_frame_s[name] = t
        self.frames[name] = self.frames.get(name, 0) + 1
        if captured_s is not None:
            t = min(t, max(captured_s, t - MAX_CAPTURE_AGE_S))
        return CameraFrame(name, t, jpeg=bytes(data))

    def states(self) -> list[dict]:
        """Per device: ``sending``, ``stopped`` (no frame for ``DEVICE_STOPPED_S``) or
        ``waiting`` (set up, no frame yet), with the age of its last frame."""
        out = []
        for name in self.devices:
            last = self.last_frame_s.get(name)
            age = None if last is None else now_s() - last
            state = "waiting" if age is None else "sending" if age < DEVICE_STOPPED_S else "stopped"
            out.append({"name": name, "state": state, "last_frame_age_s": age})
        return out

    def status(self) -> dict[str, dict]:
        out = {}
        for name, dev in self.devices.items():
            last = self.last_frame_s.get(name)
            out[name] = {
                "kind": self.kind,
                **dev.to_json(),
                "frames": self.frames.get(name, 0),
                "refused": self.refused.get(name, 0),
                "last_frame_age_s": None if last is None else now_s() - last,
            }
        return out
