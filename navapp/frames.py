"""Frames as they leave a source, and the one decoder that turns them into grey images.

Images travel as JPEG bytes where the source has them (the simulated rig, MJPG webcams,
browser uploads): tracking decodes straight to grey and only a view that shows the image
decodes colour, once per frame set (``FrameSet.bgr``).

``decode_gray`` is the only way encoded bytes become a tracking image, live and offline
(``navapp track`` calls it on the files of a recording, the live pipeline on the frames of
a source), so a truncated or corrupt JPEG is refused the same way, with the same words,
wherever it comes from.
"""

from __future__ import annotations

import threading
from collections.abc import Iterable
from dataclasses import dataclass, field

import cv2
import numpy as np
import simplejpeg

from navapp.config import CameraModel
from navapp.errors import UserError


class FrameError(UserError):
    """One image that cannot be used; the message names it. The other cameras still can."""


def decode_gray(data: bytes, name: str, camera: CameraModel | None = None) -> np.ndarray:
    """Decode an encoded image to 8-bit grey; raise ``FrameError`` naming ``name`` if unusable.

    A JPEG without its end-of-image marker is truncated: libjpeg would silently
    fill the missing rows with grey, which would corrupt corners there. With ``camera``,
    an image of another size than the one its calibration is for is refused too.
    """
    if len(data) < 8:
        raise FrameError(f"{name}: empty or truncated image file")
    is_jpeg = data[:2] == b"\xff\xd8"
    if is_jpeg and data.rstrip(b"\x00")[-2:] != b"\xff\xd9":
        raise FrameError(f"{name}: truncated JPEG (no end-of-image marker)")
    img = None
    if is_jpeg:
        # libjpeg-turbo straight to grey skips the chroma planes: 3x faster than
        # cv2.imdecode(IMREAD_GRAYSCALE), which decodes colour and converts.
        try:
            img = simplejpeg.decode_jpeg(data, colorspace="GRAY")[..., 0]
        except ValueError as e:
            raise FrameError(f"{name}: corrupt JPEG ({e})") from None
    else:
        img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_GRAYSCALE)
    if img is None:
        raise FrameError(f"{name}: not a decodable image")
    _check_size(img, name, camera)
    return img


def _check_size(img: np.ndarray, name: str, camera: CameraModel | None) -> None:
    if camera is not None and (img.shape[1], img.shape[0]) != (camera.width, camera.height):
        raise FrameError(
            f"{name}: image is {img.shape[1]}x{img.shape[0]}, "
            f"rig.json says {camera.name} is {camera.width}x{camera.height}"
        )


@dataclass(frozen=True, eq=False)
class CameraFrame:
    """One camera's image of one frame set; ``error`` says why there is none."""

    camera: str
    timestamp_s: float  # capture time on the session clock (navapp/clock.py)
    jpeg: bytes | None = None
    image_bgr: np.ndarray | None = None  # (h, w, 3) uint8, when the source decoded it
    error: str | None = None

    @property
    def ok(self) -> bool:
        return self.error is None and (self.jpeg is not None or self.image_bgr is not None)

    def gray(self, name: str, camera: CameraModel | None = None) -> np.ndarray:
        """The tracking image (8-bit grey), or ``FrameError`` naming ``name``."""
        if self.jpeg is not None:
            return decode_gray(self.jpeg, name, camera)
        if self.image_bgr is None:
            raise FrameError(f"{name}: {self.error or 'no image'}")
        img = cv2.cvtColor(self.image_bgr, cv2.COLOR_BGR2GRAY)
        _check_size(img, name, camera)
        return img


@dataclass(frozen=True)
class DecodedFrames:
    """The tracking images of one frame set: grey or None per camera, and why None."""

    images: dict[str, np.ndarray | None]
    errors: dict[str, str]


@dataclass(eq=False)
class FrameSet:
    """The cameras' frames matched into one set (same capture instant within a tolerance)."""

    index: int  # counts frame sets of this run
    timestamp_s: float  # capture time (the earliest camera's): the poses are for this instant
    frames: dict[str, CameraFrame]
    source_frame: int | None = None  # the simulator's frame number, for ground truth
    # Each camera's own capture time when it is not carried by ``frames`` (a recording's
    # t_<camera> columns); None: the frames' own timestamps.
    camera_times_s: dict[str, float] | None = None
    _bgr: dict[str, np.ndarray] = field(default_factory=dict, repr=False)
    _lock: threading.Lock = field(default_factory=threading.Lock, repr=False)

    def capture_times(self) -> dict[str, float]:
        """Each camera's capture time (s, first image row): free-running webcams are up to
        a frame period apart, which the fusion accounts for. A camera not listed was
        captured at ``timestamp_s``."""
        if self.camera_times_s is not None:
            return dict(self.camera_times_s)
        return {c: f.timestamp_s for c, f in self.frames.items() if f.ok}

    def image_name(self, camera: str) -> str:
        """What an error calls this camera's image (a recording names its file instead)."""
        return f"{camera} frame {self.index}"

    def gray(self, camera: str) -> np.ndarray | None:
        """Grey image of ``camera``, None without one; ``FrameError`` if it cannot be decoded."""
        f = self.frames.get(camera)
        if f is None or not f.ok:
            return None
        return f.gray(self.image_name(camera))

    def decode(self, cameras: Iterable[CameraModel]) -> DecodedFrames:
        """Every camera's tracking image, checked against its calibrated size; an unusable
        image is None with the decoder's reason, the others are still used."""
        images: dict[str, np.ndarray | None] = {}
        errors = self.errors()
        for cam in cameras:
            images[cam.name] = None
            f = self.frames.get(cam.name)
            if f is None or not f.ok:
                errors.setdefault(cam.name, "no frame")
                continue
            try:
                images[cam.name] = f.gray(self.image_name(cam.name), cam)
            except FrameError as e:
                errors[cam.name] = str(e)
        return DecodedFrames(images, errors)

    def bgr(self, camera: str) -> np.ndarray | None:
        """Colour image, decoded once and shared by every view (thread-safe)."""
        with self._lock:
            if camera in self._bgr:
                return self._bgr[camera]
        f = self.frames.get(camera)
        if f is None or not f.ok:
            return None
        img = f.image_bgr
        if img is None:
            img = simplejpeg.decode_jpeg(f.jpeg, colorspace="BGR")
        with self._lock:
            self._bgr[camera] = img
        return img

    def errors(self) -> dict[str, str]:
        return {c: f.error for c, f in self.frames.items() if f.error is not None}
