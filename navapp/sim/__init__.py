"""The synthetic rig: navapp's default frame source and the backbone of its tests.

``SimScene(preset, seed)`` gives the true rig, body poses, camera images and what each
camera really sees; ``simulate(out_dir, preset, frames, seed)`` writes it all as a
recording folder with ground truth under ``truth/`` (docs/design.md).
"""

from navapp.sim.presets import PRESETS, SimParams, get_params
from navapp.sim.recorder import simulate
from navapp.sim.render import CameraTruth, TagTruth
from navapp.sim.scene import SceneState, SimScene

__all__ = [
    "PRESETS",
    "CameraTruth",
    "SceneState",
    "SimParams",
    "SimScene",
    "TagTruth",
    "get_params",
    "simulate",
]
