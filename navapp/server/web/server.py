"""aiohttp, the one front door: static pages, the JSON API, frame streams, and viser.

viser listens on a private Unix socket with a secret (``viser_seal.py``); this server
proxies its page and websocket under ``/viser/`` so one port carries TLS, the Host and
Origin checks and the access token (``guard.py``: who may talk to the front door).
Bad input gets a 4xx JSON answer ``{"error": ...}``; nothing a request does can stop
tracking (handlers only touch app state on the app's loop, never block it).
"""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import io
import json
import math
import re
import secrets
import ssl
import subprocess
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import aiohttp
import cv2
import numpy as np
import segno
import simplejpeg
from aiohttp import web

from navapp import session as session_io
from navapp.calibration.boards import BoardError, BoardSpec
from navapp.calibration.intrinsics import DEFAULT_MAX_VIEWS
from navapp.cameras.browser import UnknownDeviceError, UploadError
from navapp.netaddr import lan_address
from navapp.server.scene.view import VIEWER_KEY_RE, VIEWER_PATH, SceneView
from navapp.server.service.app import AppError, NavApp, NotFoundError, checked_text
from navapp.server.service.devices import DeviceBusyError, DeviceHub, annotate_device
from navapp.server.service.views import annotate
from navapp.server.web.guard import DoorPolicy, guard_middleware
from navapp.server.web.live_channel import live_socket

STATIC_DIR = Path(__file__).resolve().parents[3] / "static"
SCENE_URL = "http://viser"  # the host is a placeholder: the connector's Unix socket decides
STREAM_FPS = 15.0
MAX_JSON_BYTES = 64 * 1024
MAX_UPLOAD_BYTES = 8 * 1024 * 1024
MAX_CSV_BYTES = 2 * 1024 * 1024
MAX_BOARD_SIDE = 50  # corners (chessboard) or squares (ChArUco) across: printable boards have < 20

APP_KEY = web.AppKey("navapp", NavApp)
SCENE_KEY = web.AppKey("scene", SceneView)
HTTP_KEY = web.AppKey("http", aiohttp.ClientSession)
DEVICES_KEY = web.AppKey("devices", DeviceHub)
POLICY_KEY = web.AppKey("policy", DoorPolicy)
URL_KEY = web.AppKey("url", object)  # () -> the link to open, token included


def new_token() -> str:
    return secrets.token_urlsafe(18)


def _json_error(status: int, message: str) -> web.Response:
    return web.json_response({"error": message}, status=status)


@web.middleware
async def errors_middleware(request: web.Request, handler: Any) -> web.StreamResponse:
    try:
        return await handler(request)
    except NotFoundError as e:
        return _json_error(404, str(e))
    except AppError as e:
        return _json_error(400, str(e))
    except web.HTTPException:
        raise
    except (asyncio.CancelledError, ConnectionResetError):
        raise
    except Exception as e:
        request.app[APP_KEY].errors.append(f"{request.method} {request.path}: {e!r}")
        return _json_error(500, f"internal error: {type(e).__name__}")


def _harden(headers: Any) -> None:
    headers.setdefault("X-Content-Type-Options", "nosniff")
    headers.setdefault("Content-Security-Policy", "frame-ancestors 'self'")
    # Other sites may not embed our images or frames, nor learn our addresses (tokens).
    headers.setdefault("Cross-Origin-Resource-Policy", "same-origin")
    headers.setdefault("Referrer-Policy", "no-referrer")
    headers.setdefault("Cache-Control", "no-store")


@web.middleware
async def headers_middleware(request: web.Request, handler: Any) -> web.StreamResponse:
    try:
        resp = await handler(request)
    except web.HTTPException as e:  # redirects and 415s carry the same headers
        _harden(e.headers)
        raise
    if not resp.prepared:
        _harden(resp.headers)
    return resp


MAX_JSON_DEPTH = 32
MAX_NUMBER_CHARS = 40  # longer numbers fit no field; they are kept as inf and refused by it
_JSON_TOKENS = re.compile(rb'"(?:[^"\\]|\\.)*"|[\[\]{}]')


