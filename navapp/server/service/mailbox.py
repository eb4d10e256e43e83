"""One-slot latest-value hand-offs between the app's stages.

Why not a queue: a stage that falls behind must see the newest value, never a backlog,
so a slow viewer or client can never delay tracking (docs/design.md, NaviNIBS). ``put`` never
blocks and overwrites; ``get`` waits for a value newer than the last one it returned.
"""

from __future__ import annotations

import asyncio
from typing import Generic, TypeVar

T = TypeVar("T")


class Mailbox(Generic[T]):
    """Latest value wins; each ``get`` returns a value not returned before."""

    def __init__(self) -> None:
        self._value: T | None = None
        self._seq = 0
        self._taken = 0
        self._event = asyncio.Event()
        self.dropped = 0  # values overwritten before anyone took them

    def put(self, value: T) -> None:
        """Replace the held value (call on the owning event loop)."""
        if self._seq > self._taken:
            self.dropped += 1
        self._value = value
        self._seq += 1
        self._event.set()

    def peek(self) -> T | None:
        """The newest value, taken or not (None before the first ``put``)."""
        return self._value

    async def get(self) -> T:
        while self._seq == self._taken:
            self._event.clear()
            await self._event.wait()
        self._taken = self._seq
        return self._value  # type: ignore[return-value]


class Broadcast(Generic[T]):
    """Fan-out of one stream to any number of subscribers, each with its own mailbox."""

    def __init__(self) -> None:
        self._subs: list[Mailbox[T]] = []
        self._latest: T | None = None

    def subscribe(self) -> Mailbox[T]:
        box: Mailbox[T] = Mailbox()
        if self._latest is not None:
            box.put(self._latest)
        self._subs.append(box)
        return box

    def unsubscribe(self, box: Mailbox[T]) -> None:
        if box in self._subs:
            self._subs.remove(box)

    @property
    def latest(self) -> T | None:
        return self._latest

    def publish(self, value: T) -> None:
        self._latest = value
        for box in self._subs:
            box.put(value)
