"""The push channel: ``/api/live``, a websocket carrying every tracked frame's guidance
and the app's events to the pages (docs/live.md), so no page polls and all show the
same frame's ``GuidanceView``.

Each client has its own latest-value mailbox of ``app.states``: a slow tablet skips
frames, it never builds a backlog nor delays tracking or the other clients. Events
("targets", "registration", "pulse", ...) go through a small queue; when it is full the
oldest is dropped (the next state message carries the pulse count anyway).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
from typing import Any

from aiohttp import web

from navapp.guidance import FRESH_S, pulse_summary
from navapp.pipeline import NavState
from navapp.server.service.app import NavApp

MAX_EVENTS = 32


def state_message(app: NavApp, st: NavState) -> dict:
    """One frame's guidance as sent on the channel, with the app's pulse summary."""
    return {
        "type": "state",
        **st.guidance.to_json(),
        "pulses": pulse_summary(app.pulses, app.intensity_pct_mso),
        "frames_tracked": app.frames_tracked,
        "frames_dropped": app.frames.dropped,  # captured, overwritten before tracking
        "tracking_hz": round(app.tracking_rate.hz(app.clock.now_s()), 2),
        "triggers": [] if app.lab is None else app.lab.status()["triggers"],
        "devices": [] if app.devices is None else app.devices.cameras.states(),
        "sent_unix": app.clock.now_unix(),
    }


def event_message(app: NavApp, what: str) -> dict:
    msg: dict[str, Any] = {"type": "event", "what": what, "sent_unix": app.clock.now_unix()}
    if what == "targets":
        msg["targets"] = app.targets_json()
    elif what in ("pulse", "mep", "intensity"):
        msg["pulses"] = pulse_summary(app.pulses, app.intensity_pct_mso)
    return msg


def hello_message(app: NavApp) -> dict:
    return {
        "type": "hello",
        "fresh_s": FRESH_S,
        "cameras": app.rig.camera_names,
        "targets": app.targets_json(),
        "pulses": pulse_summary(app.pulses, app.intensity_pct_mso),
        "sent_unix": app.clock.now_unix(),
    }


async def live_socket(request: web.Request, app: NavApp) -> web.WebSocketResponse:
    """Serve one client until it leaves (the guard has checked Host, Origin and token)."""
    ws = web.WebSocketResponse(heartbeat=20.0, compress=False, max_msg_size=4096)
    await ws.prepare(request)
    box = app.states.subscribe()
    events: asyncio.Queue[str] = asyncio.Queue(maxsize=MAX_EVENTS)

    def on_change(what: str) -> None:
        if events.full():
            events.get_nowait()
        events.put_nowait(what)

    async def drain() -> None:  # the client says nothing; reading handles close and pings
        async for _ in ws:
            pass

    app.listeners.append(on_change)
    reader = asyncio.create_task(drain())
    state_task: asyncio.Task | None = None
    event_task: asyncio.Task | None = None
    try:
        await ws.send_str(json.dumps(hello_message(app)))
        while not ws.closed:
            state_task = state_task or asyncio.create_task(box.get())
            event_task = event_task or asyncio.create_task(events.get())
            done, _ = await asyncio.wait(
                {state_task, event_task, reader}, return_when=asyncio.FIRST_COMPLETED
            )
            if reader in done:
                break
            if event_task in done:
                what, event_task = event_task.result(), None
                await ws.send_str(json.dumps(event_message(app, what)))
            if state_task in done:
                st, state_task = state_task.result(), None
                await ws.send_str(json.dumps(state_message(app, st)))
                app.latency.add("live_sent", 1000.0 * (app.clock.now_s() - st.timestamp_s))
    except (ConnectionResetError, RuntimeError):
        pass
    finally:
        app.states.unsubscribe(box)
        with contextlib.suppress(ValueError):
            app.listeners.remove(on_change)
        for t in (state_task, event_task, reader):
            if t is not None:
                t.cancel()
        await ws.close()
    return ws
