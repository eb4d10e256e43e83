"""Calibrating a browser device's camera from its own page (docs/design.md, *The device
page*).

The page shows its camera the printed board (``boards.DEFAULT_BOARD`` unless the start
names another) and uploads its frames here instead of to tracking. Each device has its
own ``LiveIntrinsics``, the collector of the rig's live calibration, so the view
selection and the OpenCV calibration are those of ``navapp calibrate intrinsics``. The
board is looked for on the devices' thread and the calibration solved on the app's
calibration thread: neither is the rig's tracking thread, nor the app's loop.

Accepting a result swaps the device's intrinsics (its tracker is rebuilt with them),
writes the calibration into the session folder (``calibrations/device-<name>-<W>x<H>.yml``,
atomically) and journals it (``device_calibration``), so a device of that name that
registers again at that resolution, in this run or after a restart, is calibrated
(``BrowserCameras.remember``, which also says what another resolution gets).
"""

from __future__ import annotations

import asyncio
import hashlib
from pathlib import Path
from typing import Any

from navapp.calibration.boards import DEFAULT_BOARD, BoardSpec
from navapp.calibration.intrinsics import (
    BoardDetector,
    CalibrationError,
    load_intrinsics,
    save_calibration,
)
from navapp.cameras.browser import UploadError
from navapp.frames import FrameError
from navapp.server.service.calibrate import LiveIntrinsics
from navapp.server.service.errors import AppError
from navapp.session.journal import CALIBRATIONS

READY_VIEWS = 12  # views kept before "Calibrate" is offered: 10-30 are best, 6 the minimum
NO_BOARD_FRAMES = 5  # frames in a row without the board before the page says so


def calibration_file(folder: Path, name: str, size: tuple[int, int]) -> Path:
    return folder / CALIBRATIONS / f"device-{name}-{size[0]}x{size[1]}.yml"


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def _save(result: Any, path: Path) -> str:
    """Write the calibration (a worker thread) and give the checksum the journal keeps."""
    save_calibration(result, path)
    return _sha256(path)


