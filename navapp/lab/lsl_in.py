"""Pulses from a Lab Streaming Layer marker stream (stimulator software, an experiment
script): each marker is a pulse at its own LSL time, brought onto the session clock.

LSL stamps a sample on the sending machine's ``local_clock``; ``time_correction`` is the
offset to add to bring it onto this machine's ``local_clock`` (measured by liblsl, about
a millisecond), and the session clock's offset from ``local_clock`` is read beside each
sample. The marker's text is the pulse's label. The stream is found by its name or its
type; when it goes away the status says so and it is looked for again.
"""

from __future__ import annotations

from typing import Any

from navapp.clock import SESSION_CLOCK, SessionClock
from navapp.lab.triggers import PulseCallback, TriggerError, TriggerInput

RESOLVE_S = 1.0  # one look for the stream; the input's retry loop looks again


def lsl_to_session_s(lsl_time_s: Any, clock: SessionClock) -> Any:
    """Session seconds of a time (a float, or an array of a chunk's stamps) on this
    machine's LSL clock (``pylsl.local_clock``)."""
    import pylsl

    return lsl_time_s + (clock.now_s() - pylsl.local_clock())


def session_to_lsl_s(t_s: float, clock: SessionClock) -> float:
    """This machine's LSL time of session second ``t_s`` (an outlet's timestamps)."""
    import pylsl

    return t_s + (pylsl.local_clock() - clock.now_s())


def checked_stream_name(stream: str) -> str:
    """``stream`` if it can go into liblsl's query, else a ``TriggerError``."""
    if not stream or any(c in stream for c in "'\"[]"):
        raise TriggerError(
            f"--trigger-lsl: expected a stream name or type without quotes, got {stream!r:.40}"
        )
    return stream


class LslMarkerTrigger(TriggerInput):
    """Pulses from the markers of the LSL stream named (or of the type) ``stream``."""

    source = "lsl"

    def __init__(
        self, stream: str, on_pulse: PulseCallback, clock: SessionClock = SESSION_CLOCK
    ) -> None:
        self.stream = checked_stream_name(stream)
        self._inlet = None
        super().__init__(on_pulse, clock)

    @property
    def where(self) -> str:
        return self.stream

    def _connect(self) -> None:
        import pylsl

        found = pylsl.resolve_bypred(
            f"name='{self.stream}' or type='{self.stream}'", 1, timeout=RESOLVE_S
        )
        if not found:
            raise LookupError(f"no LSL stream named or of type {self.stream!r}")
        # recover=False: a stream that goes away raises LostError, so the status says so.
        self._inlet = pylsl.StreamInlet(found[0], recover=False)
        self._inlet.open_stream(timeout=RESOLVE_S)
        self._inlet.time_correction(timeout=RESOLVE_S)  # the first estimate takes a while

    def _disconnect(self) -> None:
        inlet, self._inlet = self._inlet, None
        if inlet is not None:
            inlet.close_stream()

    def _read(self) -> None:
        sample, lsl_ts = self._inlet.pull_sample(timeout=0.2)
        if sample is None:
            return
        local_ts = lsl_ts + self._inlet.time_correction(timeout=RESOLVE_S)
        self._pulse(lsl_to_session_s(local_ts, self.clock), str(sample[0]))
