"""``navapp bench paper``: the paper's experiments reproduced on simulated rigs.

``scenes`` holds the rigs (one per experiment), ``experiments`` renders, tracks and
measures them, ``run`` writes the report. The metrics and report sections are
``navapp.evaluation``'s, shared with ``navapp qa``.
"""
