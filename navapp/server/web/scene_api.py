"""``/api/scene``: the scene a browser device draws itself (``scene/device_scene.py``): the
meshes as GLB, made once per anatomy, and the registration and targets as JSON."""

from __future__ import annotations

import asyncio

from aiohttp import web

from navapp.server.scene.device_scene import scene_glb, scene_state
from navapp.server.web.request import APP_KEY

# "made": (the anatomy, the rig, the future of their GLB). The coil is drawn from the rig's
# tags, so a calibrated rig (``NavApp.use_rig``) makes a new one. The objects themselves
# are held, not their id(): an id can be reused once the old object is freed.
GLB_KEY = web.AppKey("scene_glb", dict)


async def head_glb(request: web.Request) -> web.Response:
    """The cortex, scalp and coil meshes (about 1 MB); a page loads them once."""
    app = request.app[APP_KEY]
    cache = request.app[GLB_KEY]
    anatomy, rig = app.anatomy, app.rig
    made = cache.get("made")
    if made is None or made[0] is not anatomy or made[1] is not rig:  # one export, shared
        loop = asyncio.get_running_loop()
        job = loop.run_in_executor(app.request_pool, scene_glb, anatomy, rig)
        made = cache["made"] = (anatomy, rig, job)
    data = await asyncio.shield(made[2])
    return web.Response(body=data, content_type="model/gltf-binary")


async def state(request: web.Request) -> web.Response:
    app = request.app[APP_KEY]
    body = scene_state(app.navigator.T_head_mri, app.targets, app.active_id, app.pending)
    return web.json_response(body)
