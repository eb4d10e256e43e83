"""navapp.memory: freed heap pages go back to the OS (glibc), a no-op elsewhere."""

from __future__ import annotations

import asyncio
from concurrent.futures import ThreadPoolExecutor

import pytest

from navapp import memory


def test_release_free_memory_returns_a_bool():
    assert isinstance(memory.release_free_memory(), bool)


@pytest.mark.skipif(memory._libc_trim() is None, reason="not glibc: nothing to trim")
def test_release_periodically_runs_on_the_executor_until_cancelled(monkeypatch):
    calls = []
    real = memory.release_free_memory
    monkeypatch.setattr(memory, "release_free_memory", lambda: calls.append(1) or real())

    async def main() -> None:
        with ThreadPoolExecutor(1) as pool:
            task = asyncio.create_task(memory.release_periodically(pool, 0.01))
            while len(calls) < 2:
                await asyncio.sleep(0.01)
            task.cancel()
            await asyncio.gather(task, return_exceptions=True)

    asyncio.run(asyncio.wait_for(main(), 10))
    assert len(calls) >= 2
