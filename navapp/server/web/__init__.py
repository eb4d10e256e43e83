"""The front door: one aiohttp port for the pages, the JSON API, frame streams, the live
channel and viser. ``server.py`` assembles it (``Server``, the route table); handlers by
resource in ``pages``, ``targets``, ``session``, ``cameras``, ``calibration`` and
``viser_proxy``; ``request``, ``middleware`` and ``guard`` are what they all pass through;
``viser_seal`` keeps viser reachable through here only."""
