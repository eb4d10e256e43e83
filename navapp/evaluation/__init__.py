"""The paper's metrics and the report sections built from them, shared by ``navapp bench
paper`` (simulated rigs, truth known) and ``navapp qa`` (a clinic's own recording).

``published`` holds the paper's figures, ``metrics`` the metrics as functions of arrays,
``tracked`` a recording tracked into samples, ``reprojection``, ``precision`` and
``acquisition`` their report sections (``sections``: what those share).
"""
