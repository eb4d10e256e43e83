"""Calibration as steps of the running app, on the live frames.

Two steps, each fed by the capture stage and worked in one background thread, so a
slow detection never delays tracking (it skips frame sets instead):

* ``LiveIntrinsics``: a board waved before one camera (a rig camera here, a browser
  device in ``device_calibration.py``). Every frame (at most a few per second) is
  searched for the board; views unlike the ones kept so far are kept,
  with their image, and the image cells the board's corners have covered are drawn
  over the live frame (the coverage view in the browser). Calibrating runs the same
  selection and OpenCV calibration as ``navapp calibrate intrinsics``.
* ``LiveExtrinsics``: a few dozen frame sets of the tagged bodies moving in front of
  every camera, then ``check_extrinsics``: which camera moved, and the rig with each
  moved camera re-estimated while the others keep the world frame.

Applying either result swaps the rig of the running app (``NavApp.use_rig``).
"""

from __future__ import annotations

import asyncio
import threading
import time
from collections.abc import Collection, Iterator
from dataclasses import dataclass, replace
from typing import Any

import cv2
import numpy as np

from navapp.calibration.boards import BoardSpec
from navapp.calibration.bundle import ExtrinsicsError, FrameDetections
from navapp.calibration.camera_check import ExtrinsicsCheck, check_extrinsics
from navapp.calibration.extrinsics import calibration_record, detect_frame_set
from navapp.calibration.intrinsics import (
    COVERAGE_GRID,
    DEFAULT_MAX_VIEWS,
    BoardDetector,
    BoardView,
    CalibrationError,
    CalibrationResult,
    Image,
    calibrate_intrinsics,
)
from navapp.config import CameraModel, Rig
from navapp.frames import FrameSet
from navapp.server.service.errors import AppError
from navapp.tracking.detect import TagDetector, make_detector

KEEP_MIN_DISTANCE = 0.05  # a view is kept when its board moments differ this much from all
MAX_KEPT_VIEWS = 150  # the selection picks the best ``max_views`` of these
PREVIEW_WIDTH_PX = 480


def board_moments(view: BoardView) -> np.ndarray:
    """Where the board is, how big and how foreshortened: the mean and the square roots of
    the second moments of its corners, in image widths/heights."""
    w, h = view.image_size
    p = view.corners_px / np.array([w, h], float)
    c = np.cov(p.T)
    return np.array([*p.mean(axis=0), *np.sqrt(np.abs([c[0, 0], c[1, 1]])), np.sqrt(abs(c[0, 1]))])


@dataclass(frozen=True)
class IntrinsicsStatus:
    camera: str
    board: str
    frames_seen: int
    frames_with_board: int
    views_kept: int
    coverage: float  # fraction of the coverage grid's cells that hold a kept corner
    capturing: bool
    result: list[str] | None  # the summary lines of the last calibration
    error: str | None

    def to_json(self) -> dict:
        return dict(self.__dict__)


