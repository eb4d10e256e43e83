"""What the session folder records, over HTTP: pulses, the registration steps, the
session's exports (navapp's CSV and JSON, Brainsight, Localite, BIDS) and live recordings."""

from __future__ import annotations

import asyncio
import dataclasses

from aiohttp import web

from navapp import session as session_io
from navapp.server.service.errors import AppError, NotFoundError
from navapp.server.web.request import APP_KEY, read_json


async def pulse(request: web.Request) -> web.Response:
    data = await read_json(request)
    label = data.get("label", "")
    if not isinstance(label, str):
        raise AppError("label: expected a string")
    ev = request.app[APP_KEY].log_pulse(label)
    return web.json_response(ev.to_json(), status=201)


async def pulses(request: web.Request) -> web.Response:
    """Each pulse's event, with ``mep_uv``: its accepted MEP (null: no EMG, not yet
    measured, or rejected; ``mep.rejected`` says why)."""
    rows = []
    for ev in request.app[APP_KEY].pulses:
        rows.append(ev.to_json() | {"mep_uv": None if ev.mep is None else ev.mep.accepted_uv})
    return web.json_response(rows)


async def motor(request: web.Request) -> web.Response:
    """The motor map (MRI frame, mm), hotspot, CoG, Rossini count and last MEP."""
    app = request.app[APP_KEY]
    pulses = list(app.pulses)  # taken on the loop, where pulses change
    loop = asyncio.get_running_loop()
    view = await loop.run_in_executor(app.request_pool, app.motor_map, pulses)
    return web.json_response(
        view.to_json() | {"emg": None if app.emg is None else app.emg.status()}
    )


async def intensity(request: web.Request) -> web.Response:
    """``{"intensity_pct_mso": 55}`` (null: unknown): the output the next pulses carry."""
    data = await read_json(request)
    if "intensity_pct_mso" not in data:
        raise AppError("intensity_pct_mso: missing (% of maximum stimulator output, or null)")
    app = request.app[APP_KEY]
    app.set_intensity(data["intensity_pct_mso"])
    return web.json_response({"intensity_pct_mso": app.intensity_pct_mso})


async def registration(request: web.Request) -> web.Response:
    app = request.app[APP_KEY]
    action = request.match_info.get("action")
    if request.method == "GET":
        return web.json_response(app.registration.to_json())
    data = await read_json(request)
    if action == "fiducial":
        name = data.get("name")
        if not isinstance(name, str):
            raise AppError("name: expected a fiducial name (nasion, lpa, rpa)")
        app.digitize_fiducial(name)
    elif action == "scalp":
        app.collect_scalp_point()
    elif action == "compute":
        await app.compute_registration()
    elif action == "accept":
        app.accept_registration()
    elif action == "clear":
        app.clear_points()
    else:
        raise NotFoundError(f"unknown registration action {action!r}")
    return web.json_response(app.registration.to_json())


async def session_export(request: web.Request) -> web.Response:
    app = request.app[APP_KEY]
    return web.json_response(
        {
            "rig_cameras": app.rig.camera_names,
            "registration": app.registration.to_json()
            | {"T_head_mri": app.navigator.T_head_mri.tolist()},
            "targets": app.targets_json(),
            "pulses": [p.to_json() for p in app.pulses],
        }
    )


async def session_file(request: web.Request) -> web.Response:
    """One export (``session.WEB_FILES``: navapp's CSV and JSON, Brainsight, Localite,
    BIDS), written on a worker from a copy of the state (thousands of pulses take a
    while); the download keeps the file's own name (Localite's carry a time stamp)."""
    app = request.app[APP_KEY]
    name = request.match_info["name"]
    if name not in session_io.WEB_FILES:
        raise NotFoundError(f"unknown export {name!r} ({', '.join(session_io.WEB_FILES)})")
    st = app.session.state
    copy = dataclasses.replace(st, targets=dict(st.targets), pulses=list(st.pulses))
    loop = asyncio.get_running_loop()
    build = session_io.WEB_FILES[name]
    filename, body = await loop.run_in_executor(app.request_pool, build, copy, app.mri_space)
    disposition = f'attachment; filename="{filename}"'
    return web.Response(
        text=body, content_type=CONTENT_TYPES[name.rsplit(".", 1)[1]],
        headers={"Content-Disposition": disposition},
    )  # fmt: skip


CONTENT_TYPES = {
    "csv": "text/csv",
    "json": "application/json",
    "txt": "text/plain",
    "xml": "application/xml",
    "tsv": "text/tab-separated-values",
}


async def recording(request: web.Request) -> web.Response:
    """Start or stop recording the live frames (a folder ``navapp track`` reads)."""
    app = request.app[APP_KEY]
    action = request.match_info.get("action")
    if request.method == "GET":
        return web.json_response(app.recording_json())
    data = await read_json(request)
    if action == "start":
        name = data.get("name")
        if name is not None and not isinstance(name, str):
            raise AppError("name: expected a string")
        return web.json_response(app.start_recording(name), status=201)
    if action == "stop":
        return web.json_response(app.stop_recording())
    raise NotFoundError(f"unknown recording action {action!r} (start, stop)")
