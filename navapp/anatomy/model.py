"""The anatomy of one session: cortex and scalp meshes with landmarks, in the MRI frame.

Everything here stays in the MRI frame (metres, RAS); ``T_head_mri`` (from registration)
is applied at query time, so re-registering never rebuilds the meshes. For the template,
the MRI frame is fsaverage's (MNI305) and equals the head frame when ``T_head_mri`` is
the identity.
"""

from __future__ import annotations

import functools
import json
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import trimesh

from navapp.anatomy.errors import AnatomyError
from navapp.anatomy.meshio import (
    FIDUCIALS,
    Units,
    load_landmarks,
    load_mesh,
    ply_vertex_property,
    require_closed,
)
from navapp.anatomy.surface import SurfaceIndex
from navapp.geometry import transform_points

TEMPLATE_DIR = Path(__file__).resolve().parents[2] / "assets" / "brain"
TEMPLATE_FILES = {"lh": "lh.pial.ply", "rh": "rh.pial.ply", "scalp": "scalp.ply"}
# Old 10-20 names of the temporal and parietal electrodes -> the 10-10 names stored.
EEG_ALIASES = {"T3": "T7", "T4": "T8", "T5": "P7", "T6": "P8"}


class Anatomy:
    """Cortex (union of surfaces such as both pial hemispheres) and a closed scalp.

    ``surfaces``: name -> mesh (MRI frame, m); ``cortex``: their union; ``cortex_sulc``:
    sulcal depth per cortex vertex (None if unknown), for shading; ``fiducials_mri`` and
    ``eeg_mri``: landmarks (m); ``mri_space``: "mni305" for the template, else None.
    """

    def __init__(
        self,
        surfaces: Mapping[str, trimesh.Trimesh],
        scalp: trimesh.Trimesh,
        fiducials_mri: Mapping[str, np.ndarray] | None = None,
        eeg_mri: Mapping[str, np.ndarray] | None = None,
        *,
        sulc: Mapping[str, np.ndarray | None] | None = None,
        name: str = "subject",
        mri_space: str | None = None,
        eeg_source: str = "file",
        use_embree: bool = True,
    ) -> None:
        if not surfaces:
            raise AnatomyError(f"{name}: no cortex surface given")
        self.name = name
        self.mri_space = mri_space
        self.eeg_source = eeg_source
        self.surfaces = dict(surfaces)
        self.surface_names = tuple(self.surfaces)
        meshes = list(self.surfaces.values())
        self.cortex = trimesh.util.concatenate(meshes) if len(meshes) > 1 else meshes[0].copy()
        self.cortex_surface_of_face = np.concatenate(
            [np.full(len(m.faces), i) for i, m in enumerate(meshes)]
        )
        sulc = sulc or {}
        parts = [sulc.get(k) for k in self.surface_names]
        self.cortex_sulc = (
            np.concatenate([np.asarray(p, float) for p in parts])
            if all(p is not None for p in parts)
            else None
        )
        self.scalp = require_closed(scalp, "scalp")
        self.fiducials_mri = {k: np.asarray(v, float) for k, v in (fiducials_mri or {}).items()}
        self.eeg_mri = {k: np.asarray(v, float) for k, v in (eeg_mri or {}).items()}
        self.cortex_index = SurfaceIndex(self.cortex, use_embree=use_embree)
        self.scalp_index = SurfaceIndex(self.scalp, use_embree=use_embree)
        self.ray_backend = self.cortex_index.backend
        self._inverse_cache: tuple[bytes, np.ndarray] | None = None

    @classmethod
    def load_template(
        cls, asset_dir: str | Path | None = None, *, use_embree: bool = True
    ) -> Anatomy:
        """The fsaverage template of assets/brain/ (see its README for provenance)."""
        d = Path(asset_dir) if asset_dir is not None else TEMPLATE_DIR
        paths = {k: d / f for k, f in TEMPLATE_FILES.items()}
        surfaces = {k: load_mesh(paths[k], "m") for k in ("lh", "rh")}
        sulc = {k: ply_vertex_property(m, "sulc") for k, m in surfaces.items()}
        scalp = load_mesh(paths["scalp"], "m")
        fiducials, eeg = load_landmarks(d / "landmarks.json")
        return cls(
            surfaces,
            scalp,
            fiducials,
            eeg,
            sulc=sulc,
            name="fsaverage",
            mri_space="mni305",
            eeg_source="template",
            use_embree=use_embree,
        )

    @classmethod
    def load_subject(
        cls,
        cortex: Sequence[str | Path] | Mapping[str, str | Path],
        scalp: str | Path,
        landmarks: str | Path | None = None,
        *,
        units: Units = "auto",
        scanner_ras: bool = False,
        template_eeg: bool = True,
        name: str = "subject",
        use_embree: bool = True,
    ) -> Anatomy:
        """A patient's own surfaces (FreeSurfer, GIfTI, STL, OBJ, PLY) in their MRI frame.

        ``cortex``: e.g. ``[lh.pial, rh.pial]`` or ``{"lh": ..., "rh": ...}``; ``scalp``: a
        closed head surface (FreeSurfer ``lh.seghead``, a BEM outer skin); ``landmarks``:
        JSON like assets/brain/landmarks.json in the same frame as the meshes (``units``
        "m" or "mm"). Without EEG positions but with fiducials, ``template_eeg`` carries
        the template's 10-05 positions over by a scaled fiducial fit, projected onto this
        scalp (approximate: a few millimetres, not a measured cap).
        """
        items = (
            cortex.items()
            if isinstance(cortex, Mapping)
            else ((_surface_name(Path(p), i), p) for i, p in enumerate(cortex))
        )
        surfaces = {}
        sulc = {}
        for key, p in items:
            if key in surfaces:
                raise AnatomyError(f"{p}: a second cortex surface named {key!r}")
            mesh = load_mesh(p, units, scanner_ras=scanner_ras)
            surfaces[key] = mesh
            sulc[key] = _freesurfer_sulc(Path(p), len(mesh.vertices))
        head = load_mesh(scalp, units, scanner_ras=scanner_ras)
        fiducials: dict[str, np.ndarray] = {}
        eeg: dict[str, np.ndarray] = {}
        if landmarks is not None:
            fiducials, eeg = load_landmarks(landmarks, require_fiducials=False)
        anatomy = cls(surfaces, head, fiducials, eeg, sulc=sulc, name=name, use_embree=use_embree)
        if not eeg and template_eeg and len(fiducials) == len(FIDUCIALS):
            anatomy._eeg_from_template()
        return anatomy

    def _eeg_from_template(self) -> None:
        from navapp.anatomy.registration import register_fiducials

        t_fids, t_eeg = load_landmarks(TEMPLATE_DIR / "landmarks.json")
        reg = register_fiducials(t_fids, self.fiducials_mri, scaling="isotropic")
        labels = list(t_eeg)
        moved = transform_points(reg.T_head_mri, np.array([t_eeg[k] for k in labels]))
        near = self.scalp_index.nearest(moved)
        self.eeg_mri = {k: near.point[i] for i, k in enumerate(labels)}
        self.eeg_source = "template (fiducial-scaled, projected to this scalp)"

    def eeg_position_mri(self, label: str) -> np.ndarray:
        """Position of a 10-20 / 10-10 / 10-05 label (case-insensitive; T3..T6 accepted)."""
        key = EEG_ALIASES.get(label.upper(), label)
        by_lower = {k.lower(): k for k in self.eeg_mri}
        found = by_lower.get(key.lower())
        if found is None:
            raise AnatomyError(
                f"{self.name}: no EEG position {label!r} ({len(self.eeg_mri)} labels known)"
            )
        return self.eeg_mri[found].copy()

    def nearest_eeg_label(self, point_mri: np.ndarray) -> str | None:
        """The 10-10 position nearest a point (MRI frame), to say where a target is; None
        when the anatomy has none of them. 10-10, not 10-05: its names are the ones
        clinicians know (``C3``, ``FC3``), the 10-05 ones (``FCC3h``) are read as typos."""
        names = [k for k in ten_ten_labels() if k in self.eeg_mri]
        if not names:
            return None
        pos = np.array([self.eeg_mri[k] for k in names])
        d = np.linalg.norm(pos - np.asarray(point_mri, float).reshape(1, 3), axis=1)
        return names[int(np.argmin(d))]

    def mri_from_head(self, T_head_mri: np.ndarray) -> np.ndarray:
        """``inv(T_head_mri)`` (which may carry a scale), cached for the per-frame path."""
        T = np.asarray(T_head_mri, dtype=float)
        key = T.tobytes()
        if self._inverse_cache is None or self._inverse_cache[0] != key:
            self._inverse_cache = (key, np.linalg.inv(T))
        return self._inverse_cache[1]


@functools.cache
def ten_ten_labels() -> tuple[str, ...]:
    """The 10-10 labels (Oostenveld and Praamstra 2001), as listed in the template's
    ``landmarks.json`` (``eeg_1010``)."""
    data = json.loads((TEMPLATE_DIR / "landmarks.json").read_text())
    return tuple(str(k) for k in data["eeg_1010"])


def _surface_name(path: Path, i: int) -> str:
    n = path.name.lower()
    if n.startswith("lh.") or "left" in n or n.startswith("lh_"):
        return "lh"
    if n.startswith("rh.") or "right" in n or n.startswith("rh_"):
        return "rh"
    return f"surface{i}"


def _freesurfer_sulc(path: Path, n_vertices: int) -> np.ndarray | None:
    """``lh.sulc`` beside ``lh.pial`` (FreeSurfer's layout), if it is there and fits."""
    name = path.name
    if not name.startswith(("lh.", "rh.")):
        return None
    sulc = path.with_name(name[:3] + "sulc")
    if not sulc.is_file():
        return None
    import nibabel.freesurfer as fs

    try:
        values = np.asarray(fs.read_morph_data(str(sulc)), dtype=float)
    except (ValueError, OSError):
        return None
    return values if len(values) == n_vertices else None
