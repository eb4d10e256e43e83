"""``/api/cameras``, ``/api/devices``: the rig's camera frames with their overlay (JPEG and
an MJPEG stream), browser cameras' uploads and frames (``service/devices.py``), and the
demo's simulated handheld camera (``/api/sim/handheld.jpg``)."""

from __future__ import annotations

import asyncio
import time
from collections.abc import Awaitable
from typing import Any

import cv2
from aiohttp import web

from navapp.cameras.browser import DeviceBusyError, UnknownDeviceError, UploadError
from navapp.server.service.devices import DeviceHub, annotate_device
from navapp.server.service.errors import AppError, NotFoundError
from navapp.server.service.views import annotate
from navapp.server.web.request import (
    APP_KEY,
    DEVICES_KEY,
    HANDHELD_KEY,
    json_error,
    read_body,
    read_json,
)

STREAM_FPS = 15.0
MAX_UPLOAD_BYTES = 8 * 1024 * 1024


def _camera(request: web.Request) -> Any:
    app = request.app[APP_KEY]
    name = request.match_info["camera"]
    try:
        return app.rig.camera(name)
    except KeyError:
        raise NotFoundError(
            f"unknown camera {name!r} (known: {', '.join(app.rig.camera_names)})"
        ) from None


def _encode_annotated(st: Any, cam: Any, quality: int = 75) -> bytes | None:
    img = st.frameset.bgr(cam.name)
    if img is None:
        return None
    ok, buf = cv2.imencode(".jpg", annotate(st, cam, img), [cv2.IMWRITE_JPEG_QUALITY, quality])
    return buf.tobytes() if ok else None


async def frame_jpeg(request: web.Request) -> web.Response:
    app = request.app[APP_KEY]
    cam = _camera(request)
    st = app.state
    if st is None:
        return json_error(503, "no frame yet")
    data = await asyncio.get_running_loop().run_in_executor(
        app.view_pool, _encode_annotated, st, cam
    )
    if data is None:
        return json_error(503, f"camera {cam.name} has no frame now")
    return web.Response(body=data, content_type="image/jpeg")


async def frame_stream(request: web.Request) -> web.StreamResponse:
    """Annotated frames as multipart MJPEG; a client that stops reading only stalls itself."""
    app = request.app[APP_KEY]
    cam = _camera(request)
    try:
        fps = min(30.0, max(1.0, float(request.query.get("fps", STREAM_FPS))))
    except ValueError:
        raise AppError("fps: expected a number") from None
    resp = web.StreamResponse(headers={"Content-Type": "multipart/x-mixed-replace; boundary=frame"})
    await resp.prepare(request)
    box = app.states.subscribe()
    loop = asyncio.get_running_loop()
    try:
        while True:
            t0 = time.monotonic()
            st = await box.get()
            data = await loop.run_in_executor(app.view_pool, _encode_annotated, st, cam)
            if data is not None:
                head = f"--frame\r\nContent-Type: image/jpeg\r\nContent-Length: {len(data)}\r\n\r\n"
                await resp.write(head.encode() + data + b"\r\n")
                app.latency.add("stream_sent", 1000.0 * (time.monotonic() - st.timestamp_s))
            await asyncio.sleep(max(0.0, 1.0 / fps - (time.monotonic() - t0)))
    except (ConnectionResetError, asyncio.CancelledError, RuntimeError):
        pass
    finally:
        app.states.unsubscribe(box)
    return resp


async def upload_frame(request: web.Request) -> web.Response:
    """A browser camera's frame (JPEG body): tracked on its own thread, answered with the
    device's pose and the overlay for its own view (``service/devices.py``)."""
    app = request.app[APP_KEY]
    hub: DeviceHub = request.app[DEVICES_KEY]
    name = request.match_info["camera"]
    if name in app.rig.camera_names:
        raise AppError(
            f"camera {name} is a fixed camera of the rig and does not take uploads: "
            "set up a browser device (POST /api/devices) and upload to its name"
        )
    data = await read_body(request, MAX_UPLOAD_BYTES, "frame")
    feed = request.app[HANDHELD_KEY]  # the demo's simulated handheld knows its frames' time
    captured_s = None if feed is None else feed.captured_s(name)

    async def answer() -> dict:
        return (await hub.upload(name, data, captured_s)).to_json()

    return await device_answer(answer())


async def device_answer(work: Awaitable[dict], status: int = 200) -> web.Response:
    """A browser device request's JSON answer, its refusals as the API gives them: an
    unknown device 404, a device still busy with its last frame 429, else 400."""
    try:
        out = await work
    except UnknownDeviceError as e:
        raise NotFoundError(str(e)) from None
    except DeviceBusyError as e:
        return json_error(429, str(e))
    except UploadError as e:
        raise AppError(str(e)) from None
    return web.json_response(out, status=status)


async def add_device(request: web.Request) -> web.Response:
    """Set up a browser camera at the resolution its page reports (again after a rotation)."""
    data = await read_json(request)
    hub: DeviceHub = request.app[DEVICES_KEY]
    try:
        dev = hub.register(
            data.get("name"),
            data.get("width"),
            data.get("height"),
            hfov_deg=data.get("hfov_deg"),
            page=data.get("page"),
        )
    except UploadError as e:
        raise AppError(str(e)) from None
    return web.json_response(dev.to_json(), status=201)


async def list_devices(request: web.Request) -> web.Response:
    return web.json_response(request.app[DEVICES_KEY].status())


async def device_frame(request: web.Request) -> web.Response:
    """The device's last frame with its overlay drawn, as the server tracked it."""
    hub: DeviceHub = request.app[DEVICES_KEY]
    name = request.match_info["name"]
    try:
        hub.cameras.device(name)
    except UnknownDeviceError as e:
        raise NotFoundError(str(e)) from None
    view = hub.latest.get(name)
    if view is None:
        raise NotFoundError(f"device {name}: no frame yet")  # as the preview: not a 5xx

    def encode() -> bytes:
        _ok, buf = cv2.imencode(".jpg", annotate_device(view), [cv2.IMWRITE_JPEG_QUALITY, 75])
        return buf.tobytes()

    data = await asyncio.get_running_loop().run_in_executor(request.app[APP_KEY].view_pool, encode)
    return web.Response(body=data, content_type="image/jpeg")


async def sim_handheld_frame(request: web.Request) -> web.Response:
    """The next image of the demo's simulated handheld (``navapp demo --device sim``), the
    scene as at the clip frame the rig tracks now: the device page uploads it as its own."""
    feed = request.app[HANDHELD_KEY]
    if feed is None:
        raise NotFoundError("no simulated handheld: start navapp demo --device sim")
    app = request.app[APP_KEY]
    st = app.state
    frame = 0 if st is None or st.frameset.source_frame is None else st.frameset.source_frame
    pool = request.app[DEVICES_KEY].pool  # the device thread: never the rig's tracking
    captured_s = None if st is None else st.timestamp_s
    loop = asyncio.get_running_loop()
    data = await loop.run_in_executor(pool, feed.jpeg, frame, captured_s)
    return web.Response(body=data, content_type="image/jpeg")
