"""``/api/targets``, ``/api/active``: targets, the pending target (a click awaiting the
operator), undo, the active target and CSV import."""

from __future__ import annotations

from aiohttp import web

from navapp.server.service.app import checked_text
from navapp.server.service.errors import AppError, NotFoundError
from navapp.server.web.request import APP_KEY, read_body, read_json, vec3

MAX_CSV_BYTES = 2 * 1024 * 1024


async def list_targets(request: web.Request) -> web.Response:
    return web.json_response(request.app[APP_KEY].targets_json())


async def add_target(request: web.Request) -> web.Response:
    app = request.app[APP_KEY]
    data = await read_json(request)
    name = data.get("name")
    if name is not None and not isinstance(name, str):
        raise AppError("name: expected a string")
    if "label" in data:
        if not isinstance(data["label"], str):
            raise AppError("label: expected a string such as 'C3'")
        tid = app.add_target_label(data["label"], name)
    elif "point_mri" in data:
        tid = app.add_target_mri(vec3(data, "point_mri"), name)
    elif "ray_origin" in data:
        tid = app.add_target_ray(vec3(data, "ray_origin"), vec3(data, "ray_direction"), name)
    else:
        raise AppError("give one of: label, point_mri, or ray_origin with ray_direction")
    if data.get("active") is True:
        app.set_active(tid)
    return web.json_response({"id": tid, **app.targets[tid].to_json()}, status=201)


def _name_field(data: dict) -> str | None:
    """The request's ``name``, checked before anything changes (None when absent)."""
    name = data.get("name")
    if name is None:
        return None
    if not isinstance(name, str):
        raise AppError("name: expected a string")
    checked_text(name.strip(), "name")
    return name


async def change_target(request: web.Request) -> web.Response:
    """PATCH: ``name``, ``thresholds`` (any of its fields, or null for the defaults) and
    ``active: true``; all are checked before any is applied."""
    app = request.app[APP_KEY]
    tid = request.match_info["tid"]
    data = await read_json(request)
    app.get_target(tid)
    name = _name_field(data)
    if name is not None and not name.strip():
        raise AppError("name: a target name cannot be empty")
    if "thresholds" in data:
        app.set_thresholds(tid, data["thresholds"])  # checked in full before it is applied
    if name is not None:
        app.rename_target(tid, name)
    if data.get("active") is True:
        app.set_active(tid)
    return web.json_response({"id": tid, **app.targets[tid].to_json()})


async def pending_target(request: web.Request) -> web.Response:
    """GET: the pending target (or null). POST: make or replace it (``point_mri``, or
    ``ray_origin`` with ``ray_direction``), or adjust it (``nudge_mm``: MRI frame, mm)."""
    app = request.app[APP_KEY]
    if request.method == "POST":
        data = await read_json(request)
        if "nudge_mm" in data:
            app.nudge_pending(vec3(data, "nudge_mm") * 1e-3)
        elif "point_mri" in data:
            app.propose_target_mri(vec3(data, "point_mri"))
        elif "ray_origin" in data:
            app.propose_target_ray(vec3(data, "ray_origin"), vec3(data, "ray_direction"))
        else:
            raise AppError("give one of: point_mri, ray_origin with ray_direction, or nudge_mm")
        return web.json_response({"pending": app.pending_json()}, status=201)
    return web.json_response({"pending": app.pending_json()})


async def pending_action(request: web.Request) -> web.Response:
    """``confirm`` (optional ``name``; the target is not made active) or ``cancel``."""
    app = request.app[APP_KEY]
    action = request.match_info["action"]
    data = await read_json(request)
    if action == "confirm":
        tid = app.confirm_pending(_name_field(data))
        return web.json_response({"id": tid, **app.targets[tid].to_json()}, status=201)
    if action == "cancel":
        app.cancel_pending()
        return web.json_response({"pending": None})
    raise NotFoundError(f"unknown pending action {action!r:.40} (confirm, cancel)")


async def undo_target_change(request: web.Request) -> web.Response:
    """Undo the last rename, delete or thresholds edit."""
    await read_json(request)
    return web.json_response(request.app[APP_KEY].undo())


async def delete_target(request: web.Request) -> web.Response:
    request.app[APP_KEY].delete_target(request.match_info["tid"])
    return web.json_response({"deleted": request.match_info["tid"]})


async def set_active(request: web.Request) -> web.Response:
    data = await read_json(request)
    tid = data.get("id")
    if tid is not None and not isinstance(tid, str):
        raise AppError("id: expected a target id string or null")
    request.app[APP_KEY].set_active(tid)
    return web.json_response({"active": tid})


async def import_targets(request: web.Request) -> web.Response:
    """A targets file as the body, its format told from the content (navapp's targets.csv,
    a name,x,y,z CSV in MNI mm, a Brainsight text export, a Localite InstrumentMarker XML);
    all targets or none."""
    raw = await read_body(request, MAX_CSV_BYTES, "targets file")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as e:
        raise AppError(f"targets file: not UTF-8 text (byte {e.start})") from None
    app = request.app[APP_KEY]
    where = checked_text(request.query.get("name", "targets.csv"), "name", 200)
    ids = await app.import_target_file(text, where)
    return web.json_response({"imported": ids, **app.targets_json()}, status=201)
