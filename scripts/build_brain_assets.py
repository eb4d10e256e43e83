"""Regenerate assets/brain/ from the fsaverage data that nilearn and mne ship.

Why a script: the template assets must be reproducible from named upstream files, and
their provenance must be checkable. Needs the ``assets`` extra (nilearn, mne); nothing
here is needed at run time. No network: everything read here is inside the wheels.

    python scripts/build_brain_assets.py [--out assets/brain]

Frame of every output: the fsaverage MRI frame (FreeSurfer surface RAS of fsaverage,
which is MNI305 space), metres, RAS: x right ear, y nose, z up. This is navapp's head
frame when ``T_head_mri`` is the identity (docs/design.md).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import mne
import nibabel as nib
import nilearn
import numpy as np
import trimesh
from nilearn.datasets import fetch_surf_fsaverage

REPO = Path(__file__).resolve().parents[1]
HEMIS = {"lh": "left", "rh": "right"}
SKIN_RGBA = (222, 184, 160, 255)


def sulc_to_gray(sulc: np.ndarray) -> np.ndarray:
    """Binary-like curvature shading: light gyri (sulc < 0), dark sulci (sulc > 0)."""
    t = np.clip((np.asarray(sulc, dtype=float) + 1.0) / 2.0, 0.0, 1.0)
    g = np.round(215.0 - 110.0 * t).astype(np.uint8)
    return np.column_stack([g, g, g, np.full_like(g, 255)])


def read_pial(hemi: str) -> tuple[trimesh.Trimesh, np.ndarray]:
    """fsaverage5 pial surface of one hemisphere in metres, and its sulcal depth."""
    fs = fetch_surf_fsaverage("fsaverage5")
    gii = nib.load(fs[f"pial_{HEMIS[hemi]}"])
    verts_mm = gii.agg_data("NIFTI_INTENT_POINTSET")
    faces = gii.agg_data("NIFTI_INTENT_TRIANGLE")
    sulc = np.asarray(nib.load(fs[f"sulc_{HEMIS[hemi]}"]).agg_data(), dtype=np.float32)
    if len(sulc) != len(verts_mm):
        raise SystemExit(f"{hemi}: sulc has {len(sulc)} values for {len(verts_mm)} vertices")
    mesh = trimesh.Trimesh(np.asarray(verts_mm, float) / 1000.0, faces, process=False)
    return mesh, sulc


def read_scalp() -> trimesh.Trimesh:
    """mne's fsaverage head surface (MRI frame, metres), outward-facing."""
    path = Path(mne.__file__).parent / "data" / "fsaverage" / "fsaverage-head.fif"
    (surf,) = mne.read_bem_surfaces(path, verbose="error")
    if surf["coord_frame"] != mne.io.constants.FIFF.FIFFV_COORD_MRI:
        raise SystemExit(f"{path}: expected MRI coordinates, got frame {surf['coord_frame']}")
    mesh = trimesh.Trimesh(surf["rr"], surf["tris"], process=False)
    if not mesh.is_watertight:
        raise SystemExit(f"{path}: head surface is not closed")
    if mesh.volume < 0:
        mesh.invert()
    return mesh


def read_fiducials() -> dict[str, list[float]]:
    """mne's fsaverage nasion, LPA, RPA in the MRI frame, metres."""
    path = Path(mne.__file__).parent / "data" / "fsaverage" / "fsaverage-fiducials.fif"
    fids, frame = mne.io.read_fiducials(path, verbose="error")
    if frame != mne.io.constants.FIFF.FIFFV_COORD_MRI:
        raise SystemExit(f"{path}: expected MRI coordinates, got frame {frame}")
    names = {1: "lpa", 2: "nasion", 3: "rpa"}
    out = {names[int(f["ident"])]: np.asarray(f["r"], float) for f in fids}
    return {k: np.round(out[k], 7).tolist() for k in ("nasion", "lpa", "rpa")}


