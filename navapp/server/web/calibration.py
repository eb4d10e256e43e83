"""``/api/calibration``: the lens (intrinsics) and camera-pose (extrinsics) steps of the
running app (``service/calibrate.py``), and the intrinsics capture's coverage view."""

from __future__ import annotations

import asyncio

import numpy as np
import simplejpeg
from aiohttp import web

from navapp.calibration.boards import BoardError, BoardSpec
from navapp.calibration.intrinsics import DEFAULT_MAX_VIEWS
from navapp.server.service.errors import AppError, NotFoundError
from navapp.server.web.request import APP_KEY, is_number, read_json, shown

MAX_BOARD_SIDE = 50  # corners (chessboard) or squares (ChArUco) across: printable boards have < 20


def board_from_json(data: dict) -> BoardSpec:
    """A board from a request: ``board`` (chessboard, charuco), ``cols``, ``rows``,
    ``square_m``; ChArUco also ``marker_m``, optional ``dictionary`` and ``legacy``."""
    kind = data.get("board", "chessboard")
    if not isinstance(kind, str):
        raise AppError("board: expected 'chessboard' or 'charuco'")
    ints = {}
    for key in ("cols", "rows"):
        v = data.get(key)
        if not isinstance(v, int) or isinstance(v, bool) or not 2 <= v <= MAX_BOARD_SIDE:
            raise AppError(f"{key}: expected a whole number 2-{MAX_BOARD_SIDE}, got {shown(v, 40)}")
        ints[key] = v
    nums = {}
    for key in ("square_m", "marker_m"):
        v = data.get(key)
        if v is None and key == "marker_m":
            continue
        if not is_number(v):
            raise AppError(f"{key}: expected a size in metres, got {shown(v, 40)}")
        nums[key] = float(v)
    extra = {}
    if "dictionary" in data:
        if not isinstance(data["dictionary"], str):
            raise AppError("dictionary: expected an ArUco dictionary name such as DICT_6X6_250")
        extra["dictionary"] = data["dictionary"]
    if "legacy" in data:
        extra["legacy"] = bool(data["legacy"])
    try:
        return BoardSpec(
            kind, ints["cols"], ints["rows"], nums["square_m"], nums.get("marker_m"), **extra
        )
    except BoardError as e:
        raise AppError(str(e).replace("--", "").replace("-m", "_m")) from None


async def calibration(request: web.Request) -> web.Response:
    """The calibration steps: ``/api/calibration/{intrinsics|extrinsics}/{action}``."""
    app = request.app[APP_KEY]
    steps = app.calibration
    if request.method == "GET":
        return web.json_response(steps.to_json())
    kind, action = request.match_info["kind"], request.match_info["action"]
    data = await read_json(request)
    if kind == "intrinsics":
        if action == "start":
            camera = data.get("camera")
            if not isinstance(camera, str):
                raise AppError("camera: expected a camera name of the rig")
            max_views = data.get("max_views", DEFAULT_MAX_VIEWS)
            if not isinstance(max_views, int) or isinstance(max_views, bool):
                raise AppError(
                    f"max_views: expected a whole number 3-200, got {shown(max_views, 40)}"
                )
            if not 3 <= max_views <= 200:
                raise AppError(f"max_views: expected a whole number 3-200, got {max_views}")
            st = await steps.begin_intrinsics(camera, board_from_json(data), max_views)
            return web.json_response(st.to_json(), status=201)
        if action == "calibrate":
            return web.json_response((await steps.calibrate_intrinsics()).to_json())
        if action == "apply":
            return web.json_response(await steps.apply_intrinsics())
        if action == "cancel":
            steps.cancel_intrinsics()
            return web.json_response(steps.to_json())
    elif kind == "extrinsics":
        if action == "start":
            frames = data.get("frames", 40)
            if not isinstance(frames, int) or isinstance(frames, bool):
                raise AppError(f"frames: expected a whole number, got {shown(frames, 40)}")
            return web.json_response(steps.start_extrinsics(frames), status=201)
        if action == "check":
            return web.json_response(await steps.check_extrinsics())
        if action == "apply":
            return web.json_response(await steps.apply_extrinsics())
        if action == "cancel":
            steps.cancel_extrinsics()
            return web.json_response(steps.to_json())
    else:
        raise NotFoundError(f"unknown calibration {kind!r} (intrinsics, extrinsics)")
    raise NotFoundError(f"unknown {kind} action {action!r} (start, calibrate/check, apply, cancel)")


async def calibration_preview(request: web.Request) -> web.Response:
    """The intrinsics capture's coverage view: live frame, covered cells, corners."""
    app = request.app[APP_KEY]
    step = app.calibration.intrinsics
    if step is None:
        raise NotFoundError("no intrinsics capture is running")

    def encode() -> bytes | None:
        rgb = step.preview()
        if rgb is None:
            return None
        return simplejpeg.encode_jpeg(np.ascontiguousarray(rgb), quality=80, colorspace="RGB")

    data = await asyncio.get_running_loop().run_in_executor(app.view_pool, encode)
    if data is None:
        raise NotFoundError(f"{step.camera.name}: no frame yet")
    return web.Response(body=data, content_type="image/jpeg")
