"""``/api/devices/{name}/calibration``: a browser device's camera calibrated from its own
page (``service/device_calibration.py``): start, frames (JPEG bodies), calibrate, accept,
cancel, and the capture's state."""

from __future__ import annotations

from aiohttp import web

from navapp.calibration.boards import DEFAULT_BOARD
from navapp.server.service.devices import DeviceHub
from navapp.server.service.errors import NotFoundError
from navapp.server.web.calibration import board_from_json
from navapp.server.web.cameras import MAX_UPLOAD_BYTES, device_answer
from navapp.server.web.request import DEVICES_KEY, read_body, read_json

ACTIONS = ("start", "frame", "calibrate", "accept", "cancel")


async def device_calibration(request: web.Request) -> web.Response:
    """GET: the capture's state; POST ``.../{action}``: one of ``ACTIONS``."""
    hub: DeviceHub = request.app[DEVICES_KEY]
    steps = hub.calibration
    name = request.match_info["name"]
    action = request.match_info.get("action")
    if action is not None and action not in ACTIONS:
        raise NotFoundError(f"unknown calibration action {action!r} ({', '.join(ACTIONS)})")

    async def act() -> dict:
        if request.method == "GET":
            return steps.status(name)
        if action == "frame":
            return await steps.frame(name, await read_body(request, MAX_UPLOAD_BYTES, "frame"))
        body = await read_json(request)
        if action == "start":
            return await steps.start(name, board_from_json(body) if body else DEFAULT_BOARD)
        if action == "calibrate":
            return await steps.calibrate(name)
        if action == "accept":
            return await steps.accept(name)
        return steps.cancel(name)

    return await device_answer(act(), status=201 if action == "start" else 200)
