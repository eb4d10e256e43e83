"""The front door's answers: bad input as 4xx JSON, a bug as a logged 500, and the same
hardening headers on everything (redirects and refusals included)."""

from __future__ import annotations

import asyncio
from typing import Any

from aiohttp import web

from navapp.errors import UserError
from navapp.server.service.errors import NotFoundError
from navapp.server.web.request import APP_KEY, json_error


@web.middleware
async def errors_middleware(request: web.Request, handler: Any) -> web.StreamResponse:
    try:
        return await handler(request)
    except NotFoundError as e:
        return json_error(404, str(e))
    except UserError as e:  # AppError, and any file or field the request got wrong
        return json_error(400, str(e))
    except web.HTTPException:
        raise
    except (asyncio.CancelledError, ConnectionResetError):
        raise
    except Exception as e:
        request.app[APP_KEY].errors.append(f"{request.method} {request.path}: {e!r}")
        return json_error(500, f"internal error: {type(e).__name__}")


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
