"""The 3D scene a browser device draws itself (three.js on ``/camera``): the meshes once,
as GLB, and what moves or changes rarely (registration, targets) as JSON.

Why the device draws it and viser does not: the device page must draw each video frame
with that frame's own pose in one animation frame (no swim), and a viser client in an
iframe cannot be synchronised with the page's video (docs/design.md, *The device page*).
The meshes and colours are the 3D view's own (``bodies.py``): one cortex shading, one
scalp, one coil. The cortex and scalp are in the MRI frame and the coil in its own, so a
new registration or coil pose moves them without a new download.
"""

from __future__ import annotations

from typing import Any

import numpy as np
import trimesh

from navapp.anatomy import Anatomy
from navapp.config import Rig
from navapp.geometry import as_list
from navapp.server.scene.bodies import (
    AXIS_M,
    BLUE,
    COIL_OPACITY,
    COIL_RGB,
    GREEN,
    PENDING,
    SCALP_OPACITY,
    SCALP_RGB,
    STIM,
    brain_mesh,
    rig_coil,
)

COIL_PREFIX = "coil_"  # GLB node names of the coil's parts (coil frame)


def scene_glb(anatomy: Anatomy, rig: Rig) -> bytes:
    """GLB with the nodes ``cortex`` (sulcal shading as vertex colours) and ``scalp`` (MRI
    frame, metres) and ``coil_<part>`` (coil frame: the 3D view's coil for ``rig``, its
    tags' mounts included)."""
    scene = trimesh.Scene()
    cortex = brain_mesh(anatomy.cortex.vertices, anatomy.cortex.faces, anatomy.cortex_sulc)
    scene.add_geometry(cortex, geom_name="cortex", node_name="cortex")
    scalp = trimesh.Trimesh(anatomy.scalp.vertices, anatomy.scalp.faces, process=False)
    scene.add_geometry(scalp, geom_name="scalp", node_name="scalp")
    for part in rig_coil(rig)[0]:
        mesh = trimesh.Trimesh(part.vertices, part.faces, process=False)
        name = COIL_PREFIX + part.name
        scene.add_geometry(mesh, geom_name=name, node_name=name)
    return scene.export(file_type="glb", include_normals=True)


def scene_state(
    T_head_mri: np.ndarray, targets: dict[str, Any], active_id: str | None, pending: Any
) -> dict:
    """The slow parts of the device's scene, in the head frame: the registration, the
    targets (point and desired axis), the pending target, and the colours of each part."""
    out = []
    for tid, t in targets.items():
        th = t.in_head(T_head_mri)
        out.append(
            {
                "id": tid,
                "name": t.name,
                "point_head": th.point_head.tolist(),
                "axis_head": th.axis_head.tolist(),
                "active": tid == active_id,
            }
        )
    pend = None
    if pending is not None:
        pend = pending.target.in_head(T_head_mri).point_head.tolist()
    return {
        "T_head_mri": as_list(T_head_mri),
        "targets": out,
        "pending_head": pend,
        "axis_m": list(AXIS_M),
        "style": {
            "scalp": {"rgb": SCALP_RGB, "opacity": SCALP_OPACITY},
            "coil": {"rgb": COIL_RGB, "opacity": COIL_OPACITY},
            "stim": STIM,
            "axis": STIM,  # the coil axis is drawn in the stimulation point's colour
            "target": BLUE,
            "active": GREEN,
            "pending": PENDING,
        },
    }
