"""Recording folders (docs/design.md): ``rig.json``, ``frames.csv``, ``<cam>/<frame:06d>.jpg|png``.

The reader is forgiving where a session can still be tracked (a truncated
``frames.csv`` row, a missing or corrupt image: a warning that names the file,
and the rest is used) and strict where nothing would make sense (no rig, no frames).
"""

from __future__ import annotations

import csv
import os
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from navapp.config import Rig, load_rig, save_rig
from navapp.errors import UserError
from navapp.frames import FrameError, decode_gray

IMAGE_EXTS = (".jpg", ".jpeg", ".png")


class RecordingError(UserError):
    """A recording folder that cannot be read at all; the message names the file."""


@dataclass(frozen=True)
class FrameInfo:
    index: int
    timestamp_s: float


@dataclass
class Recording:
    """A recording folder opened for reading."""

    path: Path
    rig: Rig
    frames: list[FrameInfo]
    warnings: list[str] = field(default_factory=list)

    @classmethod
    def open(cls, path: str | Path) -> Recording:
        path = Path(path)
        if not path.is_dir():
            raise RecordingError(f"{path}: not a recording folder")
        rig = load_rig(path / "rig.json")
        frames, warnings = _read_frames_csv(path / "frames.csv")
        if not frames:
            raise RecordingError(f"{path / 'frames.csv'}: no frames listed")
        return cls(path, rig, frames, warnings)

    def image_path(self, frame: int, camera: str) -> Path | None:
        stem = self.path / camera / f"{frame:06d}"
        for ext in IMAGE_EXTS:
            p = stem.with_suffix(ext)
            if p.exists():
                return p
        return None

    def read_bytes(self, frame: int, camera: str) -> tuple[Path, bytes]:
        p = self.image_path(frame, camera)
        if p is None:
            raise FrameError(f"{self.path / camera / f'{frame:06d}.jpg'}: missing image")
        try:
            return p, p.read_bytes()
        except OSError as e:
            raise FrameError(f"{p}: cannot read ({e.strerror})") from None

    def read_gray(self, frame: int, camera: str) -> np.ndarray:
        p, data = self.read_bytes(frame, camera)
        return decode_gray(data, str(p), self.rig.camera(camera))


def _read_frames_csv(path: Path) -> tuple[list[FrameInfo], list[str]]:
    warnings: list[str] = []
    try:
        text = path.read_text()
    except OSError as e:
        raise RecordingError(f"{path}: cannot read ({e.strerror})") from None
    rows = list(csv.reader(text.splitlines()))
    if not rows or [c.strip() for c in rows[0][:2]] != ["frame", "timestamp_s"]:
        raise RecordingError(f"{path}: header must start with 'frame,timestamp_s'")
    frames: list[FrameInfo] = []
    seen: set[int] = set()
    for lineno, row in enumerate(rows[1:], start=2):
        if not row or all(not c.strip() for c in row):
            continue
        try:
            idx = int(row[0])
            ts = float(row[1])
            if idx < 0 or not np.isfinite(ts):
                raise ValueError
        except (ValueError, IndexError):
            warnings.append(f"{path}: line {lineno}: bad row {','.join(row)!r}, skipped")
            continue
        if idx in seen:
            warnings.append(f"{path}: line {lineno}: frame {idx} listed twice, skipped")
            continue
        seen.add(idx)
        frames.append(FrameInfo(idx, ts))
    return frames, warnings


class RecordingWriter:
    """Writes a recording folder; each frame row is appended once its images are on disk."""

    def __init__(self, path: str | Path, rig: Rig, ext: str = ".jpg", jpeg_quality: int = 92):
        self.path = Path(path)
        self.path.mkdir(parents=True, exist_ok=True)
        self.rig = rig
        self.ext = ext
        self.jpeg_quality = jpeg_quality
        save_rig(rig, self.path / "rig.json")
        for c in rig.cameras:
            (self.path / c.name).mkdir(exist_ok=True)
        self._csv = open(self.path / "frames.csv", "w", newline="")  # noqa: SIM115
        self._csv.write("frame,timestamp_s\n")
        self._csv.flush()

    def encode(self, image: np.ndarray) -> bytes:
        params = [cv2.IMWRITE_JPEG_QUALITY, self.jpeg_quality] if self.ext == ".jpg" else []
        ok, buf = cv2.imencode(self.ext, image, params)
        if not ok:
            raise FrameError(f"could not encode a {image.shape} image as {self.ext}")
        return buf.tobytes()

    def write_frame(
        self, index: int, timestamp_s: float, images: dict[str, np.ndarray | bytes]
    ) -> float:
        """Write one frame set; values are images or already-encoded bytes. Returns the
        timestamp as ``frames.csv`` holds it (to the microsecond), as a reader gets it."""
        for cam, img in images.items():
            data = img if isinstance(img, bytes) else self.encode(img)
            (self.path / cam / f"{index:06d}{self.ext}").write_bytes(data)
        text = f"{timestamp_s:.6f}"
        self._csv.write(f"{index},{text}\n")
        self._csv.flush()
        return float(text)

    def close(self) -> None:
        if not self._csv.closed:
            self._csv.flush()
            os.fsync(self._csv.fileno())
            self._csv.close()

    def __enter__(self) -> RecordingWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
