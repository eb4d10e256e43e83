"""Who may talk to the front door: the Host a request names, the page it comes from, the token.

Three checks, in this order, on every request (refusals are one JSON line, 403 or 401):

1. **Host.** The ``Host`` header must name this server: its bound address and port,
   ``localhost`` or a loopback address, any IP address when bound to all interfaces (an
   address cannot be re-pointed by DNS), or a name given with ``--allow-host``. A page on
   ``evil.example`` whose name was re-pointed at 127.0.0.1 (DNS rebinding) is refused.
2. **Origin.** A request that changes state (anything but GET/HEAD) and every websocket
   must come from a page of this server. Browsers send ``Origin`` on all of these, so one
   naming another site (or ``null``) is refused; so is one whose ``Sec-Fetch-Site`` says
   another site sent it. A request with neither header is not a browser's (a script,
   curl, Unity): it is let through, and the token applies to it as to any other.
3. **Token** (off loopback). ``?token=`` on a page's address sets an HttpOnly, SameSite
   cookie (``Secure`` under TLS) and redirects to the same address without the token, so
   it does not stay in the address bar or the history; afterwards the cookie, or
   ``Authorization: Bearer <token>`` for scripts, carries it.
"""

from __future__ import annotations

import hmac
import ipaddress
import time
import urllib.parse
from collections import deque
from dataclasses import dataclass, field
from typing import Any

from aiohttp import web

from navapp.netaddr import is_loopback

COOKIE = "navapp_token"
SAFE_METHODS = frozenset({"GET", "HEAD"})
WILDCARDS = frozenset({"0.0.0.0", "::", ""})


def _refuse(status: int, message: str) -> web.Response:
    return web.json_response({"error": message}, status=status)


def _ip(name: str) -> ipaddress.IPv4Address | ipaddress.IPv6Address | None:
    try:
        return ipaddress.ip_address(name)
    except ValueError:
        return None


def split_host(value: str, default_port: int) -> tuple[str, int] | None:
    """``host[:port]`` (IPv6 in brackets) as a lower-case name and a port; None if malformed."""
    u = urllib.parse.urlsplit(f"//{value}")
    try:
        port = u.port
    except ValueError:
        return None
    if not u.hostname or u.username is not None or u.path or u.query:
        return None
    return u.hostname.lower().rstrip("."), default_port if port is None else port


@dataclass
class DoorPolicy:
    """The front door's rules; ``port`` is set once the socket is bound (port 0: any)."""

    bind_host: str
    port: int
    tls: bool = False
    token: str | None = None
    allowed_names: frozenset[str] = field(default_factory=frozenset)
    tls_fingerprint: str | None = None  # SHA-256 of the self-signed certificate, if https
    refused: int = 0  # requests refused by the Host, Origin or token check
    recent: deque[dict] = field(default_factory=lambda: deque(maxlen=20))

    def refuse(self, request: web.Request, status: int, why: str) -> web.Response:
        """Count and keep the refusal (someone probing shows in the status), then answer."""
        self.refused += 1
        peer = request.remote or "?"
        self.recent.append({"time_unix": time.time(), "peer": peer, "status": status, "why": why})
        return _refuse(status, why)

    def to_json(self) -> dict:
        return {
            "token_required": self.token is not None,
            "allowed_names": sorted(self.allowed_names),
            "tls_fingerprint_sha256": self.tls_fingerprint,
            "refused": self.refused,
            "recent_refusals": list(self.recent)[-5:],
        }

    @property
    def scheme(self) -> str:
        return "https" if self.tls else "http"

    def host_refusal(self, host: str | None) -> str | None:
        """Why a ``Host`` header is not this server's, or None."""
        if not host:
            return "Host header missing"
        parsed = split_host(host, _default(self.scheme))
        if parsed is None:
            return f"Host {host[:80]!r}: not a host name"
        name, port = parsed
        if not self._our_name(name):
            return (
                f"Host {host[:80]!r} is not this server's name: open it by its address, "
                "or start navapp with --allow-host NAME"
            )
        if port != self.port:
            return f"Host {host[:80]!r}: port {port} is not this server's ({self.port})"
        return None

    def _our_name(self, name: str) -> bool:
        """``localhost``, an --allow-host name, the bound name or address, a loopback
        address, or any address when bound to all interfaces (addresses cannot rebind)."""
        if is_loopback(name) or name in self.allowed_names:
            return True
        bound = self.bind_host.lower()
        ip = _ip(name)
        if ip is None:
            return name == bound
        return bound in WILDCARDS or ip == _ip(bound)

    def origin_refusal(self, request: web.Request) -> str | None:
        """Why a state-changing request or websocket did not come from this server's pages."""
        upgrade = request.headers.get("Upgrade", "").lower() == "websocket"
        if request.method in SAFE_METHODS and not upgrade:
            return None
        what = "websocket" if upgrade else f"{request.method} {request.path}"
        origin = request.headers.get("Origin")
        if origin is None:
            site = request.headers.get("Sec-Fetch-Site", "same-origin")
            if site in ("same-origin", "none"):
                return None
            return f"{what}: sent by a page of another site (Sec-Fetch-Site: {site[:20]})"
        u = urllib.parse.urlsplit(origin)
        own = split_host(request.host, _default(self.scheme))
        try:
            theirs = (u.scheme, (u.hostname or "").rstrip("."), u.port or _default(u.scheme))
        except ValueError:
            theirs = None
        if own is None or theirs != (self.scheme, *own):
            return f"{what}: from another origin ({origin[:80]}) refused"
        return None

    def token_given(self, request: web.Request) -> str | None:
        auth = request.headers.get("Authorization", "")
        if auth.startswith("Bearer "):
            return auth[7:]
        return request.query.get("token") or request.cookies.get(COOKIE)

    def token_ok(self, given: str | None) -> bool:
        if self.token is None:
            return True
        return bool(given) and hmac.compare_digest(given.encode(), self.token.encode())


def _default(scheme: str) -> int:
    return {"http": 80, "https": 443, "ws": 80, "wss": 443}.get(scheme, -1)


def _without_token(request: web.Request) -> str:
    query = [(k, v) for k, v in request.query.items() if k != "token"]
    q = urllib.parse.urlencode(query)
    return request.path + (f"?{q}" if q else "")


def guard_middleware(policy: DoorPolicy) -> Any:
    """The three checks of this module as one aiohttp middleware (outermost but headers)."""

    @web.middleware
    async def guard(request: web.Request, handler: Any) -> web.StreamResponse:
        why = policy.host_refusal(request.headers.get("Host"))
        if why is None:
            why = policy.origin_refusal(request)
        if why is not None:
            return policy.refuse(request, 403, why)
        if not policy.token_ok(policy.token_given(request)):
            return policy.refuse(
                request, 401, "access token required: open the link printed at start"
            )
        upgrade = request.headers.get("Upgrade", "").lower() == "websocket"
        if policy.token and "token" in request.query and request.method == "GET" and not upgrade:
            resp = web.Response(status=303, headers={"Location": _without_token(request)})
            resp.set_cookie(
                COOKIE, policy.token, httponly=True, samesite="Strict", secure=policy.tls, path="/"
            )
            return resp
        return await handler(request)

    return guard
