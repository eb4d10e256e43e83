"""``navapp bench paper``: the paper's experiments reproduced on simulated rigs.

``scenes`` holds the rigs (one per experiment), ``recordings`` renders and tracks them,
``experiments`` (1, 2, 4) and ``stimulation`` (3) measure them, ``run`` writes the
report. The metrics and the other report sections are ``navapp.evaluation``'s, shared
with ``navapp qa``.
"""