class LiveIntrinsics:
    """Board views of one camera collected from the live frames (see the module doc)."""

    def __init__(
        self,
        camera: CameraModel,
        spec: BoardSpec,
        *,
        max_views: int = DEFAULT_MAX_VIEWS,
        max_kept: int = MAX_KEPT_VIEWS,
        detector: BoardDetector | None = None,
    ) -> None:
        self.camera = camera
        self.spec = spec
        self.max_views = max_views
        self.max_kept = max_kept
        self._detector = detector or BoardDetector(spec)
        self._lock = threading.Lock()
        self.kept: list[tuple[str, Image]] = []
        self._moments: list[np.ndarray] = []
        self.hits = np.zeros((COVERAGE_GRID[1], COVERAGE_GRID[0]), int)
        self.frames_seen = 0
        self.frames_with_board = 0
        self.capturing = True
        self.result: CalibrationResult | None = None
        self.error: str | None = None
        self._preview: tuple[Image, BoardView | None] | None = None

    @property
    def image_size(self) -> tuple[int, int]:
        return self.camera.width, self.camera.height

    def offer(self, name: str, grey: Image) -> bool:
        """Look for the board in one frame (a worker thread); True if the view was kept."""
        if (grey.shape[1], grey.shape[0]) != self.image_size:
            self.error = (
                f"{self.camera.name}: frame is {grey.shape[1]}x{grey.shape[0]}, the capture is "
                f"for {self.camera.width}x{self.camera.height}"
            )
            return False
        view = self._detector.detect(grey, name)
        with self._lock:
            self.frames_seen += 1
            self._preview = (grey, view)
            if view is None:
                return False
            self.frames_with_board += 1
            m = board_moments(view)
            novel = (
                not self._moments
                or min(float(np.linalg.norm(m - k)) for k in self._moments) > KEEP_MIN_DISTANCE
            )
            if not novel or len(self.kept) >= self.max_kept:
                return False
            self.kept.append((name, grey))
            self._moments.append(m)
            w, h = self.image_size
            i = np.clip((view.corners_px[:, 1] / h * self.hits.shape[0]).astype(int), 0, None)
            j = np.clip((view.corners_px[:, 0] / w * self.hits.shape[1]).astype(int), 0, None)
            np.add.at(
                self.hits,
                (np.minimum(i, self.hits.shape[0] - 1), np.minimum(j, self.hits.shape[1] - 1)),
                1,
            )
            return True

    @property
    def coverage(self) -> float:
        return float(np.mean(self.hits > 0))

    def frames(self, wanted: Collection[str] | None) -> Iterator[tuple[str, Image]]:
        """The kept frames as a ``FrameSource`` (``calibration.intrinsics``)."""
        with self._lock:
            kept = list(self.kept)
        for name, img in kept:
            if wanted is None or name in wanted:
                yield name, img

    def calibrate(self) -> CalibrationResult:
        """Select and calibrate (blocking: a worker thread); the figures are kept."""
        if not self.kept:
            raise CalibrationError(
                f"{self.camera.name}: no board seen yet ({self.spec.describe()}); "
                "hold it in view at several positions and tilts"
            )
        try:
            self.result = calibrate_intrinsics(
                self.frames, self.spec, max_views=self.max_views, source=f"{self.camera.name} live"
            )
            self.error = None
        except CalibrationError as e:
            self.error = str(e)
            raise
        return self.result

    def preview(self, width: int = PREVIEW_WIDTH_PX) -> np.ndarray | None:
        """RGB: the latest frame, the covered cells in green, the board's corners now."""
        with self._lock:
            got = self._preview
            hits = self.hits.copy()
            n = len(self.kept)
        if got is None:
            return None
        grey, view = got
        scale = width / grey.shape[1]
        small = cv2.resize(
            grey, (width, round(grey.shape[0] * scale)), interpolation=cv2.INTER_AREA
        )
        rgb = cv2.cvtColor(small, cv2.COLOR_GRAY2RGB)
        cells = cv2.resize(
            (hits > 0).astype(np.uint8),
            (rgb.shape[1], rgb.shape[0]),
            interpolation=cv2.INTER_NEAREST,
        ).astype(bool)
        tint = rgb.astype(np.float32)
        tint[cells] = 0.55 * tint[cells] + 0.45 * np.array([40, 200, 80], np.float32)
        rgb = tint.astype(np.uint8)
        gh, gw = hits.shape
        for k in range(1, gw):
            x = round(k * rgb.shape[1] / gw)
            cv2.line(rgb, (x, 0), (x, rgb.shape[0] - 1), (90, 90, 90), 1)
        for k in range(1, gh):
            y = round(k * rgb.shape[0] / gh)
            cv2.line(rgb, (0, y), (rgb.shape[1] - 1, y), (90, 90, 90), 1)
        if view is not None:
            for u, v in view.corners_px * scale:
                cv2.circle(rgb, (round(u), round(v)), 2, (255, 200, 0), -1)
        text = f"{self.camera.name}: {n} views, coverage {100 * float(np.mean(hits > 0)):.0f} %"
        cv2.putText(rgb, text, (8, 20), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (255, 255, 255), 2)
        return rgb

    def coverage_cells(self) -> dict:
        """The coverage as a page draws it over its own live image: ``grid`` (cells across,
        down), ``cells`` (rows of 0/1, top row first: a kept view's corner fell there) and
        ``corners_px`` (the board's corners in the last frame looked at, or None)."""
        with self._lock:
            cells = (self.hits > 0).astype(int).tolist()
            got = self._preview
        view = None if got is None else got[1]
        return {
            "grid": list(COVERAGE_GRID),
            "cells": cells,
            "corners_px": None if view is None else np.round(view.corners_px, 1).tolist(),
        }

    def status(self) -> IntrinsicsStatus:
        with self._lock:
            return IntrinsicsStatus(
                self.camera.name,
                self.spec.describe(),
                self.frames_seen,
                self.frames_with_board,
                len(self.kept),
                self.coverage,
                self.capturing,
                None if self.result is None else self.result.summary_lines(),
                self.error,
            )


