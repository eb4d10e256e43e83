"""``/api/scene``: the scene a browser device draws itself (``scene/device_scene.py``): the
meshes as GLB, made once per anatomy, and the registration and targets as JSON."""

from __future__ import annotations

import asyncio

from aiohttp import web

from navapp.server.scene.device_scene import scene_glb, scene_state
from navapp.server.web.request import APP_KEY

GLB_KEY = web.AppKey("scene_glb", dict)  # id(anatomy) -> the GLB being made or made


async def head_glb(request: web.Request) -> web.Response:
    """The cortex, scalp and coil meshes (about 1 MB); a page loads them once."""
    app = request.app[APP_KEY]
    cache = request.app[GLB_KEY]
    key = id(app.anatomy)
    if key not in cache:  # concurrent first requests share one export
        loop = asyncio.get_running_loop()
        cache.clear()
        cache[key] = loop.run_in_executor(app.request_pool, scene_glb, app.anatomy)
    data = await asyncio.shield(cache[key])
    return web.Response(body=data, content_type="model/gltf-binary")


async def state(request: web.Request) -> web.Response:
    app = request.app[APP_KEY]
    body = scene_state(app.navigator.T_head_mri, app.targets, app.active_id, app.pending)
    return web.json_response(body)
