"""What the operator is told after pressing something in the 3D view: a notification to
the client that pressed it (none for a headless caller, ``client=None``)."""

from __future__ import annotations

import contextlib
from collections.abc import Callable
from typing import Any

from navapp.server.service.errors import AppError


def notify(client: Any, title: str, body: str, error: bool = False) -> None:
    if client is None:
        return
    with contextlib.suppress(Exception):  # a client that just left
        client.add_notification(
            title, body, auto_close_seconds=4.0, color="red" if error else "green"
        )


def guarded(client: Any, fn: Callable[..., Any], *args: Any) -> Any:
    """``fn(*args)``, or None with the refusal shown to ``client`` (an ``AppError``)."""
    try:
        return fn(*args)
    except AppError as e:
        notify(client, "Not done", str(e), error=True)
        return None
