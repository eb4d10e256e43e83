"""Playwright's Python API driving Debian's Chromium (no browser download is possible).

``chromium(p)`` launches ``/usr/lib/chromium/chromium`` headless with the flags this closed
network needs; tests skip when the package is not installed (``.ci/run`` installs it).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

CHROMIUM = Path("/usr/lib/chromium/chromium")
FLAGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]


def chromium(p: Any, extra_args: list[str] | None = None) -> Any:
    """A headless Debian Chromium under Playwright ``p`` (``sync_playwright()``)."""
    return p.chromium.launch(executable_path=str(CHROMIUM), args=[*FLAGS, *(extra_args or [])])
