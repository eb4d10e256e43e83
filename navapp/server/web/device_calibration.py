"""``/api/devices/{name}/calibration``: a browser device's camera calibrated from its own
page (``service/device_calibration.py``): start, frames (JPEG bodies), calibrate, accept,
cancel, and the capture's state."""

from __future__ import annotations

from aiohttp import web

from navapp.calibration.boards import DEFAULT_BOARD
from navapp.cameras.browser import UnknownDeviceError, UploadError
from navapp.server.service.device_calibration import CalibrationBusyError
from navapp.server.service.devices import DeviceHub
from navapp.server.service.errors import AppError, NotFoundError
from navapp.server.web.calibration import board_from_json
from navapp.server.web.cameras import MAX_UPLOAD_BYTES
from navapp.server.web.request import DEVICES_KEY, json_error, read_body, read_json

ACTIONS = ("start", "frame", "calibrate", "accept", "cancel")


async def device_calibration(request: web.Request) -> web.Response:
    """GET: the capture's state; POST ``.../{action}``: one of ``ACTIONS``."""
    hub: DeviceHub = request.app[DEVICES_KEY]
    steps = hub.calibration
    name = request.match_info["name"]
    action = request.match_info.get("action")
    try:
        if request.method == "GET":
            return web.json_response(steps.status(name))
        if action == "frame":
            data = await read_body(request, MAX_UPLOAD_BYTES, "frame")
            return web.json_response(await steps.frame(name, data))
        if action not in ACTIONS:
            raise NotFoundError(f"unknown calibration action {action!r} ({', '.join(ACTIONS)})")
        body = await read_json(request)
        if action == "start":
            spec = board_from_json(body) if "cols" in body else DEFAULT_BOARD
            return web.json_response(await steps.start(name, spec), status=201)
        if action == "calibrate":
            return web.json_response(await steps.calibrate(name))
        if action == "accept":
            return web.json_response(await steps.accept(name))
        return web.json_response(steps.cancel(name))
    except UnknownDeviceError as e:
        raise NotFoundError(str(e)) from None
    except CalibrationBusyError as e:
        return json_error(429, str(e))
    except UploadError as e:
        raise AppError(str(e)) from None