async def read_body(request: web.Request, limit: int, what: str) -> bytes:
    """The body, at most ``limit`` bytes, chunked or not (a chunked body has no length)."""
    too_big = f"{what}: larger than {limit} bytes"
    if request.content_length is not None and request.content_length > limit:
        raise AppError(too_big)
    chunks, n = [], 0
    async for chunk in request.content.iter_any():
        n += len(chunk)
        if n > limit:
            raise AppError(too_big)
        chunks.append(chunk)
    return b"".join(chunks)


class OversizedNumber(float):
    """A JSON number with more digits than any field takes: parsed as inf (so every
    field's check refuses it) but shown by its length, not as a 5000-digit echo."""

    digits: int

    def __new__(cls, text: str) -> OversizedNumber:
        obj = super().__new__(cls, math.inf)
        obj.digits = len(text)
        return obj

    def __repr__(self) -> str:
        return f"<a number of {self.digits} characters>"


def _json_number(kind: type) -> Callable[[str], Any]:
    def parse(text: str) -> Any:
        return kind(text) if len(text) <= MAX_NUMBER_CHARS else OversizedNumber(text)

    return parse


def json_depth(raw: bytes) -> int:
    """How deep the brackets of a JSON text nest (strings skipped); cheap, no recursion."""
    depth = deepest = 0
    for m in _JSON_TOKENS.finditer(raw):
        tok = m.group()
        if tok in (b"[", b"{"):
            depth += 1
            deepest = max(deepest, depth)
        elif tok in (b"]", b"}"):
            depth -= 1
    return deepest


def parse_json_object(raw: bytes) -> dict:
    """A JSON object from bytes, or an ``AppError`` naming the body and what is wrong."""
    if json_depth(raw) > MAX_JSON_DEPTH:
        raise AppError(f"body: JSON nested deeper than {MAX_JSON_DEPTH} levels")
    try:
        data = json.loads(raw, parse_int=_json_number(int), parse_float=_json_number(float))
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise AppError(f"body: malformed JSON: {e}") from None
    except (ValueError, RecursionError) as e:
        raise AppError(f"body: malformed JSON: {e!s:.80}") from None
    if not isinstance(data, dict):
        raise AppError("body: expected a JSON object")
    return data


async def read_json(request: web.Request) -> dict:
    """The request body as a JSON object: at most ``MAX_JSON_BYTES`` however it is sent,
    ``application/json`` when not empty (415 otherwise), else a clear 400."""
    raw = await read_body(request, MAX_JSON_BYTES, "body")
    if not raw.strip():
        return {}
    if request.content_type != "application/json":
        msg = f"body: expected Content-Type application/json, got {request.content_type:.60}"
        raise web.HTTPUnsupportedMediaType(
            text=json.dumps({"error": msg}), content_type="application/json"
        )
    return parse_json_object(raw)


def _number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def _vec3(data: dict, key: str) -> np.ndarray:
    """Three finite JSON numbers (not strings, not booleans) as a float array."""
    v = data.get(key)
    if not isinstance(v, list) or len(v) != 3 or not all(_number(x) for x in v):
        raise AppError(f"{key}: expected 3 finite numbers, got {_show(v)}")
    return np.array(v, dtype=float)


def _show(v: Any, n: int = 60) -> str:
    """A value for an error message, cut short (a field may hold 64 kB)."""
    text = repr(v)
    return text if len(text) <= n else text[: n - 3] + "..."


# ---- handlers --------------------------------------------------------------------------
def _page(name: str) -> Any:
    async def handler(request: web.Request) -> web.StreamResponse:
        return web.FileResponse(STATIC_DIR / name)

    return handler


async def status(request: web.Request) -> web.Response:
    app = request.app[APP_KEY]
    scene = request.app[SCENE_KEY]
    out = app.status_json()
    out["front_door"] = request.app[POLICY_KEY].to_json()
    out["viewers"] = {
        str(k): {"view": v.mode, "last_ar_frame": v.sent.get("ar", {}).get("frame")}
        for k, v in scene.views.items()
    }
    return web.json_response(out)


