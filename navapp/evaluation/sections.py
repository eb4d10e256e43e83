"""What the report sections of ``navapp bench paper`` and ``navapp qa`` share.

Each section (``reprojection``, ``precision``, ``acquisition`` here, ``stimulation`` in
``navapp.paperbench.stimulation``) carries navapp's figures beside the paper's
(``published``) in its JSON, one comparison table, detail tables and plots. Truth, where
a caller has it (the simulator's), adds the columns that need it; without it they say so.
"""

from __future__ import annotations

from collections.abc import Mapping

from navapp.evaluation import published
from navapp.evaluation.tracked import TrackedRun
from navapp.report.document import NEEDS_TRUTH, Section

OWN_POSE = "own pose"  # each tag's own IPPE pose from its detected corners (the paper's eq. 6)

# Labels of the estimators, as tables and plots name them.
LABELS = {OWN_POSE: "own tag pose", "joint": "navapp joint", "paper": "navapp --fusion paper"}


def camera_names(runs: Mapping[str, TrackedRun]) -> list[str]:
    return next(iter(runs.values())).rig.camera_names


def first_run(runs: Mapping[str, TrackedRun]) -> TrackedRun:
    """The run whose detections stand for all (the default fusion's): the detector's
    corners and the own poses hardly differ between runs of one recording."""
    return runs["joint"] if "joint" in runs else next(iter(runs.values()))


def needs_truth_section(key: str, title: str, why: str) -> Section:
    """A section a recording without truth cannot fill, with the paper's figures kept."""
    return Section(
        key,
        title,
        status=NEEDS_TRUTH,
        summary=why,
        data={"published": published.as_json()[key], "navapp": None},
    )