class LiveExtrinsics:
    """Tag detections of every camera over a few dozen frame sets, then the check."""

    def __init__(self, rig: Rig, frames_wanted: int = 40, detector: TagDetector | None = None):
        self.rig = rig
        self.frames_wanted = frames_wanted
        self._detector = detector or make_detector("apriltag", rig.tag_index().keys())
        self._lock = threading.Lock()
        self.detections: list[FrameDetections] = []
        self.check: ExtrinsicsCheck | None = None
        self.error: str | None = None
        self.started_s = time.monotonic()

    @property
    def collecting(self) -> bool:
        return len(self.detections) < self.frames_wanted

    def offer(self, frame: int, images: dict[str, Image | None]) -> None:
        """One frame set's detections (a worker thread)."""
        fd = detect_frame_set(self._detector, self.rig, frame, images)
        with self._lock:
            if self.collecting:
                self.detections.append(fd)

    def run_check(self) -> ExtrinsicsCheck:
        with self._lock:
            dets = list(self.detections)
        self.check = check_extrinsics(self.rig, dets)
        return self.check

    def to_json(self) -> dict:
        c = self.check
        return {
            "frames": len(self.detections),
            "frames_wanted": self.frames_wanted,
            "collecting": self.collecting,
            "error": self.error,
            "check": None
            if c is None
            else {
                "cameras": [k.to_json() for k in c.cameras],
                "lines": [k.line() for k in c.cameras],
                "moved": c.moved,
                "rms_px": c.estimate.rms_px,
            },
        }


