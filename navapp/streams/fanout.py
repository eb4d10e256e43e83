"""One client's outbox, shared by the Unity and OpenIGTLink servers.

Why this shape: tracking publishes at its own rate and must never wait for a client. Each
client holds one slot for the newest frame (a new frame overwrites an unsent one: the client
skips frames, it never builds a backlog) and a short queue for events that must not be
skipped (hello, pulses, replies). One sender task per client writes them, paced by a
per-client rate limit, and waits for the socket to drain; a client whose socket does not
drain within ``stall_s``, or whose event queue overflows, is dropped. So the memory a client
can hold is bounded (socket buffer + ``high_water`` + one frame + ``max_events`` events)
and a slow or dead client only ever delays itself.
"""

from __future__ import annotations

import asyncio
import contextlib
import socket
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass


@dataclass(frozen=True)
class Limits:
    """Per-client fan-out limits (the defaults suit a LAN client at tracking rate)."""

    max_hz: float = 60.0  # frames per second at most (a client may ask for fewer)
    max_events: int = 64  # queued events beyond this: the client is not reading, drop it
    stall_s: float = 3.0  # a write not drained within this: drop the client
    high_water: int = 64 * 1024  # bytes buffered in the process before writes wait
    sndbuf: int = 64 * 1024  # kernel send buffer (0: the system's autotuned default)

    def __post_init__(self) -> None:
        if not self.max_hz > 0:
            raise ValueError(f"max_hz: expected > 0, got {self.max_hz}")
        if self.max_events < 1 or self.stall_s <= 0 or self.high_water < 1024:
            raise ValueError("max_events >= 1, stall_s > 0 and high_water >= 1024 expected")


def tune_socket(writer: asyncio.StreamWriter, limits: Limits) -> None:
    """Small kernel buffers (a stuck client is found in seconds, not after megabytes), no
    Nagle delay, and the transport's own buffer limit."""
    sock = writer.get_extra_info("socket")
    if sock is not None:
        with contextlib.suppress(OSError):
            sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            if limits.sndbuf:
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_SNDBUF, limits.sndbuf)
    writer.transport.set_write_buffer_limits(high=limits.high_water)


