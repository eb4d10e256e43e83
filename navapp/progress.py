"""Progress bars of the long commands (`simulate`, `track`, `register`, `bench`, `calibrate`, `qa`).

One helper so every command draws the same bar (tqdm, installed with viser) on stderr,
and none when stderr is not a terminal: a log file or a test's captured output gets no
carriage-return litter, and stdout stays the command's figures alone.
"""

from __future__ import annotations

import sys
from collections.abc import Iterable, Iterator
from typing import TypeVar

from tqdm import tqdm

T = TypeVar("T")


def wanted(enabled: bool = True) -> bool:
    """A bar is drawn only when asked for and stderr is a terminal."""
    return enabled and sys.stderr.isatty()


def progress(
    items: Iterable[T],
    total: int | None = None,
    desc: str = "",
    unit: str = "frame",
    *,
    enabled: bool = True,
) -> Iterator[T]:
    """``items``, drawing a bar on stderr as they are consumed (``total``: when known)."""
    if not wanted(enabled):
        yield from items
        return
    bar = tqdm(
        items, total=total, desc=desc, unit=unit, file=sys.stderr, leave=False, dynamic_ncols=True
    )
    try:
        yield from bar
    finally:
        bar.close()


class Bar:
    """A bar advanced by hand (``update``) for work that is not one loop in the caller."""

    def __init__(self, total: int | None, desc: str, unit: str = "frame", *, enabled: bool = True):
        self._bar = (
            tqdm(
                total=total, desc=desc, unit=unit, file=sys.stderr, leave=False, dynamic_ncols=True
            )
            if wanted(enabled)
            else None
        )

    def update(self, n: int = 1) -> None:
        if self._bar is not None:
            self._bar.update(n)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()

    def __enter__(self) -> Bar:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
