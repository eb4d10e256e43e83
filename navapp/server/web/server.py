"""aiohttp, the one front door: static pages, the JSON API, frame streams, and viser.

viser listens on a private Unix socket with a secret (``viser_seal.py``); this server
proxies its page and websocket under ``/viser/`` (``viser_proxy.py``) so one port carries
TLS, the Host and Origin checks and the access token (``guard.py``: who may talk to the
front door). Bad input gets a 4xx JSON answer ``{"error": ...}``; nothing a request does
can stop tracking (handlers only touch app state on the app's loop, never block it). The
handlers live by resource: ``pages``, ``targets``, ``session``, ``cameras``,
``scene_api`` (what a browser device draws), ``calibration``, ``device_calibration`` (a
browser device's camera, from its page); ``build_web_app`` lists every route.
"""

from __future__ import annotations

import contextlib
import hashlib
import secrets
import ssl
import subprocess
from collections.abc import Callable
from pathlib import Path
from typing import Any

import aiohttp
from aiohttp import web

from navapp.netaddr import lan_address
from navapp.server.scene.view import SceneView
from navapp.server.service.app import NavApp
from navapp.server.service.devices import DeviceHub
from navapp.server.web import (
    calibration,
    cameras,
    device_calibration,
    pages,
    scene_api,
    session,
    targets,
    viser_proxy,
)
from navapp.server.web.guard import DoorPolicy, guard_middleware
from navapp.server.web.middleware import errors_middleware, headers_middleware
from navapp.server.web.request import (
    APP_KEY,
    DEVICES_KEY,
    HANDHELD_KEY,
    HTTP_KEY,
    POLICY_KEY,
    SCENE_KEY,
    URL_KEY,
)
from navapp.server.web.viser_seal import SealedViser


def new_token() -> str:
    return secrets.token_urlsafe(18)


def build_web_app(
    app: NavApp,
    scene: SceneView,
    sealed: SealedViser,
    policy: DoorPolicy,
    url: Callable[[], str] | None = None,
    handheld: Any = None,
) -> web.Application:
    w = web.Application(
        middlewares=[headers_middleware, guard_middleware(policy), errors_middleware],
        client_max_size=cameras.MAX_UPLOAD_BYTES,
    )
    w[APP_KEY] = app
    w[SCENE_KEY] = scene
    w[URL_KEY] = url or (lambda: "")
    w[POLICY_KEY] = policy
    if app.devices is None:
        app.devices = DeviceHub(app)
    w[DEVICES_KEY] = app.devices
    w[scene_api.GLB_KEY] = {}
    w[HANDHELD_KEY] = handheld

    async def on_startup(wa: web.Application) -> None:
        # viser is reached on its private socket, each request carrying the scene secret.
        wa[HTTP_KEY] = aiohttp.ClientSession(
            connector=aiohttp.UnixConnector(path=sealed.socket_path),
            headers=sealed.headers,
        )

    async def on_cleanup(wa: web.Application) -> None:
        await wa[HTTP_KEY].close()

    w.on_startup.append(on_startup)
    w.on_cleanup.append(on_cleanup)
    r = w.router
    r.add_get("/", pages.page("index.html"))
    r.add_get("/side", pages.page("side.html"))
    r.add_get("/camera", pages.page("camera.html"))
    r.add_get("/guide", pages.page("guide.html"))
    r.add_static("/static/", pages.STATIC_DIR)
    r.add_get("/api/status", pages.status)
    r.add_get("/api/live", pages.live)
    r.add_get("/api/targets", targets.list_targets)
    r.add_post("/api/targets", targets.add_target)
    r.add_get("/api/targets/pending", targets.pending_target)
    r.add_post("/api/targets/pending", targets.pending_target)
    r.add_post("/api/targets/pending/{action}", targets.pending_action)
    r.add_post("/api/targets/undo", targets.undo_target_change)
    r.add_patch("/api/targets/{tid}", targets.change_target)
    r.add_delete("/api/targets/{tid}", targets.delete_target)
    r.add_post("/api/active", targets.set_active)
    r.add_post("/api/pulse", session.pulse)
    r.add_get("/api/pulses", session.pulses)
    r.add_get("/api/motor", session.motor)
    r.add_post("/api/intensity", session.intensity)
    r.add_get("/api/registration", session.registration)
    r.add_post("/api/registration/{action}", session.registration)
    r.add_get("/api/session", session.session_export)
    r.add_get("/api/session/{name}", session.session_file)
    r.add_post("/api/targets/import", targets.import_targets)
    r.add_get("/api/cameras/{camera}/frame.jpg", cameras.frame_jpeg)
    r.add_get("/api/cameras/{camera}/stream", cameras.frame_stream)
    r.add_post("/api/cameras/{camera}/upload", cameras.upload_frame)
    r.add_get("/api/devices", cameras.list_devices)
    r.add_post("/api/devices", cameras.add_device)
    r.add_get("/api/devices/{name}/frame.jpg", cameras.device_frame)
    r.add_get("/api/devices/{name}/calibration", device_calibration.device_calibration)
    r.add_post("/api/devices/{name}/calibration/{action}", device_calibration.device_calibration)
    r.add_get("/api/sim/handheld.jpg", cameras.sim_handheld_frame)
    r.add_get("/api/scene/head.glb", scene_api.head_glb)
    r.add_get("/api/scene/state", scene_api.state)
    r.add_get("/api/recording", session.recording)
    r.add_post("/api/recording/{action}", session.recording)
    r.add_get("/api/calibration", calibration.calibration)
    r.add_post("/api/calibration/{kind}/{action}", calibration.calibration)
    r.add_get("/api/calibration/intrinsics/preview.jpg", calibration.calibration_preview)
    r.add_get("/api/qr.png", pages.qr_code)
    r.add_get("/viser", viser_proxy.redirect_viser)
    r.add_get("/viser/{tail:.*}", viser_proxy.viser_page)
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


