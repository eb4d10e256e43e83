"""The live app, in three parts whose imports go one way (docs/design.md, *The live app*):

- ``service/``: ``NavApp`` (state, targets, the session journal, the tracking loop) and
  its steps (calibration, browser cameras, drawn views); no aiohttp, no viser;
- ``scene/``: the viser scene (``SceneView``), which imports the service;
- ``web/``: the aiohttp front door (routes, guard, the viser proxy and seal, the live
  channel), which imports the service and the scene it serves.

The per-frame navigation the service runs is the core's ``navapp.pipeline``;
``launch.py`` assembles the parts for ``navapp demo`` and ``navapp run``, and
``viser_private.py`` holds every use of viser's private internals.
"""
