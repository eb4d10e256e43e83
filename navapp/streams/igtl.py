"""OpenIGTLink for 3D Slicer and friends (default port 18944): pyigtl's messages, our server.

Why our own server: pyigtl 0.3's ``OpenIGTLinkServer`` is a ``socketserver.TCPServer``
without threads, so it serves one client at a time from one shared 100-message queue; it
installs SIGINT/SIGTERM handlers in its constructor (so it cannot be built off the main
thread, and would hijack the app's own handlers); ``send_message`` waits by default until a
client took the message; and with ``local_server=False`` it looks up ``eth0`` through an
ioctl whose Python 3 call fails (a ``str`` where ``bytes`` are needed), so it binds
127.0.0.1 or nothing. We keep its message classes (``TransformMessage``, ``StringMessage``,
``pack()``: header, CRC-64) and serve them from an asyncio server with the app's fan-out.

Per tracking update, in one write (so a reader never sees half a frame), header version 1,
timestamp = capture time as Unix time, millimetres:

    HeadToTracker    T_world_head                      (head tracked)
    CoilToTracker    T_world_coil (filtered)           (coil tracked)
    CoilToHead       T_head_coil (filtered)            (head and coil tracked)
    StimPointToHead  origin: stimulation point, z: outward cortex normal, x: coil handle
                     in the tangent plane              (a stimulation point exists)
    TargetToHead     origin: target point, z: desired coil axis, x: desired handle
                                                       (an active target exists)
    MriToHead        T_head_mri, the registration (may carry a scale)

An untracked body's transform is not sent at all (no stale pose, no identity): Slicer keeps
the last one, so the STRING ``TrackingStatus`` (on connect and on every change) says which
are live, e.g. ``HeadToTracker=OK CoilToTracker=MISSING ...``. Pulses come as STRING
``Pulse`` (a JSON object). What clients send is read and discarded.
"""

from __future__ import annotations

import asyncio
import json
import math
import struct
from collections.abc import Callable
from typing import TYPE_CHECKING

import numpy as np
import pyigtl

from navapp.streams.fanout import Client, Limits, StreamServer

if TYPE_CHECKING:
    from navapp.pipeline import NavState
    from navapp.targeting import StimulationEvent

HEADER = struct.Struct(">H12s20sIIQQ")  # version, type, device, timestamp (2), size, CRC
DEVICES = (
    "HeadToTracker",
    "CoilToTracker",
    "CoilToHead",
    "StimPointToHead",
    "TargetToHead",
    "MriToHead",
)


def _mm(T: np.ndarray) -> np.ndarray:
    out = np.array(T, dtype=float)
    out[:3, 3] *= 1000.0
    return out


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """3-vector cross product (``np.cross`` costs ~20 us on 3-vectors)."""
    return np.array(
        [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
    )


def _frame(origin: np.ndarray, z: np.ndarray, x_hint: np.ndarray) -> np.ndarray:
    """Right-handed frame at ``origin`` with +z along ``z`` and +x towards ``x_hint``."""
    z = z / math.sqrt(z @ z)
    x = x_hint - (x_hint @ z) * z
    if x @ x < 1e-18:
        x = _cross(z, np.array([0.0, 0.0, 1.0] if abs(z[2]) < 0.9 else [1.0, 0.0, 0.0]))
    x = x / math.sqrt(x @ x)
    T = np.eye(4)
    T[:3, 0], T[:3, 1], T[:3, 2], T[:3, 3] = x, _cross(z, x), z, origin
    return T


def frame_transforms(st: NavState) -> dict[str, np.ndarray]:
    """The transforms (metres) of one ``NavState`` that are live, by device name."""
    out: dict[str, np.ndarray] = {}
    if st.T_world_head is not None:
        out["HeadToTracker"] = st.T_world_head
    if st.T_world_coil is not None:
        out["CoilToTracker"] = st.T_world_coil
    if st.T_head_coil is not None:
        out["CoilToHead"] = st.T_head_coil
        if st.stim is not None:
            out["StimPointToHead"] = _frame(
                st.stim.point_head, st.stim.normal_head, st.T_head_coil[:3, 0]
            )
    if st.target is not None:
        t = st.target.in_head(st.T_head_mri)
        out["TargetToHead"] = _frame(t.point_head, t.axis_head, t.handle_head)
    out["MriToHead"] = st.T_head_mri
    return out


def pack_frame(transforms: dict[str, np.ndarray], time_unix: float) -> bytes:
    """TRANSFORM messages (millimetres) of one update, concatenated."""
    return b"".join(
        pyigtl.TransformMessage(_mm(T), timestamp=time_unix, device_name=name).pack()
        for name, T in transforms.items()
    )


def status_text(live: dict[str, np.ndarray]) -> str:
    return " ".join(f"{d}={'OK' if d in live else 'MISSING'}" for d in DEVICES)


def pack_string(device: str, text: str, time_unix: float | None = None) -> bytes:
    """A STRING message; ASCII only (pyigtl 0.3 fails on other text: it catches the wrong
    exception when falling back to UTF-8)."""
    ascii_text = text.encode("ascii", "replace").decode("ascii")
    return pyigtl.StringMessage(ascii_text, timestamp=time_unix, device_name=device).pack()


def pulse_text(ev: StimulationEvent, seq: int, target_id: str | None) -> str:
    e = ev.errors
    return json.dumps(
        {
            "seq": seq,
            "time_s": round(ev.time_s, 6),
            "time_unix": None if ev.time_unix is None else round(ev.time_unix, 6),
            "label": ev.label,
            "on_target": bool(ev.on_target),
            "target": target_id,
            "distance_mm": None if e is None else round(e.distance_mm, 3),
            "stim_point_head_mm": None
            if ev.stim is None
            else [round(1000.0 * v, 3) for v in ev.stim.point_head],
        }
    )


class IgtlServer(StreamServer):
    """OpenIGTLink server for many clients: frames latest-value, STRING events queued."""

    kind = "igtl"

    def __init__(
        self,
        host: str,
        port: int,
        greeting: Callable[[Client], list[bytes]],
        limits: Limits | None = None,
    ) -> None:
        super().__init__(host, port, limits)
        self._greeting = greeting

    def greeting(self, client: Client) -> list[bytes]:
        return self._greeting(client)

    async def serve_input(self, reader: asyncio.StreamReader, client: Client) -> None:
        """Read and discard whole messages; a header that is not OpenIGTLink ends the
        connection (the stream cannot be resynchronised)."""
        while True:
            try:
                head = await reader.readexactly(HEADER.size)
            except asyncio.IncompleteReadError:
                return
            _, mtype, _, _, _, size, _ = HEADER.unpack(head)
            name = mtype.rstrip(b"\0")
            if not name or not all(48 <= b <= 57 or 65 <= b <= 90 or b == 95 for b in name):
                client.bad_lines += 1
                client.channel.close(f"not OpenIGTLink (message type {mtype[:12]!r})")
                return
            client.lines += 1
            while size > 0:
                chunk = await reader.read(min(size, 65536))
                if not chunk:
                    return
                size -= len(chunk)