async def live(request: web.Request) -> web.StreamResponse:
    """The push channel of every frame's guidance and the app's events (docs/live.md)."""
    if not web.WebSocketResponse().can_prepare(request).ok:
        raise AppError("/api/live: a websocket only (docs/live.md); open it with new WebSocket()")
    return await live_socket(request, request.app[APP_KEY])


async def list_targets(request: web.Request) -> web.Response:
    return web.json_response(request.app[APP_KEY].targets_json())


async def add_target(request: web.Request) -> web.Response:
    app = request.app[APP_KEY]
    data = await read_json(request)
    name = data.get("name")
    if name is not None and not isinstance(name, str):
        raise AppError("name: expected a string")
    if "label" in data:
        if not isinstance(data["label"], str):
            raise AppError("label: expected a string such as 'C3'")
        tid = app.add_target_label(data["label"], name)
    elif "point_mri" in data:
        tid = app.add_target_mri(_vec3(data, "point_mri"), name)
    elif "ray_origin" in data:
        tid = app.add_target_ray(_vec3(data, "ray_origin"), _vec3(data, "ray_direction"), name)
    else:
        raise AppError("give one of: label, point_mri, or ray_origin with ray_direction")
    if data.get("active") is True:
        app.set_active(tid)
    return web.json_response({"id": tid, **app.targets[tid].to_json()}, status=201)


def _name_field(data: dict) -> str | None:
    """The request's ``name``, checked before anything changes (None when absent)."""
    name = data.get("name")
    if name is None:
        return None
    if not isinstance(name, str):
        raise AppError("name: expected a string")
    checked_text(name.strip(), "name")
    return name


async def change_target(request: web.Request) -> web.Response:
    """PATCH: ``name``, ``thresholds`` (any of its fields, or null for the defaults) and
    ``active: true``; all are checked before any is applied."""
    app = request.app[APP_KEY]
    tid = request.match_info["tid"]
    data = await read_json(request)
    app.get_target(tid)
    name = _name_field(data)
    if name is not None and not name.strip():
        raise AppError("name: a target name cannot be empty")
    if "thresholds" in data:
        app.set_thresholds(tid, data["thresholds"])  # checked in full before it is applied
    if name is not None:
        app.rename_target(tid, name)
    if data.get("active") is True:
        app.set_active(tid)
    return web.json_response({"id": tid, **app.targets[tid].to_json()})


async def pending_target(request: web.Request) -> web.Response:
    """GET: the pending target (or null). POST: make or replace it (``point_mri``, or
    ``ray_origin`` with ``ray_direction``), or adjust it (``nudge_mm``: MRI frame, mm)."""
    app = request.app[APP_KEY]
    if request.method == "POST":
        data = await read_json(request)
        if "nudge_mm" in data:
            app.nudge_pending(_vec3(data, "nudge_mm") * 1e-3)
        elif "point_mri" in data:
            app.propose_target_mri(_vec3(data, "point_mri"))
        elif "ray_origin" in data:
            app.propose_target_ray(_vec3(data, "ray_origin"), _vec3(data, "ray_direction"))
        else:
            raise AppError("give one of: point_mri, ray_origin with ray_direction, or nudge_mm")
        return web.json_response({"pending": app.pending_json()}, status=201)
    return web.json_response({"pending": app.pending_json()})


async def pending_action(request: web.Request) -> web.Response:
    """``confirm`` (optional ``name``; the target is not made active) or ``cancel``."""
    app = request.app[APP_KEY]
    action = request.match_info["action"]
    data = await read_json(request)
    if action == "confirm":
        tid = app.confirm_pending(_name_field(data))
        return web.json_response({"id": tid, **app.targets[tid].to_json()}, status=201)
    if action == "cancel":
        app.cancel_pending()
        return web.json_response({"pending": None})
    raise NotFoundError(f"unknown pending action {action!r:.40} (confirm, cancel)")


async def undo_target_change(request: web.Request) -> web.Response:
    """Undo the last rename, delete or thresholds edit."""
    await read_json(request)
    return web.json_response(request.app[APP_KEY].undo())


async def delete_target(request: web.Request) -> web.Response:
    request.app[APP_KEY].delete_target(request.match_info["tid"])
    return web.json_response({"deleted": request.match_info["tid"]})


