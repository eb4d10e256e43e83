"""Give freed heap pages back to the OS, so a long run's resident size shows what is in use.

Why (benchmarks/soak.py, README "Long runs"): every frame set allocates and frees large
short-lived buffers in several threads (decoded frames, AprilTag's work images, JPEG
encodes), and glibc keeps the pages those threads free in its per-thread arenas: after 7
minutes of the demo ~30 MB lay free inside them, and a ``malloc_trim(0)`` released 16 MB of
RSS. Trimming once a minute returns them; it does not stop the steady growth the soak still
measures (memory the AprilTag C library does not free). Elsewhere than glibc: a no-op.
"""

from __future__ import annotations

import asyncio
import ctypes
import ctypes.util
import functools
import sys
from concurrent.futures import Executor

TRIM_PERIOD_S = 60.0


@functools.cache
def _libc_trim():
    """glibc's ``malloc_trim``, or None (not Linux, or another C library such as musl)."""
    if not sys.platform.startswith("linux"):
        return None
    try:
        fn = ctypes.CDLL(ctypes.util.find_library("c") or "libc.so.6").malloc_trim
    except (OSError, AttributeError):
        return None
    fn.argtypes = [ctypes.c_size_t]
    fn.restype = ctypes.c_int
    return fn


def release_free_memory() -> bool:
    """Return the heap's free pages to the OS; True if some were released."""
    fn = _libc_trim()
    return bool(fn(0)) if fn is not None else False


async def release_periodically(executor: Executor, period_s: float = TRIM_PERIOD_S) -> None:
    """``release_free_memory`` every ``period_s``, off the event loop (until cancelled)."""
    if _libc_trim() is None:
        return
    loop = asyncio.get_running_loop()
    while True:
        await asyncio.sleep(period_s)
        await loop.run_in_executor(executor, release_free_memory)
