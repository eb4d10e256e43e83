"""Browser devices keep one name per page: a second tablet opened with the name of one
that is still sending is refused with a message saying so, instead of the two sharing one
camera (each reset to the other's size, their frames tracked as one camera's)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from navapp.cameras.browser import DEVICE_HELD_S, BrowserCameras, UploadError


def jpeg(width: int, height: int) -> bytes:
    return cv2.imencode(".jpg", np.full((height, width), 128, np.uint8))[1].tobytes()


def test_a_name_in_use_by_another_page_is_refused_until_that_page_goes_quiet() -> None:
    cams = BrowserCameras()
    cams.register("tablet", 640, 360, page="pageA")
    cams.accept("tablet", jpeg(640, 360))
    with pytest.raises(UploadError, match=r"device 'tablet' is in use by another page"):
        cams.register("tablet", 480, 640, page="pageB")
    assert cams.device("tablet").model.width == 640  # the first page's set-up is kept
    cams.register("tablet", 360, 640, page="pageA")  # the same page, rotated: its own
    assert cams.device("tablet").model.width == 360
    cams.last_frame_s["tablet"] -= DEVICE_HELD_S + 1  # that page has stopped sending
    cams.register("tablet", 480, 640, page="pageB")
    assert cams.pages["tablet"] == "pageB"


def test_a_page_id_must_be_a_short_token() -> None:
    with pytest.raises(UploadError, match=r"^page: "):
        BrowserCameras().register("tablet", 640, 360, page="../../etc")


def test_a_device_that_stops_sending_is_said_to_have_stopped() -> None:
    from navapp.cameras.browser import DEVICE_STOPPED_S

    cams = BrowserCameras()
    cams.register("tablet", 640, 360, page="pageA")
    assert [d["state"] for d in cams.states()] == ["waiting"]
    cams.accept("tablet", jpeg(640, 360))
    assert [d["state"] for d in cams.states()] == ["sending"]
    cams.last_frame_s["tablet"] -= DEVICE_STOPPED_S + 1
    (d,) = cams.states()
    assert d["state"] == "stopped" and d["last_frame_age_s"] > DEVICE_STOPPED_S