def certificate_fingerprint(cert_dir: Path) -> str:
    """SHA-256 of the self-signed certificate (DER), as browsers show it ("AB:CD:..."): a
    tablet's user compares it with the one the server prints and the front door shows
    before trusting the certificate, so no other machine on the network can stand in."""
    der = ssl.PEM_cert_to_DER_cert((cert_dir / "navapp-cert.pem").read_text())
    digest = hashlib.sha256(der).hexdigest().upper()
    return ":".join(digest[i : i + 2] for i in range(0, len(digest), 2))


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
        tls_fingerprint: str | None = None,
        device_calibrations: dict[str, str] | None = None,
        allow_hosts: tuple[str, ...] = (),
        handheld: Any = None,
    ) -> None:
        self.app = app
        self.handheld = handheld  # the demo's simulated handheld camera, or None
        names = frozenset(h.strip().lower().rstrip(".") for h in allow_hosts if h.strip())
        self.policy = DoorPolicy(host, port, tls is not None, token, names, tls_fingerprint)
        self.device_calibrations = device_calibrations
        self.host = host
        self.port = port
        self.token = token
        self.tls = tls
        self.sealed: SealedViser | None = None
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
        # viser is reachable only through this front door (a private socket and a secret).
        self.sealed = SealedViser()
        self.scene = SceneView(self.app, self.sealed.server)
        self.scene.start()
        self.app.devices = DeviceHub(self.app, self.device_calibrations)
        self._runner = web.AppRunner(
            build_web_app(
                self.app, self.scene, self.sealed, self.policy, lambda: self.url, self.handheld
            )
        )
        await self._runner.setup()
        site = web.TCPSite(self._runner, self.host, self.port, ssl_context=self.tls)
        await site.start()
        if self.port == 0:
            self.port = self._runner.addresses[0][1]
        self.policy.port = self.port
        return self

    async def close(self) -> None:
        if self._runner is not None:
            await self._runner.cleanup()
        await self.app.stop()
        if self.app.devices is not None:
            self.app.devices.close()
        if self.sealed is not None:
            with contextlib.suppress(Exception):
                self.sealed.stop()
        if self.handheld is not None:
            self.handheld.close()
