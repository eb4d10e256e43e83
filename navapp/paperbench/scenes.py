"""The simulated rigs of ``navapp bench paper``: one scene per experiment, as the paper ran it.

All use the template scalp placed in the head by a known similarity transform (the
``registration`` preset's head: a registration has something to recover) and the
three cameras most presets share (``OBLIQUE_CAMERAS``: front-left, front-right, behind;
the README's figures were measured on them), with no hands or covered lenses (the paper
measured in a lab). Coil positions are given by 10-10 labels of the template, so "on C3" means the
same on the simulated head and in the registered brain.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from navapp.anatomy import Anatomy
from navapp.geometry import transform_points
from navapp.sim.bodies import T_head_mesh
from navapp.sim.presets import (
    OBLIQUE_CAMERAS,
    REGISTRATION_HEAD,
    SHORT_DIGITIZATION,
    STILL,
    CoilTargetSpec,
    DigitizationSpec,
    Events,
    Motion,
    PointerSpec,
    SimParams,
)

COIL_TAG_ID = 4  # the coil's one tag (presets.CoilSpec)

# The 15 targets, rows as the paper names them. The paper gives no 10-10 positions for
# them; here row A runs across the central region from left to right, B is frontal and
# C parietal, so they spread over the upper scalp as the paper's do. None lies on the
# midline, where the coil axis runs down the fissure between the hemispheres and its
# first cortex hit jumps from one medial wall to the other (or far down) with a tenth of
# a millimetre: a property of "first hit" there, not of the tracking.
STIMULATION_TARGETS = (
    ("A1", "FC5"), ("A2", "FC3"), ("A3", "FC1"), ("A4", "C3"), ("A5", "C1"),
    ("A6", "C2"), ("A7", "C4"), ("A8", "FC2"), ("A9", "FC4"),
    ("B1", "F3"), ("B2", "F1"), ("B3", "F4"),
    ("C1", "CP3"), ("C2", "P1"), ("C3", "P6"),
)  # fmt: skip
# The 5 still positions of the precision experiment: each camera sees the coil tag in
# at least one of them (cam2, behind the head, only in P5).
PRECISION_POSITIONS = (("P1", "F3"), ("P2", "FC1"), ("P3", "F4"), ("P4", "C4"), ("P5", "P4"))
# Where the coil sits while the cameras are moved for the reprojection experiment (all
# three cameras see its tag there).
REPROJECTION_COIL = "CPz"

_LEFT_BACK = (-1.0, -1.0, 0.0)
_RIGHT_BACK = (1.0, -1.0, 0.0)
_BACK = (0.0, -1.0, 0.0)
NO_EVENTS = Events(templates=())
# The head sways as a seated patient's does; the coil stays on its target.
SWAY_COIL_STILL = Motion(coil_static=True)


@dataclass(frozen=True)
class Sizes:
    """How much of each experiment to run: the paper's counts, or ``--quick``'s."""

    distances_m: tuple[float, ...]  # camera-to-tag distances of the reprojection scenes
    frames_per_distance: int
    precision_frames: int  # measurements per still position
    dwell_frames: int  # frames the coil rests on each stimulation target
    move_frames: int  # frames between two targets
    digitization: DigitizationSpec
    acquisition_frames: int
    image_scale: float = 1.0  # of the 1920x1080 cameras (tests render smaller images)


FULL = Sizes(  # 100 images per camera, 100 measurements per position, as the paper
    distances_m=tuple(np.round(np.linspace(0.30, 0.75, 10), 3)), frames_per_distance=10,
    precision_frames=100, dwell_frames=20, move_frames=15, digitization=DigitizationSpec(),
    acquisition_frames=50,
)  # fmt: skip
QUICK = Sizes(
    distances_m=(0.30, 0.45, 0.60, 0.75), frames_per_distance=5, precision_frames=20,
    dwell_frames=5, move_frames=6, acquisition_frames=50,
    digitization=replace(SHORT_DIGITIZATION, pivot_frames=40, pivot_cycles=(1.5, 1.0),
                         move_frames=12, hold_frames=10, sweep_frames=60, sweep_keyframes=30,
                         sweep_turns=3.0, gap_frames=5),
)  # fmt: skip
# The wiring, not the figures: a few frames of everything at 0.4 of the resolution (tests).
TINY = replace(
    QUICK, distances_m=(0.35, 0.7), frames_per_distance=2, precision_frames=3, dwell_frames=2,
    move_frames=2, acquisition_frames=5, image_scale=0.4, digitization=SHORT_DIGITIZATION,
)  # fmt: skip


def _target(anatomy: Anatomy, name: str, label: str) -> CoilTargetSpec:
    """A coil target on the simulated head where the template's 10-10 ``label`` lies,
    handle backwards at 45 deg to the midline (straight back on it)."""
    p_head = transform_points(T_head_mesh(REGISTRATION_HEAD), anatomy.eeg_position_mri(label))
    handle = _LEFT_BACK if p_head[0] < -0.01 else _RIGHT_BACK if p_head[0] > 0.01 else _BACK
    return CoilTargetSpec(name, tuple(float(x) for x in p_head / np.linalg.norm(p_head)), handle)


def _base(name: str) -> SimParams:
    return SimParams(name, head=REGISTRATION_HEAD, events=NO_EVENTS)


def reprojection_scene(anatomy: Anatomy, distance_m: float) -> SimParams:
    """The three cameras moved to ``distance_m`` from the tags (the head centre lies about
    8 cm further), the head swaying, the coil on one target."""
    cams = tuple(replace(c, distance_m=distance_m + 0.08) for c in OBLIQUE_CAMERAS)
    return replace(
        _base(f"paper-reprojection-{round(1000 * distance_m)}mm"),
        cameras=cams,
        coil_targets=(_target(anatomy, REPROJECTION_COIL, REPROJECTION_COIL),),
        motion=SWAY_COIL_STILL,
    )


def precision_scene(anatomy: Anatomy, name: str, label: str) -> SimParams:
    """Head and coil still, the coil on ``label``: only the sensor noise changes."""
    return replace(
        _base(f"paper-precision-{name}"),
        coil_targets=(_target(anatomy, name, label),),
        motion=STILL,
    )


def stimulation_scene(anatomy: Anatomy, sizes: Sizes) -> SimParams:
    """The pointer session (pivot, fiducials, scalp sweep), then the coil resting on each
    of the 15 targets in turn while the head sways."""
    m = sizes
    return replace(
        _base("paper-stimulation"),
        coil_targets=tuple(_target(anatomy, n, lab) for n, lab in STIMULATION_TARGETS),
        pointer=PointerSpec(),
        digitization=m.digitization,
        motion=Motion(
            dwell_frames=(m.dwell_frames, m.dwell_frames),
            move_frames=(m.move_frames, m.move_frames),
            first_dwell_frames=m.dwell_frames,
        ),
    )
