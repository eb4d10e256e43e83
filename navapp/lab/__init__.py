"""In the lab: pulses from the stimulator (a serial trigger box, an LSL marker stream) and
navapp's Lab Streaming Layer outlets (poses, stimulation point, pulse markers).

IO shell: devices and sockets, each on its own thread or on the app's loop, never on the
tracking thread. A device's pulse is handed to ``NavApp.trigger_pulse`` with its own time,
which logs it with the coil pose at that time (``navapp.pose_history``). ``emg.py`` reads
an EMG amplifier's stream and gives every pulse its MEP (``launch.attach_emg``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

from navapp.lab.lsl_in import LslMarkerTrigger, checked_stream_name
from navapp.lab.triggers import (
    SerialSettings,
    SerialTrigger,
    TriggerError,
    TriggerInput,
    parse_trigger_byte,
)

if TYPE_CHECKING:
    from navapp.lab.lsl_out import LslOutlets
    from navapp.server.service.app import NavApp

__all__ = [
    "Lab",
    "LabOptions",
    "LslMarkerTrigger",
    "SerialSettings",
    "SerialTrigger",
    "TriggerError",
    "TriggerInput",
    "parse_trigger_byte",
]


@dataclass(frozen=True)
class LabOptions:
    """What the command line asked for (``--trigger-serial``, ``--trigger-lsl``, ``--lsl-out``)."""

    serial: SerialSettings | None = None
    lsl_marker: str | None = None  # stream name or type
    lsl_out: bool = False

    def __post_init__(self) -> None:
        if self.lsl_marker is not None:
            checked_stream_name(self.lsl_marker)

    @property
    def any(self) -> bool:
        return self.serial is not None or self.lsl_marker is not None or self.lsl_out


class Lab:
    """The lab devices around one app: made before the loop runs (bad options fail at
    once, naming the option), started on the app's loop, closed with it."""

    def __init__(self, app: NavApp, options: LabOptions) -> None:
        self.app = app
        self.options = options
        self.triggers: list[TriggerInput] = []
        if options.serial is not None:
            self.triggers.append(SerialTrigger(options.serial, self._pulse, app.clock))
        if options.lsl_marker is not None:
            self.triggers.append(LslMarkerTrigger(options.lsl_marker, self._pulse, app.clock))
        self.outlets: LslOutlets | None = None

    def _pulse(self, time_s: float, source: str, label: str) -> None:
        """From a device's thread: the app logs it on its loop."""
        self.app.call_soon(self.app.trigger_pulse, time_s, source, label)

    def start(self) -> None:
        """Start on the app's running loop (after ``NavApp.start``)."""
        self.app.lab = self
        if self.options.lsl_out:
            from navapp.lab.lsl_out import LslOutlets

            self.outlets = LslOutlets(self.app)
            self.outlets.start()
        for t in self.triggers:
            t.start()

    def close(self) -> None:
        for t in self.triggers:
            t.close()
        if self.outlets is not None:
            self.outlets.close()

    def status(self) -> dict:
        """``/api/status`` ``lab``: each trigger input's state and each outlet's."""
        return {
            "triggers": [t.status() for t in self.triggers],
            "outlets": {} if self.outlets is None else self.outlets.status(),
        }

    def banner(self) -> list[str]:
        lines = [f"navapp: trigger {t.source} {t.where}" for t in self.triggers]
        if self.outlets is not None:
            lines.append("navapp: LSL outlets navapp-poses, navapp-stimulation, navapp-pulses")
        return lines
