"""The Unity-compatible stream: newline-delimited JSON over TCP (default port 5005).

Server to client: a ``hello`` line, the ``targets`` list, then one ``pose`` line per tracking
update (at most the client's rate; a slow client skips updates), with ``pulse``, ``targets``,
``ack`` and ``error`` lines as they happen (schema: ``unity.py``). Client to server: JSON
command lines (``unity.parse_command``). A bad line is answered with an ``error`` line and
the connection stays open; a client sending faster than ``MAX_LINES_PER_S`` is simply read
more slowly (TCP pushes back on it), so a flood costs the app almost nothing.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Callable

from navapp.streams import unity
from navapp.streams.fanout import Client, Limits, StreamServer

MAX_LINES_PER_S = 100.0
LINE_BURST = 20.0

CommandHandler = Callable[[unity.Command, Client], list[bytes]]


class UnityServer(StreamServer):
    """JSON lines out, commands in; ``on_command`` runs on the app loop and returns replies."""

    kind = "unity"

    def __init__(
        self,
        host: str,
        port: int,
        on_command: CommandHandler,
        greeting: Callable[[Client], list[bytes]],
        limits: Limits | None = None,
        *,
        auth_required: bool = False,
    ) -> None:
        super().__init__(host, port, limits, auth_required=auth_required)
        self._on_command = on_command
        self._greeting = greeting

    def greeting(self, client: Client) -> list[bytes]:
        return self._greeting(client)

    async def serve_input(self, reader: asyncio.StreamReader, client: Client) -> None:
        buf = bytearray()
        skipping = False  # inside a line longer than the limit: discard up to its end
        tokens, last = LINE_BURST, time.monotonic()
        while True:
            chunk = await reader.read(8192)
            if not chunk:
                return
            buf += chunk
            while True:
                i = buf.find(b"\n")
                if i < 0:
                    if len(buf) > unity.MAX_LINE_BYTES:
                        if not skipping:
                            self._reply(client, self._too_long(client, buf))
                        skipping = True
                        buf.clear()
                    break
                line = bytes(buf[:i]).strip()
                del buf[: i + 1]
                if skipping:
                    skipping = False
                    continue
                if not line:
                    continue
                now = time.monotonic()
                tokens = min(LINE_BURST, tokens + (now - last) * MAX_LINES_PER_S)
                last = now
                if tokens < 1.0:
                    await asyncio.sleep((1.0 - tokens) / MAX_LINES_PER_S)
                    tokens, last = 1.0, time.monotonic()
                tokens -= 1.0
                self._reply(client, self._handle(client, line))

    def _too_long(self, client: Client, start: bytes) -> list[bytes]:
        client.bad_lines += 1
        msg = f"line too long (limit {unity.MAX_LINE_BYTES} bytes): ignored up to its newline"
        return [unity.encode(unity.error(msg, line=bytes(start[:80])))]

    def _handle(self, client: Client, line: bytes) -> list[bytes]:
        client.lines += 1
        try:
            cmd = unity.parse_command(line)
        except unity.CommandError as e:
            client.bad_lines += 1
            return [unity.encode(unity.error(str(e), e.command, e.ref, line))]
        return self._on_command(cmd, client)

    @staticmethod
    def _reply(client: Client, replies: list[bytes]) -> None:
        for r in replies:
            client.channel.event(r)
