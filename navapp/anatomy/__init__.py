"""Brain and head meshes, landmarks, registration to the head frame.

Frames: meshes and landmarks stay in the MRI frame (metres, RAS); ``T_head_mri`` maps
them into the head frame of docs/design.md. For the template (assets/brain/) the MRI frame is
fsaverage's, which is the head frame when ``T_head_mri`` is the identity.
"""

from navapp.anatomy.errors import AnatomyError, RegistrationError
from navapp.anatomy.meshio import load_landmarks, load_mesh, parse_landmarks
from navapp.anatomy.model import TEMPLATE_DIR, Anatomy
from navapp.anatomy.registration import (
    IcpResult,
    Registration,
    refine_icp,
    register_fiducials,
    split_scale,
)
from navapp.anatomy.surface import SurfaceIndex

__all__ = [
    "TEMPLATE_DIR",
    "Anatomy",
    "AnatomyError",
    "IcpResult",
    "Registration",
    "RegistrationError",
    "SurfaceIndex",
    "load_landmarks",
    "load_mesh",
    "parse_landmarks",
    "refine_icp",
    "register_fiducials",
    "split_scale",
]
