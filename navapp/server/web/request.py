"""What every handler of the front door shares: the application's keys, bodies read
within limits, JSON objects parsed safely, fields checked with errors that name them."""

from __future__ import annotations

import json
import math
import re
from collections.abc import Callable
from typing import Any

import aiohttp
import numpy as np
from aiohttp import web

from navapp.server.scene.view import SceneView
from navapp.server.service.app import NavApp
from navapp.server.service.devices import DeviceHub
from navapp.server.service.errors import AppError
from navapp.server.web.guard import DoorPolicy

APP_KEY = web.AppKey("navapp", NavApp)
SCENE_KEY = web.AppKey("scene", SceneView)
HTTP_KEY = web.AppKey("http", aiohttp.ClientSession)
DEVICES_KEY = web.AppKey("devices", DeviceHub)
POLICY_KEY = web.AppKey("policy", DoorPolicy)
URL_KEY = web.AppKey("url", object)  # () -> the link to open, token included
# The demo's simulated handheld (``sim/handheld.py``: ``jpeg(frame, captured_s) -> bytes``,
# ``captured_s(device) -> float | None``), or None
HANDHELD_KEY = web.AppKey("handheld", object)

MAX_JSON_BYTES = 64 * 1024
MAX_JSON_DEPTH = 32
MAX_NUMBER_CHARS = 40  # longer numbers fit no field; they are kept as inf and refused by it
_JSON_TOKENS = re.compile(rb'"(?:[^"\\]|\\.)*"|[\[\]{}]')


def json_error(status: int, message: str) -> web.Response:
    return web.json_response({"error": message}, status=status)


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


def is_number(v: Any) -> bool:
    """A finite JSON number (not a boolean)."""
    return isinstance(v, (int, float)) and not isinstance(v, bool) and math.isfinite(v)


def vec3(data: dict, key: str) -> np.ndarray:
    """Three finite JSON numbers (not strings, not booleans) as a float array."""
    v = data.get(key)
    if not isinstance(v, list) or len(v) != 3 or not all(is_number(x) for x in v):
        raise AppError(f"{key}: expected 3 finite numbers, got {shown(v)}")
    return np.array(v, dtype=float)


def shown(v: Any, n: int = 60) -> str:
    """A value for an error message, cut short (a field may hold 64 kB)."""
    text = repr(v)
    return text if len(text) <= n else text[: n - 3] + "..."