class CalibrationSteps:
    """The app's calibration steps: one at a time per kind, fed from the capture stage.

    Runs on the app's loop; detection and solving go to one worker thread of their own.
    ``app`` is the ``NavApp`` (rig, session, ``use_rig``, ``AppError``).
    """

    def __init__(self, app: Any, min_interval_s: float = 0.25) -> None:
        from concurrent.futures import ThreadPoolExecutor

        self.app = app
        self.min_interval_s = min_interval_s
        self.pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="navapp-calib")
        self.intrinsics: LiveIntrinsics | None = None
        self.extrinsics: LiveExtrinsics | None = None
        self._busy = False
        self._last_s = 0.0
        self.applied: list[str] = []  # what was applied this session, for the status

    # ---- feeding ----------------------------------------------------------------------
    def offer(self, fs: FrameSet) -> None:
        """From the capture stage: hand this frame set to a step that wants one, unless
        the worker is still busy with the last (it then skips frame sets)."""
        intr = self.intrinsics if self.intrinsics and self.intrinsics.capturing else None
        ext = self.extrinsics if self.extrinsics and self.extrinsics.collecting else None
        if (intr is None and ext is None) or self._busy:
            return
        now = time.monotonic()
        if now - self._last_s < self.min_interval_s:
            return
        self._busy, self._last_s = True, now
        fut = self.pool.submit(self._work, fs, intr, ext)
        fut.add_done_callback(self._done)

    def _work(self, fs: FrameSet, intr: LiveIntrinsics | None, ext: LiveExtrinsics | None) -> None:
        if intr is not None:
            grey = _grey(fs, intr.camera.name)
            if grey is not None:
                intr.offer(f"{intr.camera.name}#{fs.index:06d}", grey)
        if ext is not None:
            ext.offer(fs.index, {n: _grey(fs, n) for n in ext.rig.camera_names})

    def _done(self, fut: Any) -> None:
        self._busy = False
        if fut.exception() is not None:
            self.app.errors.append(f"calibration: {fut.exception()!r}")

    async def _run(self, fn: Any, *args: Any) -> Any:
        return await asyncio.get_running_loop().run_in_executor(self.pool, fn, *args)

    # ---- intrinsics ----------------------------------------------------------------------
    def start_intrinsics(
        self,
        camera: str,
        spec: BoardSpec,
        max_views: int = DEFAULT_MAX_VIEWS,
        detector: BoardDetector | None = None,
    ) -> IntrinsicsStatus:
        cam = self.app.camera_model(camera)
        self.intrinsics = LiveIntrinsics(cam, spec, max_views=max_views, detector=detector)
        self.app.changed("calibration")
        return self.intrinsics.status()

    async def begin_intrinsics(
        self, camera: str, spec: BoardSpec, max_views: int = DEFAULT_MAX_VIEWS
    ) -> IntrinsicsStatus:
        """``start_intrinsics`` from a request: the board's detector is made on the worker
        (a large ChArUco board takes ~50 ms, too long for the app's loop)."""
        self.app.camera_model(camera)  # an unknown camera is refused before any work
        detector = await self._run(BoardDetector, spec)
        return self.start_intrinsics(camera, spec, max_views, detector)

    def _need_intrinsics(self) -> LiveIntrinsics:
        if self.intrinsics is None:
            raise AppError("start an intrinsics capture first (camera and board)")
        return self.intrinsics

    async def calibrate_intrinsics(self) -> IntrinsicsStatus:
        step = self._need_intrinsics()
        step.capturing = False
        try:
            await self._run(step.calibrate)
        except CalibrationError as e:
            raise AppError(str(e)) from None
        finally:
            self.app.changed("calibration")
        return step.status()

    async def apply_intrinsics(self) -> dict:
        """Save the calibration (OpenCV YAML, in the session's calibrations) and track with it."""
        from navapp.calibration.intrinsics import save_calibration

        step = self._need_intrinsics()
        if step.result is None:
            raise AppError("calibrate before applying")
        cam = self.app.rig.camera(step.camera.name)
        try:
            new_cam = step.result.intrinsics.for_camera(cam, f"{cam.name} live calibration")
        except CalibrationError as e:
            raise AppError(str(e)) from None
        folder = self.app.scratch_folder() / "calibrations"
        folder.mkdir(parents=True, exist_ok=True)
        path = folder / f"{cam.name}-intrinsics.yml"
        await self._run(save_calibration, step.result, path)
        cams = tuple(new_cam if c.name == cam.name else c for c in self.app.rig.cameras)
        await self.app.use_rig(replace(self.app.rig, cameras=cams), [path])
        self.applied.append(f"intrinsics {cam.name} (RMS {step.result.intrinsics.rms_px:.3f} px)")
        self.intrinsics = None
        self.app.changed("calibration")
        return {"applied": cam.name, "file": str(path)}

    def cancel_intrinsics(self) -> None:
        self.intrinsics = None
        self.app.changed("calibration")

    # ---- extrinsics ----------------------------------------------------------------------
    def start_extrinsics(self, frames: int = 40) -> dict:
        if not 5 <= frames <= 500:
            raise AppError(f"frames: {frames} is not between 5 and 500")
        self.extrinsics = LiveExtrinsics(self.app.rig, frames)
        self.app.changed("calibration")
        return self.extrinsics.to_json()

    def _need_extrinsics(self) -> LiveExtrinsics:
        if self.extrinsics is None:
            raise AppError("start collecting frames for the camera check first")
        return self.extrinsics

    async def check_extrinsics(self) -> dict:
        step = self._need_extrinsics()
        if step.collecting:
            raise AppError(
                f"still collecting: {len(step.detections)} of {step.frames_wanted} frame sets"
            )
        try:
            await self._run(step.run_check)
            step.error = None
        except ExtrinsicsError as e:
            step.error = str(e)
            raise AppError(str(e)) from None
        finally:
            self.app.changed("calibration")
        return step.to_json()

    async def apply_extrinsics(self) -> dict:
        """Track with the moved cameras re-estimated (the others, and so the world, kept)."""
        step = self._need_extrinsics()
        if step.check is None:
            raise AppError("check the cameras before applying")
        if step.rig is not self.app.rig:
            raise AppError("the rig changed since these frames: check again")
        moved = step.check.moved
        if not moved:
            raise AppError("no camera moved: nothing to apply")
        record = calibration_record(step.check.estimate, "live check")
        calib = dict(step.check.updated_rig.extra.get("calibration", {}), extrinsics=record)
        rig = replace(
            step.check.updated_rig, extra={**step.check.updated_rig.extra, "calibration": calib}
        )
        await self.app.use_rig(rig)
        self.applied.append(f"extrinsics {', '.join(moved)} re-estimated")
        self.extrinsics = None
        self.app.changed("calibration")
        return {"applied": moved}

    def cancel_extrinsics(self) -> None:
        self.extrinsics = None
        self.app.changed("calibration")

    def to_json(self) -> dict:
        return {
            "intrinsics": None if self.intrinsics is None else self.intrinsics.status().to_json(),
            "extrinsics": None if self.extrinsics is None else self.extrinsics.to_json(),
            "applied": list(self.applied),
        }

    def close(self) -> None:
        self.pool.shutdown(wait=False, cancel_futures=True)


def _grey(fs: FrameSet, camera: str) -> Image | None:
    try:
        return fs.gray(camera)
    except (KeyError, ValueError):  # no frame, or a corrupt one: skip this camera
        return None