def read_eeg() -> tuple[dict[str, list[float]], list[str], list[str]]:
    """fsaverage 10-05 positions (MRI frame, metres) and the 10-20 and 10-10 label sets."""
    pos = mne.channels.make_standard_montage("fsaverage_1005").get_positions()["ch_pos"]
    l1020 = list(mne.channels.make_standard_montage("fsaverage_1020").get_positions()["ch_pos"])
    l1010 = list(mne.channels.make_standard_montage("fsaverage_1010").get_positions()["ch_pos"])
    eeg = {k: np.round(np.asarray(v, float), 7).tolist() for k, v in pos.items()}
    return eeg, l1020, l1010


def format_landmarks(landmarks: dict) -> str:
    """JSON with one landmark per line: diff-friendly and still small."""
    lines = ["{"]
    items = list(landmarks.items())
    for i, (key, value) in enumerate(items):
        comma = "," if i < len(items) - 1 else ""
        if isinstance(value, dict) and value and all(isinstance(v, list) for v in value.values()):
            inner = [f"  {json.dumps(k)}: {json.dumps(v)}" for k, v in value.items()]
            lines.append(f" {json.dumps(key)}: {{")
            lines.append(",\n".join(" " + s for s in inner))
            lines.append(f" }}{comma}")
        else:
            lines.append(f" {json.dumps(key)}: {json.dumps(value)}{comma}")
    return "\n".join(lines) + "\n}\n"


def export_ply(mesh: trimesh.Trimesh, path: Path, sulc: np.ndarray | None = None) -> None:
    if sulc is not None:
        mesh.vertex_attributes["sulc"] = np.asarray(sulc, dtype=np.float32)
    data = trimesh.exchange.ply.export_ply(
        mesh, encoding="binary", include_attributes=sulc is not None
    )
    path.write_bytes(data)
    print(
        f"{path.name}: {len(mesh.vertices)} vertices, {len(mesh.faces)} faces, "
        f"{len(data) / 1e6:.2f} MB"
    )


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=REPO / "assets" / "brain")
    args = ap.parse_args(argv)
    out: Path = args.out
    out.mkdir(parents=True, exist_ok=True)

    cortex = []
    for hemi in HEMIS:
        mesh, sulc = read_pial(hemi)
        mesh.visual.vertex_colors = sulc_to_gray(sulc)
        export_ply(mesh, out / f"{hemi}.pial.ply", sulc)
        cortex.append(mesh)
    scalp = read_scalp()
    scalp.visual.vertex_colors = np.tile(np.array(SKIN_RGBA, np.uint8), (len(scalp.vertices), 1))
    export_ply(scalp, out / "scalp.ply")

    fiducials = read_fiducials()
    eeg, l1020, l1010 = read_eeg()
    landmarks = {
        "frame": "fsaverage MRI (surface RAS = MNI305), RAS: x right ear, y nose, z up",
        "units": "m",
        "fiducials": fiducials,
        "eeg": eeg,
        "eeg_1020": l1020,
        "eeg_1010": l1010,
        "source": {
            "nilearn": nilearn.__version__,
            "mne": mne.__version__,
            "fiducials": "mne/data/fsaverage/fsaverage-fiducials.fif",
            "eeg": "mne standard montage fsaverage_1005 (10-05 system)",
        },
    }
    (out / "landmarks.json").write_text(format_landmarks(landmarks))

    # Consistency figures quoted in assets/brain/README.md.
    brain = trimesh.util.concatenate(cortex)
    pq = trimesh.proximity.ProximityQuery(scalp)
    eeg_d = np.abs(pq.signed_distance(np.array(list(eeg.values())))) * 1000
    fid_d = np.abs(pq.signed_distance(np.array(list(fiducials.values())))) * 1000
    inside = pq.signed_distance(brain.vertices) > 0
    depth = np.abs(pq.signed_distance(brain.vertices)) * 1000
    print(
        f"eeg to scalp: median {np.median(eeg_d):.1f} mm, max {eeg_d.max():.1f} mm "
        f"({len(eeg)} labels; 10-20: {len(l1020)}, 10-10: {len(l1010)})"
    )
    print(f"fiducials to scalp: {', '.join(f'{d:.1f}' for d in fid_d)} mm")
    print(
        f"cortex vertices inside the scalp: {inside.mean() * 100:.1f} %, "
        f"min scalp-to-cortex {depth.min():.1f} mm"
    )


if __name__ == "__main__":
    main()
