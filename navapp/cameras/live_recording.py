"""Recording the live frames to a recording folder (docs/design.md) so a session can be
re-tracked offline with ``navapp track``.

Why a worker thread and a short bounded buffer: writing JPEGs (and encoding the frames
of webcams that deliver decoded images) takes milliseconds and the disk can hiccup;
``offer`` only appends to the buffer and never waits, so tracking is never delayed. When
the buffer is full the frame set is dropped from the recording and counted; the frames
that are written keep their capture timestamps, so ``frames.csv`` shows the gap.
"""

from __future__ import annotations

import contextlib
import queue
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from navapp.cameras.frames import FrameSet
from navapp.config import Rig
from navapp.recording import RecordingWriter

PENDING_FRAME_SETS = 8  # ~0.25 s at 30 fps: absorbs a disk hiccup, not a slow disk


@dataclass(frozen=True)
class RecordingStatus:
    path: str
    recording: bool
    frames_written: int
    frames_dropped: int
    images_missing: int  # cameras without a frame in a written set (stalled, unplugged)
    started_s: float
    error: str | None

    def to_json(self) -> dict:
        return dict(self.__dict__)


class LiveRecorder:
    """Writes offered frame sets to ``path`` in its own thread, numbered from 0."""

    def __init__(self, path: str | Path, rig: Rig, pending: int = PENDING_FRAME_SETS) -> None:
        self.path = Path(path)
        if self.path.exists() and any(self.path.iterdir()):
            raise FileExistsError(f"{self.path}: already exists and is not empty")
        self.writer = RecordingWriter(self.path, rig)
        self.cameras = rig.camera_names
        self._queue: queue.Queue[FrameSet | None] = queue.Queue(maxsize=pending)
        self.written = 0
        self.dropped = 0
        self.missing = 0
        self.error: str | None = None
        self.started_s = time.time()
        self._t0: float | None = None
        self._stopped = False
        self._thread = threading.Thread(target=self._run, daemon=True, name="navapp-recorder")
        self._thread.start()

    def offer(self, fs: FrameSet) -> bool:
        """Queue one frame set (never blocks); False if it was dropped."""
        if self._stopped or self.error is not None:
            return False
        try:
            self._queue.put_nowait(fs)
            return True
        except queue.Full:
            self.dropped += 1
            return False

    def _run(self) -> None:
        while True:
            fs = self._queue.get()
            if fs is None:
                break
            try:
                self._write(fs)
            except OSError as e:  # a full or removed disk: stop recording, keep tracking
                self.error = f"recording stopped: {e}"
                break
        self.writer.close()

    def _write(self, fs: FrameSet) -> None:
        if self._t0 is None:
            self._t0 = fs.timestamp_s
        images: dict = {}
        for cam in self.cameras:
            f = fs.frames.get(cam)
            if f is None or not f.ok:
                self.missing += 1
            elif f.jpeg is not None:
                images[cam] = f.jpeg
            else:
                images[cam] = self.writer.encode(f.image_bgr)
        self.writer.write_frame(self.written, fs.timestamp_s - self._t0, images)
        self.written += 1

    def stop(self, timeout_s: float = 10.0) -> RecordingStatus:
        """Write what is queued, close the folder and return the final counts."""
        if not self._stopped:
            self._stopped = True
            while True:  # the end marker must get in even if the writer is behind
                try:
                    self._queue.put(None, timeout=0.1)
                    break
                except queue.Full:
                    if not self._thread.is_alive():
                        break
            self._thread.join(timeout_s)
            with contextlib.suppress(Exception):
                self.writer.close()
        return self.status()

    def status(self) -> RecordingStatus:
        return RecordingStatus(
            str(self.path),
            not self._stopped and self.error is None,
            self.written,
            self.dropped,
            self.missing,
            self.started_s,
            self.error,
        )
