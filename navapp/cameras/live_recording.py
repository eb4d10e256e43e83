"""Recording the live frames to a recording folder (docs/design.md) so a session can be
re-tracked offline with ``navapp track``, and what the app showed of them, ``poses.jsonl``.

Why a worker thread and a short bounded buffer: writing JPEGs (and encoding the frames
of webcams that deliver decoded images) takes milliseconds and the disk can hiccup;
``offer`` only appends to the buffer and never waits, so tracking is never delayed. When
the buffer is full the frame set is dropped from the recording and counted; the frames
that are written keep their capture timestamps, so ``frames.csv`` shows the gap.

Each recorded frame set that the app tracked gets its ``NavState`` (``offer_state``) as one
``poses.jsonl`` line from the same writer as ``navapp track`` (``navapp.poses_jsonl``),
numbered and timed as in ``frames.csv``: re-tracking the folder gives the same lines.
"""

from __future__ import annotations

import contextlib
import os
import queue
import threading
import time
from collections import OrderedDict
from dataclasses import dataclass
from pathlib import Path

from navapp.config import Rig
from navapp.frames import FrameSet
from navapp.pipeline import NavState
from navapp.poses_jsonl import pose_line
from navapp.recording import RecordingWriter

PENDING_FRAME_SETS = 8  # ~0.25 s at 30 fps: absorbs a disk hiccup, not a slow disk
POSES = "poses.jsonl"
# Frame sets remembered for their states to come (tracking lags capture by a few frames).
AWAITING_STATES = 64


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
        # Webcams run on their own clocks: each camera's capture time goes in frames.csv.
        self.writer = RecordingWriter(self.path, rig, camera_times=True)
        self._poses = open(self.path / POSES, "w", encoding="utf-8")  # noqa: SIM115
        self.cameras = rig.camera_names
        self.pending = pending
        # Frame sets and states in capture order; at most ``pending`` frame sets (counted
        # under the lock) and the states of frame sets taken, so it stays short.
        self._queue: queue.Queue[FrameSet | NavState | None] = queue.Queue()
        self._lock = threading.Lock()
        self._queued_frames = 0
        self._taken: OrderedDict[int, None] = OrderedDict()  # frame sets awaiting a state
        self._numbers: OrderedDict[int, tuple[int, float]] = OrderedDict()  # index -> row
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
        with self._lock:
            if self._queued_frames >= self.pending:
                self.dropped += 1
                return False
            self._queued_frames += 1
        _remember(self._taken, fs.index, None)
        self._queue.put_nowait(fs)
        return True

    def offer_state(self, st: NavState) -> None:
        """Queue the state of a frame set offered before (never blocks): its pose line."""
        if self._stopped or self.error is not None or st.index not in self._taken:
            return
        del self._taken[st.index]
        self._queue.put_nowait(st)

    def _run(self) -> None:
        while True:
            item = self._queue.get()
            if item is None:
                break
            try:
                if isinstance(item, FrameSet):
                    with self._lock:
                        self._queued_frames -= 1
                    self._write(item)
                else:
                    self._write_pose(item)
            except OSError as e:  # a full or removed disk: stop recording, keep tracking
                self.error = f"recording stopped: {e}"
                break
        self._close_poses()
        self.writer.close()

    def _close_poses(self) -> None:
        if not self._poses.closed:
            with contextlib.suppress(OSError):
                self._poses.flush()
                os.fsync(self._poses.fileno())
            self._poses.close()

    def _write_pose(self, st: NavState) -> None:
        row = self._numbers.pop(st.index, None)
        if row is not None:  # its frame set was written
            self._poses.write(pose_line(st, *row))
            self._poses.flush()

    def _write(self, fs: FrameSet) -> None:
        if self._t0 is None:
            self._t0 = fs.timestamp_s
        images: dict = {}
        captured = fs.capture_times()
        for cam in self.cameras:
            f = fs.frames.get(cam)
            if f is None or not f.ok:
                self.missing += 1
                continue
            if f.jpeg is not None:
                images[cam] = f.jpeg
            else:
                images[cam] = self.writer.encode(f.image_bgr)
        times = {cam: captured[cam] - self._t0 for cam in images}
        t_s = self.writer.write_frame(self.written, fs.timestamp_s - self._t0, images, times)
        _remember(self._numbers, fs.index, (self.written, t_s))
        self.written += 1

    def stop(self, timeout_s: float = 10.0) -> RecordingStatus:
        """Write what is queued, close the folder and return the final counts."""
        if not self._stopped:
            self._stopped = True
            self._queue.put_nowait(None)  # after what is queued: it is all written first
            self._thread.join(timeout_s)  # the writer closes the files when it is done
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


def _remember(d: OrderedDict, key: int, value: object) -> None:
    """Keep ``key`` among the last ``AWAITING_STATES``: a frame set that tracking skipped
    never gets a state, and must not be remembered for ever."""
    d[key] = value
    while len(d) > AWAITING_STATES:
        d.popitem(last=False)