async def set_active(request: web.Request) -> web.Response:
    data = await read_json(request)
    tid = data.get("id")
    if tid is not None and not isinstance(tid, str):
        raise AppError("id: expected a target id string or null")
    request.app[APP_KEY].set_active(tid)
    return web.json_response({"active": tid})


async def pulse(request: web.Request) -> web.Response:
    data = await read_json(request)
    label = data.get("label", "")
    if not isinstance(label, str):
        raise AppError("label: expected a string")
    ev = request.app[APP_KEY].log_pulse(label)
    return web.json_response(ev.to_json(), status=201)


async def pulses(request: web.Request) -> web.Response:
    return web.json_response([p.to_json() for p in request.app[APP_KEY].pulses])


async def registration(request: web.Request) -> web.Response:
    app = request.app[APP_KEY]
    action = request.match_info.get("action")
    if request.method == "GET":
        return web.json_response(app.registration.to_json())
    data = await read_json(request)
    if action == "fiducial":
        name = data.get("name")
        if not isinstance(name, str):
            raise AppError("name: expected a fiducial name (nasion, lpa, rpa)")
        app.digitize_fiducial(name)
    elif action == "scalp":
        app.collect_scalp_point()
    elif action == "compute":
        await app.compute_registration()
    elif action == "accept":
        app.accept_registration()
    elif action == "clear":
        app.clear_points()
    else:
        raise NotFoundError(f"unknown registration action {action!r}")
    return web.json_response(app.registration.to_json())


async def session_export(request: web.Request) -> web.Response:
    app = request.app[APP_KEY]
    return web.json_response(
        {
            "rig_cameras": app.rig.camera_names,
            "registration": app.registration.to_json()
            | {"T_head_mri": app.navigator.T_head_mri.tolist()},
            "targets": app.targets_json(),
            "pulses": [p.to_json() for p in app.pulses],
        }
    )


async def session_file(request: web.Request) -> web.Response:
    """targets.csv/json, pulses.csv/json: the Brainsight/Localite-like exports, written
    on a worker from a copy of the state (thousands of pulses take a while)."""
    app = request.app[APP_KEY]
    name = request.match_info["name"]
    if name not in EXPORTS:
        raise NotFoundError(f"unknown export {name!r} ({', '.join(EXPORTS)})")
    st = app.session.state
    copy = dataclasses.replace(st, targets=dict(st.targets), pulses=list(st.pulses))
    loop = asyncio.get_running_loop()
    body = await loop.run_in_executor(app.request_pool, EXPORTS[name], copy)
    kind = "text/csv" if name.endswith(".csv") else "application/json"
    disposition = f'attachment; filename="{name}"'
    return web.Response(text=body, content_type=kind, headers={"Content-Disposition": disposition})


EXPORTS: dict[str, Callable[[Any], str]] = {
    "targets.csv": lambda st: session_io.targets_csv(st.targets, st.active_id),
    "targets.json": lambda st: json.dumps(session_io.targets_json(st.targets, st.active_id)),
    "pulses.csv": session_io.pulses_csv,
    "pulses.json": lambda st: json.dumps(session_io.pulses_json(st)),
}


async def import_targets(request: web.Request) -> web.Response:
    """A targets CSV as the body (columns as in targets.csv); all rows or none."""
    raw = await read_body(request, MAX_CSV_BYTES, "targets CSV")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as e:
        raise AppError(f"targets CSV: not UTF-8 text (byte {e.start})") from None
    app = request.app[APP_KEY]
    where = checked_text(request.query.get("name", "targets.csv"), "name", 200)
    ids = await app.import_targets_csv(text, where)
    return web.json_response({"imported": ids, **app.targets_json()}, status=201)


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
        return _json_error(503, "no frame yet")
    data = await asyncio.get_running_loop().run_in_executor(
        app.view_pool, _encode_annotated, st, cam
    )
    if data is None:
        return _json_error(503, f"camera {cam.name} has no frame now")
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
    device's pose and the overlay for its own view (``server/devices.py``)."""
    app = request.app[APP_KEY]
    hub: DeviceHub = request.app[DEVICES_KEY]
    name = request.match_info["camera"]
    if name in app.rig.camera_names:
        raise AppError(
            f"camera {name} is a fixed camera of the rig and does not take uploads: "
            "set up a browser device (POST /api/devices) and upload to its name"
        )
    data = await read_body(request, MAX_UPLOAD_BYTES, "frame")
    try:
        view = await hub.upload(name, data)
    except UnknownDeviceError as e:
        raise NotFoundError(str(e)) from None
    except DeviceBusyError as e:
        return _json_error(429, str(e))
    except UploadError as e:
        raise AppError(str(e)) from None
    return web.json_response(view.to_json())


