"""The app's event loop in a background thread, and polling for a condition: how tests and
benchmarks run the live app in-process and wait for it."""

from __future__ import annotations

import asyncio
import contextlib
import threading
import time
from collections.abc import Callable
from typing import Any


class AppThread:
    """The app's event loop in a background thread, for tests and benchmarks."""

    def __init__(self, main: Callable[[], Any]) -> None:
        self._main = main
        self.loop = asyncio.new_event_loop()
        self._stop: asyncio.Event | None = None
        self.value: Any = None
        self._ready = threading.Event()
        self._error: BaseException | None = None
        self.thread = threading.Thread(target=self._run, daemon=True, name="navapp-loop")

    def _run(self) -> None:
        asyncio.set_event_loop(self.loop)

        async def body() -> None:
            self._stop = asyncio.Event()
            try:
                self.value = await self._main()
            except BaseException as e:
                self._error = e
                self._ready.set()
                raise
            self._ready.set()
            await self._stop.wait()
            closer = getattr(self.value, "close", None)
            if closer is not None:
                await closer()

        with contextlib.suppress(BaseException):
            self.loop.run_until_complete(body())

    def start(self, timeout_s: float = 30.0) -> Any:
        self.thread.start()
        self._ready.wait(timeout_s)
        if self._error is not None:
            raise self._error
        return self.value

    def call(self, fn: Callable, *args: Any, timeout_s: float = 10.0) -> Any:
        """Run ``fn(*args)`` on the app loop (awaiting it if it is a coroutine function)."""

        async def run() -> Any:
            out = fn(*args)
            if asyncio.iscoroutine(out):
                out = await out
            return out

        return asyncio.run_coroutine_threadsafe(run(), self.loop).result(timeout_s)

    def stop(self, timeout_s: float = 10.0) -> None:
        if self._stop is not None:
            self.loop.call_soon_threadsafe(self._stop.set)
        self.thread.join(timeout_s)


def wait_until(pred: Callable[[], bool], timeout_s: float = 20.0, every_s: float = 0.05) -> bool:
    """Poll ``pred`` until it holds (tests); False on timeout."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(every_s)
    return pred()
