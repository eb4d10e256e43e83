"""Long-lived worker threads for image work (decode, detection, refinement).

Tag detectors are made per thread and kept for the life of the process (making
one costs the tag family's decode tables), so threads must not come and go:
every caller shares these pools, one per size, for the life of the process.
"""

from __future__ import annotations

import threading
from concurrent.futures import ThreadPoolExecutor

_POOLS: dict[int, ThreadPoolExecutor] = {}
_LOCK = threading.Lock()


def shared_pool(workers: int) -> ThreadPoolExecutor:
    """The process-wide pool of ``workers`` threads (created on first use)."""
    with _LOCK:
        pool = _POOLS.get(workers)
        if pool is None:
            pool = _POOLS[workers] = ThreadPoolExecutor(workers, thread_name_prefix="navapp-work")
        return pool
