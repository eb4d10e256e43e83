"""The wiring between the app and its streams: one subscriber of the per-frame state.

The hub takes each ``NavState`` from the app's broadcast (its own one-slot mailbox: when it
falls behind it takes the newest), encodes it once per stream and hands the bytes to every
client's slot. It hears target and pulse changes through the app's listeners, and runs
client commands by calling ``NavApp`` methods; the servers live on the app's loop, so
those calls are on the app's loop by construction (``start`` refuses any other loop).
"""

from __future__ import annotations

import asyncio
import contextlib
import hmac
import time
from collections import deque
from typing import TYPE_CHECKING

from navapp.errors import UserError
from navapp.netaddr import is_loopback
from navapp.streams import igtl, unity
from navapp.streams.fanout import Client, Limits
from navapp.streams.igtl import IgtlServer
from navapp.streams.tcp import UnityServer

if TYPE_CHECKING:
    from navapp.pipeline import NavState
    from navapp.server.service.app import NavApp
    from navapp.server.web.server import Server


DEFAULT_UNITY_PORT = 5005
DEFAULT_IGTL_PORT = 18944


class StreamHub:
    """The Unity JSON stream and the OpenIGTLink server of one app.

    A port of ``None`` turns that stream off; 0 picks a free port (tests). Off loopback,
    a Unity client gets its ``hello`` and nothing else (no poses, targets or pulses) until
    it sends ``{"command": "auth", "token": ...}`` with the front door's token.
    OpenIGTLink has no authentication: it listens on ``igtl_host`` (default: ``host``).
    """

    def __init__(
        self,
        app: NavApp,
        host: str = "127.0.0.1",
        unity_port: int | None = DEFAULT_UNITY_PORT,
        igtl_port: int | None = DEFAULT_IGTL_PORT,
        *,
        token: str | None = None,
        limits: Limits | None = None,
        igtl_host: str | None = None,
    ) -> None:
        self.app = app
        self.host = host
        self.igtl_host = igtl_host or host
        self.limits = limits or Limits()
        self.token = token
        self.unity: UnityServer | None = None
        self.igtl: IgtlServer | None = None
        self._ports = (unity_port, igtl_port)
        self.seq = 0
        self.encode_us: dict[str, deque[float]] = {
            "unity": deque(maxlen=2000),
            "igtl": deque(maxlen=2000),
        }
        self.errors: list[str] = []
        self._status = igtl.status_text({})
        self._task: asyncio.Task | None = None
        self._box = None

    @classmethod
    def for_server(
        cls,
        server: Server,
        unity_port: int | None,
        igtl_port: int | None,
        igtl_host: str | None = None,
    ) -> StreamHub | None:
        """The streams beside a front door: its host and token; a port of 0 or None is off
        (the command line's convention), no ports at all: no hub. OpenIGTLink, which has no
        authentication, stays on loopback unless ``igtl_host`` names an address."""
        if not unity_port and not igtl_port:
            return None
        return cls(
            server.app,
            server.host,
            unity_port or None,
            igtl_port or None,
            token=server.token,
            igtl_host=igtl_host or (server.host if server.token is None else "127.0.0.1"),
        )

    @property
    def auth_required(self) -> bool:
        return self.token is not None

    # ---- lifecycle ----------------------------------------------------------------------
    async def start(self) -> StreamHub:
        loop = asyncio.get_running_loop()
        if self.app.loop is not None and self.app.loop is not loop:
            raise RuntimeError("StreamHub.start: call it on the app's event loop")
        unity_port, igtl_port = self._ports
        if unity_port is not None:
            server = UnityServer(
                self.host,
                unity_port,
                self._command,
                self._hello,
                self.limits,
                auth_required=self.auth_required,
            )
            self.unity = await self._listen(server, "Unity stream")
        if igtl_port is not None:
            self.igtl = await self._listen(
                IgtlServer(self.igtl_host, igtl_port, self._igtl_hello, self.limits),
                "OpenIGTLink",
            )
        self._box = self.app.states.subscribe()
        self.app.listeners.append(self._on_change)
        self._task = loop.create_task(self._pump(), name="streams")
        return self

    async def _listen(self, server, what: str):
        """Start a server; a port in use turns that stream off with a message, not the app."""
        try:
            return await server.start()
        except OSError as e:
            msg = f"{what}: cannot listen on {server.host}:{server.port} ({e.strerror or e})"
            self.errors.append(msg)
            self.app.errors.append(msg)
            return None

    async def close(self) -> None:
        if self._task is not None:
            self._task.cancel()
            with contextlib.suppress(asyncio.CancelledError, Exception):
                await self._task
        if self._box is not None:
            self.app.states.unsubscribe(self._box)
        with contextlib.suppress(ValueError):
            self.app.listeners.remove(self._on_change)
        for s in (self.unity, self.igtl):
            if s is not None:
                await s.close()

    def banner(self) -> list[str]:
        out = []
        if self.unity is not None:
            auth = ", token required" if self.auth_required else ""
            out.append(
                f"navapp: Unity stream (JSON lines) on tcp://{self.host}:{self.unity.port}{auth}"
            )
        if self.igtl is not None:
            where = f"{self.igtl_host}:{self.igtl.port}"
            if is_loopback(self.igtl_host):
                out.append(f"navapp: OpenIGTLink on {where} (this machine only)")
            else:
                out.append(
                    f"navapp: OpenIGTLink on {where}: OpenIGTLink clients on this address are "
                    "NOT authenticated (anyone who reaches it reads the poses)"
                )
        return out + [f"navapp: {e}" for e in self.errors]

    # ---- per frame ----------------------------------------------------------------------
    async def _pump(self) -> None:
        assert self._box is not None
        while True:
            st = await self._box.get()
            try:
                self.publish(st)
            except Exception as e:  # a frame that cannot be encoded must not stop the streams
                self.app.errors.append(f"streams: frame {st.index}: {e!r}")

    def publish(self, st: NavState) -> None:
        """Encode ``st`` once per stream (only for streams with clients) and fan it out."""
        self.seq += 1
        time_unix = st.time_unix
        if self.unity is not None and self.unity.listeners:
            t0 = time.perf_counter()
            data = unity.encode(unity.pose_message(st, self.seq))
            self.encode_us["unity"].append(1e6 * (time.perf_counter() - t0))
            self.unity.publish(data)
        if self.igtl is None:
            return
        t0 = time.perf_counter()
        live = igtl.frame_transforms(st)
        status = igtl.status_text(live)
        if status != self._status:  # kept without clients too: it greets the next one
            self.igtl.broadcast(igtl.pack_string("TrackingStatus", status, time_unix))
        self._status = status
        if self.igtl.clients:
            blob = igtl.pack_frame(live, time_unix)
            self.encode_us["igtl"].append(1e6 * (time.perf_counter() - t0))
            self.igtl.publish(blob)

    # ---- app events ---------------------------------------------------------------------
    def _targets_line(self) -> bytes:
        app = self.app
        msg = unity.targets_message(app.targets, app.active_id, app.navigator.T_head_mri)
        return unity.encode(msg)

    def _on_change(self, what: str) -> None:
        if what in ("targets", "registration") and self.unity is not None:
            self.unity.broadcast(self._targets_line())
        elif what == "pulse" and self.app.pulses:
            ev = self.app.pulses[-1]
            n = len(self.app.pulses)
            tid = next((k for k, t in self.app.targets.items() if t is ev.target), None)
            if self.unity is not None:
                self.unity.broadcast(unity.encode(unity.pulse_message(ev, n, tid)))
            if self.igtl is not None:
                self.igtl.broadcast(igtl.pack_string("Pulse", igtl.pulse_text(ev, n, tid)))

    # ---- clients ------------------------------------------------------------------------
    def _hello(self, client: Client) -> list[bytes]:
        hello = unity.HelloMessage(
            max_hz=self.limits.max_hz,
            auth_required=self.auth_required,
            bodies=list(self.app.rig.bodies),
        )
        if client.authorized:
            return [unity.encode(hello), self._targets_line()]
        return [unity.encode(hello)]  # nothing of the patient's before the token

    def _igtl_hello(self, client: Client) -> list[bytes]:
        return [igtl.pack_string("TrackingStatus", self._status)]

    def _command(self, cmd: unity.Command, client: Client) -> list[bytes]:
        """Run one command on the app loop; the reply is an ack or an error line."""

        def fail(message: str) -> list[bytes]:
            client.bad_lines += 1
            return [unity.encode(unity.error(message, cmd.name, cmd.ref))]

        if cmd.name == "auth":
            if not self.auth_required:
                return [unity.encode(unity.ack(cmd.name, cmd.ref, "no token needed"))]
            if not hmac.compare_digest(cmd.token, self.token or ""):
                return fail("auth: wrong token")
            fresh = not client.authorized
            client.authorized = True
            ack = [unity.encode(unity.ack(cmd.name, cmd.ref, "authorized"))]
            return ack + ([self._targets_line()] if fresh else [])
        if cmd.name == "set_rate":
            hz = client.channel.set_rate(cmd.hz)
            return [unity.encode(unity.ack(cmd.name, cmd.ref, f"{hz:g} Hz"))]
        if self.auth_required and not client.authorized:
            return fail(f'{cmd.name}: send {{"command": "auth", "token": ...}} first')
        try:
            if cmd.name == "set_target":
                self.app.set_active(cmd.target_id)
                detail = cmd.target_id or "none"
            else:
                self.app.log_pulse(cmd.label)
                detail = f"pulse {len(self.app.pulses)}"
        except UserError as e:
            return fail(str(e))
        return [unity.encode(unity.ack(cmd.name, cmd.ref, detail))]

    def stats(self) -> dict:
        def summary(v: deque[float]) -> dict | None:
            if not v:
                return None
            s = sorted(v)
            return {"n": len(s), "median_us": s[len(s) // 2], "p95_us": s[int(0.95 * len(s))]}

        return {
            "seq": self.seq,
            "unity": None if self.unity is None else self.unity.stats(),
            "igtl": None if self.igtl is None else self.igtl.stats(),
            "encode": {k: summary(v) for k, v in self.encode_us.items()},
            "errors": list(self.errors),
        }
