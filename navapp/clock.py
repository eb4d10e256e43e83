"""The session clock: one time line for frames, guidance, pulses, the journal and the streams.

Why one: a pose and a pulse taken at the same instant must carry the same time, whatever
stream or file they end up in. Why monotonic: dwell times, latencies and the stillness
filter take differences of these times, and must not jump when the system clock is set.
Why wall time too: people, exports and other machines read Unix time, so every instant
of the clock also has one (``unix``), read once at the start so it orders like the clock.

The process has one clock, ``SESSION_CLOCK``: every frame source stamps its frames with
``now_s()``. Parts that read the time take a clock (``NavApp``, ``NavigationPipeline``) so a
test can drive one of its own.
"""

from __future__ import annotations

import time
from collections.abc import Callable


class SessionClock:
    """Monotonic seconds since the clock was made, and the Unix time of any of them."""

    def __init__(
        self,
        monotonic: Callable[[], float] = time.monotonic,
        wall: Callable[[], float] = time.time,
    ) -> None:
        self._monotonic = monotonic
        self._zero = monotonic()
        self.zero_unix = wall()  # Unix time (s) of session second 0

    def now_s(self) -> float:
        """Session seconds now."""
        return self._monotonic() - self._zero

    def unix(self, t_s: float) -> float:
        """The Unix time (s) of session second ``t_s``."""
        return self.zero_unix + t_s

    def now_unix(self) -> float:
        """Unix time now, on this clock (the journal's ``t``)."""
        return self.unix(self.now_s())


SESSION_CLOCK = SessionClock()


def now_s() -> float:
    """Session seconds now on the process's clock: the capture stamp of every frame."""
    return SESSION_CLOCK.now_s()