async def add_device(request: web.Request) -> web.Response:
    """Set up a browser camera at the resolution its page reports (again after a rotation)."""
    data = await read_json(request)
    hub: DeviceHub = request.app[DEVICES_KEY]
    try:
        dev = hub.register(
            data.get("name"), data.get("width"), data.get("height"), data.get("hfov_deg")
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


async def recording(request: web.Request) -> web.Response:
    """Start or stop recording the live frames (a folder ``navapp track`` reads)."""
    app = request.app[APP_KEY]
    action = request.match_info.get("action")
    if request.method == "GET":
        return web.json_response(app.recording_json())
    data = await read_json(request)
    if action == "start":
        name = data.get("name")
        if name is not None and not isinstance(name, str):
            raise AppError("name: expected a string")
        return web.json_response(app.start_recording(name), status=201)
    if action == "stop":
        return web.json_response(app.stop_recording())
    raise NotFoundError(f"unknown recording action {action!r} (start, stop)")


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
            raise AppError(f"{key}: expected a whole number 2-{MAX_BOARD_SIDE}, got {_show(v, 40)}")
        ints[key] = v
    nums = {}
    for key in ("square_m", "marker_m"):
        v = data.get(key)
        if v is None and key == "marker_m":
            continue
        if not _number(v):
            raise AppError(f"{key}: expected a size in metres, got {_show(v, 40)}")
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
                    f"max_views: expected a whole number 3-200, got {_show(max_views, 40)}"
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
                raise AppError(f"frames: expected a whole number, got {_show(frames, 40)}")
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


async def qr_code(request: web.Request) -> web.Response:
    """The front door's link (with its token) as a QR code for a tablet to scan."""
    url = request.app[URL_KEY]()
    if not url:
        raise NotFoundError("the server's address is not known yet")

    def png() -> bytes:
        buf = io.BytesIO()
        segno.make(url, error="m").save(buf, kind="png", scale=6, border=3)
        return buf.getvalue()

    app = request.app[APP_KEY]
    data = await asyncio.get_running_loop().run_in_executor(app.request_pool, png)
    return web.Response(body=data, content_type="image/png")


# ---- the viser proxy ---------------------------------------------------------------------
async def viser_page(request: web.Request) -> web.StreamResponse:
    """viser's page under ``/viser/v/<key>/``: the key in the page's own URL survives a
    reload, and the websocket carries it, so the scene restores that page's view."""
    tail = request.match_info.get("tail", "")
    key = None
    if tail.startswith("v/"):
        key, _, tail = tail[2:].partition("/")
        if not VIEWER_KEY_RE.match(key):
            raise NotFoundError("viewer key: 1-40 letters, digits, '-' or '_'")
    if request.headers.get("Upgrade", "").lower() == "websocket":
        return await viser_ws(request, key)
    if key is None and tail in ("", "index.html"):
        q = f"?{request.query_string}" if request.query_string else ""
        raise web.HTTPFound(f"/viser/v/{secrets.token_urlsafe(9)}/{q}")
    tail = tail or "index.html"
    if ".." in tail.split("/"):
        raise NotFoundError("no such file")
    session: aiohttp.ClientSession = request.app[HTTP_KEY]
    async with session.get(f"{SCENE_URL}/{tail}") as r:
        body = await r.read()
        if r.status != 200:
            return _json_error(r.status, f"viser: {tail} not found")
        return web.Response(body=body, content_type=r.content_type)


async def viser_ws(request: web.Request, key: str | None = None) -> web.StreamResponse:
    """Pipe a browser's websocket to viser's; each direction awaits its own writes, so a
    browser that stops reading stalls only its own pipe (viser coalesces meanwhile). The
    guard has checked the Host, the Origin and the token already."""
    offered = [p.strip() for p in request.headers.get("Sec-WebSocket-Protocol", "").split(",")]
    protos = tuple(p for p in offered if p)
    ws = web.WebSocketResponse(protocols=protos, max_msg_size=0, compress=False, heartbeat=None)
    await ws.prepare(request)
    session: aiohttp.ClientSession = request.app[HTTP_KEY]
    path = f"{VIEWER_PATH}{key}" if key else "/"
    try:
        upstream = await session.ws_connect(
            f"{SCENE_URL}{path}",
            protocols=(ws.ws_protocol,) if ws.ws_protocol else (),
            max_msg_size=0,
            compress=0,
            autoping=True,
        )
    except aiohttp.ClientError as e:
        await ws.close(code=1011, message=f"viser unavailable: {e}".encode()[:120])
        return ws

    async def pump(src: Any, dst: Any) -> None:
        async for msg in src:
            if msg.type == aiohttp.WSMsgType.BINARY:
                await dst.send_bytes(msg.data)
            elif msg.type == aiohttp.WSMsgType.TEXT:
                await dst.send_str(msg.data)
            else:
                break

    tasks = [asyncio.create_task(pump(ws, upstream)), asyncio.create_task(pump(upstream, ws))]
    try:
        await asyncio.wait(tasks, return_when=asyncio.FIRST_COMPLETED)
    finally:
        for t in tasks:
            t.cancel()
        await upstream.close()
        await ws.close()
    return ws


async def _redirect_viser(request: web.Request) -> web.StreamResponse:
    """The viser client opens its websocket on the page's path without the slash."""
    if request.headers.get("Upgrade", "").lower() == "websocket":
        return await viser_ws(request)
    raise web.HTTPFound("/viser/")


# ---- assembly ------------------------------------------------------------------------------
def build_web_app(
    app: NavApp, scene: SceneView, policy: DoorPolicy, url: Callable[[], str] | None = None
) -> web.Application:
    w = web.Application(
        middlewares=[headers_middleware, guard_middleware(policy), errors_middleware],
        client_max_size=MAX_UPLOAD_BYTES,
    )
    w[APP_KEY] = app
    w[SCENE_KEY] = scene
    w[URL_KEY] = url or (lambda: "")
    w[POLICY_KEY] = policy
    if app.devices is None:
        app.devices = DeviceHub(app)
    w[DEVICES_KEY] = app.devices

    async def on_startup(wa: web.Application) -> None:
        # viser is reached on its private socket, each request carrying the scene secret.
        wa[HTTP_KEY] = aiohttp.ClientSession(
            connector=aiohttp.UnixConnector(path=scene.sealed.socket_path),
            headers=scene.sealed.headers,
        )

    async def on_cleanup(wa: web.Application) -> None:
        await wa[HTTP_KEY].close()

    w.on_startup.append(on_startup)
    w.on_cleanup.append(on_cleanup)
    r = w.router
    r.add_get("/", _page("index.html"))
    r.add_get("/side", _page("side.html"))
    r.add_get("/camera", _page("camera.html"))
    r.add_get("/guide", _page("guide.html"))
    r.add_static("/static/", STATIC_DIR)
    r.add_get("/api/status", status)
    r.add_get("/api/live", live)
    r.add_get("/api/targets", list_targets)
    r.add_post("/api/targets", add_target)
    r.add_get("/api/targets/pending", pending_target)
    r.add_post("/api/targets/pending", pending_target)
    r.add_post("/api/targets/pending/{action}", pending_action)
    r.add_post("/api/targets/undo", undo_target_change)
    r.add_patch("/api/targets/{tid}", change_target)
    r.add_delete("/api/targets/{tid}", delete_target)
    r.add_post("/api/active", set_active)
    r.add_post("/api/pulse", pulse)
    r.add_get("/api/pulses", pulses)
    r.add_get("/api/registration", registration)
    r.add_post("/api/registration/{action}", registration)
    r.add_get("/api/session", session_export)
    r.add_get("/api/session/{name}", session_file)
    r.add_post("/api/targets/import", import_targets)
    r.add_get("/api/cameras/{camera}/frame.jpg", frame_jpeg)
    r.add_get("/api/cameras/{camera}/stream", frame_stream)
    r.add_post("/api/cameras/{camera}/upload", upload_frame)
    r.add_get("/api/devices", list_devices)
    r.add_post("/api/devices", add_device)
    r.add_get("/api/devices/{name}/frame.jpg", device_frame)
    r.add_get("/api/recording", recording)
    r.add_post("/api/recording/{action}", recording)
    r.add_get("/api/calibration", calibration)
    r.add_post("/api/calibration/{kind}/{action}", calibration)
    r.add_get("/api/calibration/intrinsics/preview.jpg", calibration_preview)
    r.add_get("/api/qr.png", qr_code)
    r.add_get("/viser", _redirect_viser)
    r.add_get("/viser/{tail:.*}", viser_page)
    return w


def self_signed_context(cert_dir: Path, host: str) -> ssl.SSLContext:
    """TLS with a self-signed certificate, made with openssl on first use and kept."""
    cert_dir.mkdir(parents=True, exist_ok=True)
    cert, key = cert_dir / "navapp-cert.pem", cert_dir / "navapp-key.pem"
    if not (cert.exists() and key.exists()):
        san = "DNS:localhost,IP:127.0.0.1"
        if host not in ("0.0.0.0", "127.0.0.1", "localhost", "::"):
            san += f",{'IP' if host.replace('.', '').isdigit() else 'DNS'}:{host}"
        subprocess.run(
            [
                "openssl",
                "req",
                "-x509",
                "-newkey",
                "rsa:2048",
                "-nodes",
                "-days",
                "825",
                "-keyout",
                str(key),
                "-out",
                str(cert),
                "-subj",
                "/CN=navapp",
                "-addext",
                f"subjectAltName={san}",
            ],
            check=True,
            capture_output=True,
        )
        key.chmod(0o600)
    ctx = ssl.create_default_context(ssl.Purpose.CLIENT_AUTH)
    ctx.load_cert_chain(cert, key)
    return ctx


class Server:
    """The whole service: app stages, the viser scene and the front door, on one loop."""

    def __init__(
        self,
        app: NavApp,
        host: str = "127.0.0.1",
        port: int = 8080,
        *,
        token: str | None = None,
        tls: ssl.SSLContext | None = None,
        device_calibrations: dict[str, str] | None = None,
        allow_hosts: tuple[str, ...] = (),
    ) -> None:
        self.app = app
        names = frozenset(h.strip().lower().rstrip(".") for h in allow_hosts if h.strip())
        self.policy = DoorPolicy(host, port, tls is not None, token, names)
        self.device_calibrations = device_calibrations
        self.host = host
        self.port = port
        self.token = token
        self.tls = tls
        self.scene: SceneView | None = None
        self._runner: web.AppRunner | None = None

    @property
    def url(self) -> str:
        """The link to open (and the QR code's): on all interfaces, the LAN address, so a
        tablet can scan it."""
        scheme = "https" if self.tls else "http"
        host = self.host
        if host in ("0.0.0.0", "::"):
            host = lan_address() or "127.0.0.1"
        q = f"/?token={self.token}" if self.token else "/"
        return f"{scheme}://{host}:{self.port}{q}"

    async def start(self) -> Server:
        await self.app.start()
        self.scene = SceneView(self.app)
        self.scene.start()
        self.app.devices = DeviceHub(self.app, self.device_calibrations)
        self._runner = web.AppRunner(
            build_web_app(self.app, self.scene, self.policy, lambda: self.url)
        )
        await self._runner.setup()
        site = web.TCPSite(self._runner, self.host, self.port, ssl_context=self.tls)
        await site.start()
        if self.port == 0:
            self.port = site._server.sockets[0].getsockname()[1]  # type: ignore[union-attr]
        self.policy.port = self.port
        return self

    async def close(self) -> None:
        if self._runner is not None:
            await self._runner.cleanup()
        await self.app.stop()
        if self.app.devices is not None:
            self.app.devices.close()
        if self.scene is not None:
            with contextlib.suppress(Exception):
                self.scene.stop()
