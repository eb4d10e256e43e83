"""Pulses from the stimulator over a serial line: a USB trigger box, or a microcontroller
on the stimulator's trigger-out, sends a byte (or a line) per pulse.

Each pulse is stamped on the session clock (``navapp.clock``) when its byte arrives, less
a fixed latency the user measured for the device, so the app can take the coil pose at
that instant. The reader runs in its own thread, never on the tracking thread or the
loop. A port that disappears (unplugged, the box reset) is reopened every second; until
then the status says the trigger is lost and the service runs on.
"""

from __future__ import annotations

import threading
from abc import ABC, abstractmethod
from collections.abc import Callable
from dataclasses import dataclass

from navapp.clock import SESSION_CLOCK, SessionClock
from navapp.errors import UserError
from navapp.targeting import MAX_PULSE_LABEL_CHARS

# Called from the input's thread: (session time of the pulse in s, source, label).
PulseCallback = Callable[[float, str, str], None]
RETRY_S = 1.0  # a lost device is looked for again this often


class TriggerError(UserError):
    """A trigger option that cannot work; the message names the option."""


def parse_trigger_byte(text: str) -> int | str | None:
    """``--trigger-byte``: ``any`` (every byte is a pulse: None), ``line`` (every line),
    one character (``T``), or a byte value (``0x01``, ``255``)."""
    t = text.strip()
    if t.lower() in ("any", "line"):
        return None if t.lower() == "any" else "line"
    if len(t) == 1 and not t.isdigit():
        if ord(t) > 127:
            raise TriggerError(f"--trigger-byte: {t!r} is not an ASCII character")
        return ord(t)
    try:
        value = int(t, 0)
    except ValueError:
        raise TriggerError(
            f"--trigger-byte: expected any, line, a character or a byte value (0x01), got {t!r:.20}"
        ) from None
    if not 0 <= value <= 255:
        raise TriggerError(f"--trigger-byte: a byte is 0..255, got {value}")
    return value


def printable(text: str) -> str:
    """A device's text as a pulse label: printable characters only, as long as a label may be."""
    return "".join(c for c in text if c.isprintable())[:MAX_PULSE_LABEL_CHARS].strip()


class TriggerInput(ABC):
    """A device thread that delivers pulses and says whether the device is there.

    ``_connect`` opens the device and ``_read`` waits briefly for pulses; either raising
    means the device is lost, and it is opened again after ``RETRY_S``."""

    source = "manual"

    def __init__(self, on_pulse: PulseCallback, clock: SessionClock = SESSION_CLOCK) -> None:
        self.on_pulse = on_pulse
        self.clock = clock
        self.state = "connecting"  # "connected", "lost"
        self.error: str | None = None
        self.pulses = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name=f"navapp-{self.source}", daemon=True)

    @property
    def where(self) -> str:
        return ""

    def start(self) -> None:
        self._thread.start()

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5.0)
        self._disconnect()

    def status(self) -> dict:
        keys = ("source", "where", "state", "error", "pulses")
        return {k: getattr(self, k) for k in keys}

    def _pulse(self, time_s: float, label: str = "") -> None:
        self.pulses += 1
        self.on_pulse(time_s, self.source, printable(label))

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                self._connect()
                self.state, self.error = "connected", None
                while not self._stop.is_set():
                    self._read()
            except Exception as e:  # any failure of the device: lost, looked for again
                self.state, self.error = "lost", str(e) or type(e).__name__
                self._disconnect()
                self._stop.wait(RETRY_S)

    @abstractmethod
    def _connect(self) -> None:
        """Open the device (raises when it is not there)."""

    @abstractmethod
    def _read(self) -> None:
        """Wait a fraction of a second for pulses and deliver them (raises: device lost)."""

    @abstractmethod
    def _disconnect(self) -> None:
        """Close the device, if open; never raises."""


@dataclass(frozen=True)
class SerialSettings:
    port: str  # /dev/ttyACM0, COM3
    baud: int = 115200
    match: int | str | None = None  # None: every byte; an int: that byte; "line": a line
    latency_s: float = 0.0  # the device's own delay from the pulse to its byte

    def __post_init__(self) -> None:
        if self.baud <= 0:
            raise TriggerError(f"--trigger-baud: expected a positive rate, got {self.baud}")
        if not 0.0 <= self.latency_s < 1.0:
            raise TriggerError(
                f"--trigger-latency-ms: expected 0..1000, got {1000 * self.latency_s:g}"
            )


class SerialTrigger(TriggerInput):
    """Pulses from bytes on a serial port (pyserial)."""

    source = "serial"

    def __init__(
        self, settings: SerialSettings, on_pulse: PulseCallback, clock: SessionClock = SESSION_CLOCK
    ) -> None:
        self.settings = settings
        self._port = None
        self._line = bytearray()
        self._line_s = 0.0  # when the line's first byte arrived: nearest to the pulse
        super().__init__(on_pulse, clock)

    @property
    def where(self) -> str:
        return self.settings.port

    def _connect(self) -> None:
        import serial

        self._line.clear()
        self._port = serial.Serial(self.settings.port, self.settings.baud, timeout=0.2)

    def _disconnect(self) -> None:
        port, self._port = self._port, None
        if port is not None:
            try:
                port.close()
            except Exception as e:  # a port already gone: nothing left to close
                self.error = self.error or str(e)

    def _read(self) -> None:
        port = self._port
        data = port.read(max(1, port.in_waiting))
        arrived_s = self.clock.now_s()
        if not data:
            return
        # Bytes read together arrived one after the other: each 10 bits on the line.
        byte_s = 10.0 / self.settings.baud
        n = len(data)
        for k, b in enumerate(data):
            t_s = arrived_s - (n - 1 - k) * byte_s - self.settings.latency_s
            self._byte(b, t_s)

    def _byte(self, b: int, t_s: float) -> None:
        match = self.settings.match
        if match == "line":
            if b in (10, 13):
                if self._line:
                    self._pulse(self._line_s, self._line.decode("utf-8", "replace"))
                self._line.clear()
            elif len(self._line) < 4096:
                if not self._line:
                    self._line_s = t_s
                self._line.append(b)
        elif match is None or b == match:
            self._pulse(t_s)