class Channel:
    """Latest-value frame slot + bounded event queue + rate limit, drained by ``run``.

    ``clock`` (seconds) paces the rate limit; a test passes its own to count frames
    against a known time instead of the machine's.
    """

    def __init__(
        self,
        name: str,
        writer: asyncio.StreamWriter,
        limits: Limits,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.name = name
        self.clock = clock
        self.writer = writer
        self.limits = limits
        self.period_s = 1.0 / limits.max_hz
        self._frame: bytes | None = None
        self._events: deque[bytes] = deque()
        self._wake = asyncio.Event()
        self._tat = 0.0  # theoretical arrival time of the next frame (rate limit)
        self.sent = 0  # frames written
        self.skipped = 0  # frames overwritten before they could be written
        self.events_sent = 0
        self.bytes_sent = 0
        self.closed: str | None = None  # why the channel closed (None: open)
        self.connected_s = clock()

    # ---- producers (the app loop; never block) ---------------------------------------
    def offer(self, frame: bytes) -> None:
        """Replace the pending frame with a newer one."""
        if self.closed is not None:
            return
        if self._frame is not None:
            self.skipped += 1
        self._frame = frame
        self._wake.set()

    def event(self, data: bytes) -> None:
        """Queue a message that must not be skipped; overflowing drops the client."""
        if self.closed is not None:
            return
        if len(self._events) >= self.limits.max_events:
            self.close(f"not reading: {len(self._events)} messages queued")
            return
        self._events.append(data)
        self._wake.set()

    def set_rate(self, hz: float) -> float:
        """Ask for at most ``hz`` frames per second (capped by the server's limit)."""
        hz = min(float(hz), self.limits.max_hz)
        self.period_s = 1.0 / hz
        return hz

    def buffered(self) -> int:
        """Bytes held for this client in the process (transport buffer + queue + slot)."""
        n = sum(len(e) for e in self._events) + len(self._frame or b"")
        with contextlib.suppress(Exception):
            n += self.writer.transport.get_write_buffer_size()
        return n

    def close(self, reason: str) -> None:
        """Drop the client now: buffered data is discarded (abort), not flushed."""
        if self.closed is None:
            self.closed = reason
            self._frame = None
            self._events.clear()
            self._wake.set()
            with contextlib.suppress(Exception):
                self.writer.transport.abort()

    # ---- the sender --------------------------------------------------------------------
    async def run(self) -> None:
        """Write events first, then the newest frame when the rate limit allows."""
        try:
            while self.closed is None:
                if self._events:
                    await self._write(self._events.popleft())
                    self.events_sent += 1
                    continue
                if self._frame is None:
                    self._wake.clear()
                    await self._wake.wait()
                    continue
                now = self.clock()
                # GCRA with half a period of tolerance: a client at the tracking rate gets
                # every frame despite jitter; on average never more than its rate.
                early = self._tat - 0.5 * self.period_s - now
                if early > 0:
                    self._wake.clear()
                    with contextlib.suppress(asyncio.TimeoutError):
                        await asyncio.wait_for(self._wake.wait(), early)
                    continue
                frame, self._frame = self._frame, None
                self._tat = max(self._tat, now) + self.period_s
                await self._write(frame)
                self.sent += 1
        except (ConnectionError, OSError) as e:
            self.close(f"connection lost ({e.__class__.__name__})")
        finally:
            self.close(self.closed or "closed")

    async def _write(self, data: bytes) -> None:
        self.writer.write(data)
        self.bytes_sent += len(data)
        try:
            await asyncio.wait_for(self.writer.drain(), self.limits.stall_s)
        except TimeoutError:
            kib = self.buffered() / 1024
            self.close(f"not reading: {kib:.0f} KiB unsent for {self.limits.stall_s:g} s")

    def stats(self) -> dict:
        return {
            "name": self.name,
            "rate_hz": round(1.0 / self.period_s, 2),
            "sent": self.sent,
            "skipped": self.skipped,
            "events": self.events_sent,
            "bytes": self.bytes_sent,
            "buffered": self.buffered(),
            "closed": self.closed,
        }


class Client:
    """A connected client: its outbox and what the server knows about it."""

    def __init__(self, cid: int, peer: str, channel: Channel) -> None:
        self.id = cid
        self.peer = peer
        self.channel = channel
        self.authorized = False
        self.lines = 0  # lines (or messages) received
        self.bad_lines = 0


class StreamServer:
    """An asyncio TCP server fanning frames and events out to any number of clients.

    Subclasses read what clients send (``serve_input``) and greet them (``greeting``);
    frames go to every authorized client's slot with ``publish``, events to every
    authorized client's queue with ``broadcast``. With ``auth_required`` a client is
    authorized only once it has authenticated: before that it gets its greeting and the
    replies to its own commands, nothing else. Everything runs on the loop that called
    ``start``.
    """

    kind = "stream"

    def __init__(
        self,
        host: str,
        port: int,
        limits: Limits | None = None,
        *,
        auth_required: bool = False,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.host = host
        self.clock = clock  # paces every client's rate limit (Channel)
        self.port = port
        self.limits = limits or Limits()
        self.auth_required = auth_required
        self.clients: dict[int, Client] = {}
        self.dropped: list[str] = []  # why recent clients were dropped (newest last)
        self.served = 0
        self._server: asyncio.AbstractServer | None = None
        self._tasks: set[asyncio.Task] = set()

    async def start(self) -> StreamServer:
        self._server = await asyncio.start_server(
            self._serve, self.host, self.port, reuse_address=True
        )
        if self.port == 0:
            self.port = self._server.sockets[0].getsockname()[1]
        return self

    async def close(self) -> None:
        if self._server is not None:
            self._server.close()
        for c in list(self.clients.values()):
            c.channel.close("server stopped")  # aborts the socket: its handler returns
        if self._tasks:
            # Not cancelled first: asyncio 3.11 logs a spurious error for a cancelled handler.
            _, late = await asyncio.wait(set(self._tasks), timeout=2.0)
            for t in late:
                t.cancel()
        if self._server is not None:
            with contextlib.suppress(Exception):
                await asyncio.wait_for(self._server.wait_closed(), 2.0)

    def publish(self, frame: bytes) -> None:
        for c in self.clients.values():
            if c.authorized:
                c.channel.offer(frame)

    def broadcast(self, data: bytes) -> None:
        for c in list(self.clients.values()):
            if c.authorized:
                c.channel.event(data)

    @property
    def listeners(self) -> int:
        """Clients that receive frames (the authorized ones): encode only for them."""
        return sum(c.authorized for c in self.clients.values())

    def greeting(self, client: Client) -> list[bytes]:
        return []

    async def serve_input(self, reader: asyncio.StreamReader, client: Client) -> None:
        """Consume what the client sends until EOF (default: discard it)."""
        while await reader.read(65536):
            pass

    async def _serve(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        task = asyncio.current_task()
        if task is not None:
            self._tasks.add(task)
        tune_socket(writer, self.limits)
        peer = writer.get_extra_info("peername")
        name = f"{self.kind}:{peer[0]}:{peer[1]}" if peer else self.kind
        self.served += 1
        client = Client(self.served, name, Channel(name, writer, self.limits, self.clock))
        client.authorized = not self.auth_required
        self.clients[client.id] = client
        for data in self.greeting(client):
            client.channel.event(data)
        sender = asyncio.create_task(client.channel.run(), name=f"{name}-send")
        reading = asyncio.create_task(self.serve_input(reader, client), name=f"{name}-read")
        try:
            await asyncio.wait({sender, reading}, return_when=asyncio.FIRST_COMPLETED)
        finally:
            client.channel.close(client.channel.closed or "disconnected")
            for t in (sender, reading):
                t.cancel()
            for t in (sender, reading):
                with contextlib.suppress(asyncio.CancelledError, Exception):
                    await t
            self.clients.pop(client.id, None)
            reason = client.channel.closed or "disconnected"
            if reason.startswith("not reading"):
                self.dropped = [*self.dropped[-19:], f"{name}: {reason}"]
            with contextlib.suppress(Exception):
                writer.close()
            if task is not None:
                self._tasks.discard(task)

    def stats(self) -> dict:
        return {
            "port": self.port,
            "clients": [c.channel.stats() for c in self.clients.values()],
            "served": self.served,
            "dropped": list(self.dropped),
        }