class DeviceCalibrations:
    """The calibration captures of a ``DeviceHub``'s devices, one per device at a time."""

    def __init__(self, hub: Any) -> None:
        self.hub = hub
        self.app = hub.app
        self.steps: dict[str, LiveIntrinsics] = {}
        self.dropped: dict[str, str] = {}  # why a device's capture ended without a result
        self._misses: dict[str, int] = {}  # frames in a row without the board
        self._busy: set[str] = set()

    def restore(self) -> None:
        """Take up the calibrations the session journal holds (at start)."""
        folder = self.app.session.folder
        if folder is None:  # a journal in memory: nothing from before this run
            return
        for d in self.app.session.state.device_calibrations.values():
            path = folder / CALIBRATIONS / d["file"]
            size = (int(d["width"]), int(d["height"]))
            try:
                if _sha256(path) != d["sha256"]:
                    raise CalibrationError(f"{path}: changed since it was journalled")
                cal = load_intrinsics(path, expected_size=size)
            except (CalibrationError, OSError) as e:
                why = e if isinstance(e, CalibrationError) else f"{path}: {e.strerror}"
                self.app.errors.append(f"device {d['name']}: calibration not used ({why})")
                continue
            self.hub.cameras.remember(str(d["name"]), cal, str(path))

    def _step(self, name: str) -> LiveIntrinsics:
        self.hub.cameras.device(name)  # an unknown device is refused first
        step = self.steps.get(name)
        if step is None:
            why = self.dropped.get(name)
            raise AppError(why or f"device {name!r}: no calibration running: start one first")
        return step

    async def start(self, name: str, spec: BoardSpec = DEFAULT_BOARD) -> dict:
        """A new capture for the device at the size it is set up for now."""
        dev = self.hub.cameras.device(name)
        loop = asyncio.get_running_loop()
        detector = await loop.run_in_executor(self.hub.pool, BoardDetector, spec)
        self.steps[name] = LiveIntrinsics(dev.model, spec, detector=detector)
        self.dropped.pop(name, None)
        self._misses[name] = 0
        return self.status(name)

    def registered(self, name: str, width: int, height: int) -> None:
        """The device was set up again: a capture at another size cannot go on."""
        step = self.steps.get(name)
        if step is None or step.image_size == (width, height):
            return
        w, h = step.image_size
        del self.steps[name]
        self.dropped[name] = (
            f"device {name!r}: the camera changed from {w}x{h} to {width}x{height} during the "
            f"calibration and its {len(step.kept)} views were dropped: hold the device in one "
            "orientation and start again"
        )

    async def frame(self, name: str, data: bytes) -> dict:
        """Look for the board in one uploaded frame (the devices' thread)."""
        step = self._step(name)
        frame = self.hub.cameras.accept(name, data)  # a frame of another size: UploadError
        if not step.capturing:
            return self.status(name)
        before = step.frames_with_board  # only this device's one frame in flight moves it
        kept = await self.hub.one_at_a_time(
            self._busy, name, "looked at", _offer, step, frame, f"{name}#{step.frames_seen:06d}"
        )
        found = step.frames_with_board > before
        self._misses[name] = 0 if found else self._misses.get(name, 0) + 1
        return self.status(name) | {"kept": kept}

    async def calibrate(self, name: str) -> dict:
        step = self._step(name)
        n = len(step.kept)
        if n < READY_VIEWS:
            raise AppError(
                f"device {name!r}: {n} views kept, {READY_VIEWS} needed: show the board at "
                "new places (the cells not yet green) and tilts first"
            )
        step.capturing = False
        try:
            await asyncio.get_running_loop().run_in_executor(
                self.app.calibration.pool, step.calibrate
            )
        except CalibrationError as e:
            step.capturing = True  # more views may yet do: the capture goes on
            raise AppError(f"device {name!r}: calibration failed: {e}") from None
        return self.status(name)

    async def accept(self, name: str) -> dict:
        """Track the device with the result from its next frame on, and remember it."""
        step = self._step(name)
        if step.result is None:
            raise AppError(f"device {name!r}: calibrate before accepting")
        size = step.image_size  # ``registered`` ends a capture whose device changed size
        path = calibration_file(self.app.scratch_folder(), name, size)
        path.parent.mkdir(parents=True, exist_ok=True)
        loop = asyncio.get_running_loop()
        try:
            sha256 = await loop.run_in_executor(self.app.request_pool, _save, step.result, path)
        except CalibrationError as e:
            raise AppError(str(e)) from None
        intr = step.result.intrinsics
        self.app.session.device_calibration(name, size, path, sha256, intr.rms_px)
        dev = self.hub.use_calibration(name, intr, str(path))
        del self.steps[name]
        return {"accepted": name, "file": str(path), "camera": dev.to_json() | {"calibrated": True}}

    def cancel(self, name: str) -> dict:
        self.hub.cameras.device(name)
        self.steps.pop(name, None)
        self.dropped.pop(name, None)
        return {"device": name, "calibrating": False}

    def status(self, name: str) -> dict:
        """What the device page shows of its capture (and ``/api/status``)."""
        step = self._step(name)
        st = step.status()
        r = step.result
        result = None
        if r is not None:
            K = r.intrinsics.K
            result = {
                "rms_px": r.intrinsics.rms_px,
                "fx": float(K[0, 0]),
                "fy": float(K[1, 1]),
                "cx": float(K[0, 2]),
                "cy": float(K[1, 2]),
                "dist": r.intrinsics.dist.tolist(),
                "views": len(r.views),
                "warnings": list(r.warnings),
                "lines": r.summary_lines(),
            }
        misses = self._misses.get(name, 0)
        hint = None
        if step.capturing and misses >= NO_BOARD_FRAMES:
            hint = (
                f"board not found in the last {misses} frames: show the whole printed board "
                f"({step.spec.describe()}), flat and well lit"
            )
        return st.to_json() | {
            "device": name,
            "width": step.camera.width,
            "height": step.camera.height,
            "print": f"navapp print-board {step.spec.cli_args()} --out board.pdf",
            "views_needed": READY_VIEWS,
            "ready": st.views_kept >= READY_VIEWS,
            "hint": hint,
            "result": result,
            **step.coverage_cells(),
        }


def _offer(step: LiveIntrinsics, frame: Any, name: str) -> bool:
    """Decode and look (a worker thread); a corrupt frame is the device's error."""
    try:
        grey = frame.gray("body")
    except FrameError as e:
        raise UploadError(str(e)) from None
    return step.offer(name, grey)
