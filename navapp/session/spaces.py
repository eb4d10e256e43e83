"""The coordinate spaces of the exports and each vendor's coil axes, converted one way.

navapp's coil frame (``targeting.py``): +z along the coil axis into the head, +x along the
handle, y = z x x. The other tools name the same coil with other axes, so a pose
``T_mri_coil`` becomes theirs by a fixed right-multiplied rotation, ``R_vendor = R @ C``:

- **Brainsight** (simnibs ``simnibs/utils/nnav.py``, ``brainsight._simnibs2brainsight``:
  ``pose_simnibs = pose_brainsight @ diag(-1, 1, -1)``; SimNIBS's coil z points into the
  head and its y "is a prolongation of the handle", simnibs
  ``docs/documentation/sim_struct/position.rst``): x = navapp y, y = navapp x (the
  handle), z = -navapp z (out of the head).
- **Localite** (the same file, ``localite._simnibs2localite``: ``pose_simnibs =
  pose_localite @ [[0,0,1],[0,-1,0],[1,0,0]]``): x = navapp z (into the head),
  y = -navapp x (away from the handle), z = -navapp y.

Both are millimetres in the image's RAS frame (Brainsight ``NIfTI:*`` systems, Localite
``coordinateSpace="RAS"``); Localite's ``LPS`` flips x and y (``_lps2ras``).

navapp's MRI frame is the brain meshes' frame: for the template, fsaverage's surface RAS,
which is MNI305 (``anatomy/model.py``); ``T_head_mri`` maps it into the head frame.
"""

from __future__ import annotations

import numpy as np

from navapp.geometry import make_T, transform_points
from navapp.targeting import coil_pose

# R_vendor = R_navapp @ C (columns: the vendor's coil axes in navapp's coil frame).
C_BRAINSIGHT = np.array([[0.0, 1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, -1.0]])
C_LOCALITE = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
LPS_FROM_RAS = np.diag([-1.0, -1.0, 1.0])  # its own inverse

MRI_SPACES = {"mni305": "MNI305", None: "subject"}  # Anatomy.mri_space -> export label
TEMPLATE_SPACE = "MNI305"
FRAME_TEXT = {
    "head": "navapp head frame (RAS from the head tags: x to the right ear, y to the nose, "
    "z up), mm",
    "MNI305": "MRI frame of the template brain: fsaverage surface RAS = MNI305, mm",
    "subject": "MRI frame of the subject's own MRI (the meshes' RAS), mm",
}
COIL_AXES_TEXT = "navapp coil axes: +z into the head along the coil axis, +x along the handle"


def mri_space_label(mri_space: str | None) -> str:
    """The export label of an ``Anatomy.mri_space`` (``MNI305`` or ``subject``)."""
    return MRI_SPACES.get(mri_space, "subject")


def rigid_mri_pose(T_head_coil: np.ndarray, T_head_mri: np.ndarray | None) -> np.ndarray:
    """``T_mri_coil`` (metres): ``inv(T_head_mri) @ T_head_coil``. A registration with a
    scale maps the coil axes to non-unit, slightly skewed ones; the pose keeps the mapped
    origin and axis and makes the handle orthogonal to it (as ``Target.in_head`` does the
    other way), so every export holds a rotation. Rigid registrations: exactly the product."""
    T = np.asarray(T_head_coil, float)
    if T_head_mri is None:
        return T.copy()
    T_mri_head = np.linalg.inv(np.asarray(T_head_mri, float))  # may scale
    L = T_mri_head[:3, :3]
    return coil_pose(transform_points(T_mri_head, T[:3, 3]), L @ T[:3, 2], L @ T[:3, 0])


def to_vendor_mm(T_mri_coil: np.ndarray, C: np.ndarray) -> np.ndarray:
    """A navapp pose (metres, navapp axes) as a vendor's 4x4: millimetres, its axes."""
    T = np.asarray(T_mri_coil, float)
    return make_T(T[:3, :3] @ C, T[:3, 3] * 1e3)


def from_vendor_mm(M: np.ndarray, C: np.ndarray) -> np.ndarray:
    """A vendor's 4x4 (millimetres, its axes) as a navapp pose (metres, navapp axes); the
    rotation is the one nearest the file's 3x3 block, which a file with 3 or 4 decimals
    holds only to about 1e-3."""
    M = np.asarray(M, float)
    U, _, Vt = np.linalg.svd(M[:3, :3])
    return make_T(U @ Vt @ C.T, M[:3, 3] * 1e-3)


ROTATION_TOL = 1e-2  # Brainsight 8 writes 3 decimals: its blocks are orthonormal to ~2e-3


def rotation_problem(R: np.ndarray, tol: float = ROTATION_TOL) -> str | None:
    """Why a 3x3 block is not a rotation (orthonormal columns, right-handed), or None."""
    R = np.asarray(R, float)
    err = float(np.max(np.abs(R.T @ R - np.eye(3))))
    if err > tol:
        return f"the 3x3 block is not orthonormal (off by {err:.3g})"
    if np.linalg.det(R) < 0:
        return "the 3x3 block is a reflection (left-handed axes)"
    return None
