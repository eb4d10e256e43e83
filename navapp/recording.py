"""Recording folders (docs/design.md): ``rig.json``, ``frames.csv``, ``<cam>/<frame:06d>.jpg|png``.

The reader is forgiving where a session can still be tracked (a truncated
``frames.csv`` row, a missing or corrupt image: a warning that names the file,
and the rest is used) and strict where nothing would make sense (no rig, no frames)
or where a wrong number would be used silently (a per-camera time that is not one).

``frames.csv`` may carry each camera's own capture time (``t_<camera>`` columns after
``frame,timestamp_s``, seconds on the same clock): free-running webcams are not
simultaneous, and the fusion propagates each camera's views to ``timestamp_s``.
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
CAMERA_TIME_PREFIX = "t_"  # frames.csv column t_<camera>: that camera's capture time (s)
# A camera's time this far from its frame set's is no capture time of that set (a unit or
# clock mistake); frame sets are matched within a frame period or two.
MAX_CAMERA_OFFSET_S = 0.5


class RecordingError(UserError):
    """A recording folder that cannot be read at all; the message names the file."""


@dataclass(frozen=True)
class FrameInfo:
    index: int
    timestamp_s: float
    # t_<camera> columns of this row: each camera's capture time (s, first image row);
    # None without the columns, and a camera with an empty cell is not listed.
    camera_times_s: dict[str, float] | None = None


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
        frames, warnings = _read_frames_csv(path / "frames.csv", rig.camera_names)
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


def _camera_time_columns(path: Path, header: list[str], cameras: list[str]) -> dict[int, str]:
    """Column index -> camera of the header's ``t_<camera>`` columns (others are ignored)."""
    columns: dict[int, str] = {}
    for col, name in enumerate(header[2:], start=2):
        name = name.strip()
        if not name.startswith(CAMERA_TIME_PREFIX):
            continue
        cam = name[len(CAMERA_TIME_PREFIX) :]
        if cam not in cameras:
            raise RecordingError(
                f"{path}: line 1: column {name}: no camera {cam!r} in rig.json "
                f"(cameras: {', '.join(cameras)})"
            )
        if cam in columns.values():
            raise RecordingError(f"{path}: line 1: column {name} is given twice")
        columns[col] = cam
    return columns


def _camera_times(
    path: Path, lineno: int, row: list[str], columns: dict[int, str], timestamp_s: float
) -> dict[str, float]:
    """The row's per-camera times; an empty (or missing) cell: that camera has none."""
    times: dict[str, float] = {}
    for col, cam in columns.items():
        cell = row[col].strip() if col < len(row) else ""
        if not cell:
            continue
        where = f"{path}: line {lineno}: column {CAMERA_TIME_PREFIX}{cam}"
        try:
            t = float(cell)
        except ValueError:
            raise RecordingError(f"{where}: expected seconds, got {cell!r}") from None
        if not np.isfinite(t):
            raise RecordingError(f"{where}: expected seconds, got {cell!r}")
        if abs(t - timestamp_s) > MAX_CAMERA_OFFSET_S:
            raise RecordingError(
                f"{where}: {t:g} s is {t - timestamp_s:+g} s from timestamp_s {timestamp_s:g}; "
                "expected seconds on the same clock, within a frame period or two"
            )
        times[cam] = t
    return times


def _read_frames_csv(path: Path, cameras: list[str]) -> tuple[list[FrameInfo], list[str]]:
    warnings: list[str] = []
    try:
        text = path.read_text()
    except OSError as e:
        raise RecordingError(f"{path}: cannot read ({e.strerror})") from None
    rows = list(csv.reader(text.splitlines()))
    if not rows or [c.strip() for c in rows[0][:2]] != ["frame", "timestamp_s"]:
        raise RecordingError(f"{path}: header must start with 'frame,timestamp_s'")
    time_columns = _camera_time_columns(path, rows[0], cameras)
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
        times = _camera_times(path, lineno, row, time_columns, ts) if time_columns else None
        frames.append(FrameInfo(idx, ts, times))
    return frames, warnings


class RecordingWriter:
    """Writes a recording folder; each frame row is appended once its images are on disk.

    ``camera_times``: ``frames.csv`` gets a ``t_<camera>`` column per rig camera (each
    camera's own capture time), for sources whose cameras are not simultaneous."""

    def __init__(
        self,
        path: str | Path,
        rig: Rig,
        ext: str = ".jpg",
        jpeg_quality: int = 92,
        *,
        camera_times: bool = False,
    ):
        self.path = Path(path)
        self.path.mkdir(parents=True, exist_ok=True)
        self.rig = rig
        self.ext = ext
        self.jpeg_quality = jpeg_quality
        self.time_columns = rig.camera_names if camera_times else []
        save_rig(rig, self.path / "rig.json")
        for c in rig.cameras:
            (self.path / c.name).mkdir(exist_ok=True)
        self._csv = open(self.path / "frames.csv", "w", newline="")  # noqa: SIM115
        extra = "".join(f",{CAMERA_TIME_PREFIX}{c}" for c in self.time_columns)
        self._csv.write(f"frame,timestamp_s{extra}\n")
        self._csv.flush()

    def encode(self, image: np.ndarray) -> bytes:
        params = [cv2.IMWRITE_JPEG_QUALITY, self.jpeg_quality] if self.ext == ".jpg" else []
        ok, buf = cv2.imencode(self.ext, image, params)
        if not ok:
            raise FrameError(f"could not encode a {image.shape} image as {self.ext}")
        return buf.tobytes()

    def write_frame(
        self,
        index: int,
        timestamp_s: float,
        images: dict[str, np.ndarray | bytes],
        camera_times_s: dict[str, float] | None = None,
    ) -> float:
        """Write one frame set; values are images or already-encoded bytes; with the
        ``t_<camera>`` columns, ``camera_times_s`` fills them (a camera without a time gets
        an empty cell). Returns the timestamp as ``frames.csv`` holds it (to the
        microsecond), as a reader gets it."""
        for cam, img in images.items():
            data = img if isinstance(img, bytes) else self.encode(img)
            (self.path / cam / f"{index:06d}{self.ext}").write_bytes(data)
        text = f"{timestamp_s:.6f}"
        times = camera_times_s or {}
        cells = "".join("," + (f"{times[c]:.6f}" if c in times else "") for c in self.time_columns)
        self._csv.write(f"{index},{text}{cells}\n")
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
