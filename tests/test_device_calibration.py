"""A browser device's camera calibrated from its page (``service/device_calibration.py``).

The device's frames are a chessboard rendered through known intrinsics with lens
distortion (``tests/test_intrinsics.ChessboardCamera``), uploaded as JPEG through the
device hub as the page uploads them. The calibration must recover the focal length to
1 % and the principal point to 2 px, swap the device's tracker, and be taken up again
by a device of that name in a restarted app on the same session folder.
"""

from __future__ import annotations

import asyncio
import json

import cv2
import numpy as np
import pytest

from navapp.anatomy import Anatomy
from navapp.calibration.intrinsics import load_intrinsics
from navapp.cameras.browser import UploadError
from navapp.cameras.webcam import WebcamSource
from navapp.config import rig_from_dict
from navapp.server.service.app import NavApp
from navapp.server.service.device_calibration import READY_VIEWS
from navapp.server.service.devices import DeviceHub, is_calibrated
from navapp.server.service.errors import AppError
from tests.conftest import RIG_DICT
from tests.test_intrinsics import K_TRUE, ChessboardCamera, H, W


@pytest.fixture(scope="module")
def anatomy() -> Anatomy:
    return Anatomy.load_template()


def _jpeg(grey: np.ndarray) -> bytes:
    bgr = cv2.cvtColor(grey, cv2.COLOR_GRAY2BGR)  # a browser's canvas JPEG is colour
    return cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, 92])[1].tobytes()


@pytest.fixture(scope="module")
def board_frames() -> list[bytes]:
    """40 frames of the board held at random places and tilts before the device."""
    camera, rng = ChessboardCamera(), np.random.default_rng(5)
    return [_jpeg(camera.render(*camera.pose(rng, 45, 0.75), rng)) for _ in range(40)]


def _hub(anatomy: Anatomy, session_dir) -> DeviceHub:
    """A device hub on an app whose rig cameras never start: only the devices run."""
    app = NavApp(WebcamSource(rig_from_dict(RIG_DICT), []), anatomy, session_dir=session_dir)
    return DeviceHub(app)


def _close(hub: DeviceHub) -> None:
    hub.close()
    hub.app.calibration.close()
    hub.app.request_pool.shutdown()
    hub.app.session.close()


def test_device_calibration_recovers_the_camera_and_is_remembered(
    anatomy, board_frames, tmp_path
) -> None:
    session = tmp_path / "session"
    hub = _hub(anatomy, session)

    async def calibrate() -> dict:
        hub.register("phone", W, H)
        assert not is_calibrated(hub.cameras.device("phone"))
        st = await hub.calibration.start("phone")
        assert st["board"].startswith("chessboard 9x6") and "--square-mm 25" in st["print"]
        for data in board_frames:
            st = await hub.calibration.frame("phone", data)
        assert st["frames_with_board"] == len(board_frames) and st["ready"], st
        assert st["coverage"] > 0.5 and st["corners_px"] is not None
        assert len(st["cells"]) == st["grid"][1] and len(st["cells"][0]) == st["grid"][0]
        st = await hub.calibration.calibrate("phone")
        old_tracker = hub.trackers["phone"]
        out = await hub.calibration.accept("phone")
        assert hub.trackers["phone"] is not old_tracker
        return st | {"accepted": out}

    try:
        st = asyncio.run(calibrate())
        r = st["result"]
        print("device calibration:", *r["lines"], sep="\n  ")
        assert abs(r["fx"] / K_TRUE[0, 0] - 1) < 0.01 and abs(r["fy"] / K_TRUE[1, 1] - 1) < 0.01
        assert abs(r["cx"] - K_TRUE[0, 2]) < 2 and abs(r["cy"] - K_TRUE[1, 2]) < 2
        assert r["rms_px"] < 0.5
        dev = hub.cameras.device("phone")
        assert is_calibrated(dev) and st["accepted"]["camera"]["calibrated"]
        K = dev.model.K
        assert np.allclose(K, hub.trackers["phone"].tracker.rig.camera("phone").K)
        assert abs(K[0, 0] - r["fx"]) < 1e-9
        path = session / "calibrations" / f"device-phone-{W}x{H}.yml"
        assert np.allclose(load_intrinsics(path, expected_size=(W, H)).K, K)
        records = [json.loads(line) for line in (session / "session.jsonl").read_text().split()]
        rec = [x for x in records if x["kind"] == "device_calibration"]
        assert len(rec) == 1 and rec[0]["data"]["file"] == path.name
        assert hub.status()["phone"]["calibrated"] and not hub.status()["phone"]["calibrating"]
        # The same run: the page set up again (a reload) is calibrated at once.
        assert is_calibrated(hub.register("phone", W, H))
    finally:
        _close(hub)

    again = _hub(anatomy, session)  # a restart on the same session folder
    try:
        dev = again.register("phone", W, H)
        assert is_calibrated(dev) and np.allclose(dev.model.K, K)
        assert np.allclose(again.trackers["phone"].tracker.rig.camera("phone").K, K)
        # Half the size, same aspect: the same field of view, K scaled.
        half = again.register("phone", W // 2, H // 2)
        assert is_calibrated(half) and "scaled from 640x480" in half.intrinsics
        assert np.isclose(half.model.K[0, 0], K[0, 0] / 2)
        assert np.isclose(half.model.K[0, 2], (K[0, 2] + 0.5) / 2 - 0.5)
        # Turned to portrait: another shape, so uncalibrated, and it says at which size it is.
        tall = again.register("phone", H, W)
        assert not is_calibrated(tall) and "calibrated at 640x480 only" in tall.intrinsics
        assert not again.app.errors, list(again.app.errors)
    finally:
        _close(again)

    path.write_text(path.read_text().replace("avg_reprojection_error", "avg_reprojection_err"))
    edited = _hub(anatomy, session)  # a file changed behind the journal's back is not used
    try:
        assert not is_calibrated(edited.register("phone", W, H))
        assert any("changed since it was journalled" in e for e in edited.app.errors)
    finally:
        _close(edited)


def test_device_calibration_bad_input_gets_one_line_answers(
    anatomy, board_frames, tmp_path
) -> None:
    hub = _hub(anatomy, tmp_path / "session")
    blank = _jpeg(np.full((H, W), 128, np.uint8))

    async def scenario() -> None:
        hub.register("tab", W, H)
        with pytest.raises(AppError, match="no calibration running: start one first"):
            await hub.calibration.frame("tab", board_frames[0])
        await hub.calibration.start("tab")
        for _ in range(5):  # no board in view: said after a few frames
            st = await hub.calibration.frame("tab", blank)
        assert st["frames_with_board"] == 0 and st["corners_px"] is None
        assert st["hint"].startswith("board not found in the last 5 frames")
        for data in board_frames[:4]:
            st = await hub.calibration.frame("tab", data)
        assert st["hint"] is None and not st["ready"]
        with pytest.raises(AppError, match=rf"views kept, {READY_VIEWS} needed"):
            await hub.calibration.calibrate("tab")
        with pytest.raises(AppError, match="calibrate before accepting"):
            await hub.calibration.accept("tab")
        with pytest.raises(UploadError, match="frame is 320x240"):
            await hub.calibration.frame("tab", _jpeg(np.full((240, 320), 128, np.uint8)))
        hub.register("tab", H, W)  # turned to portrait mid-calibration
        with pytest.raises(AppError, match=r"changed from 640x480 to 480x640 .* views were"):
            await hub.calibration.frame("tab", blank)
        assert not is_calibrated(hub.cameras.device("tab"))

    try:
        asyncio.run(scenario())
    finally:
        _close(hub)
