"""Template assets, subject loading, mesh errors, ray casting and the stimulation point."""

from __future__ import annotations

import json
from pathlib import Path

import nibabel as nib
import numpy as np
import pytest
import trimesh

from navapp.anatomy import TEMPLATE_DIR, Anatomy, AnatomyError, SurfaceIndex, load_mesh
from navapp.anatomy.meshio import load_landmarks
from navapp.geometry import make_T, so3_exp, transform_points
from navapp.targeting import coil_pose, stimulation_point

TEN_TWENTY = [
    "Fp1",
    "Fp2",
    "F7",
    "F3",
    "Fz",
    "F4",
    "F8",
    "T7",
    "C3",
    "Cz",
    "C4",
    "T8",
    "P7",
    "P3",
    "Pz",
    "P4",
    "P8",
    "O1",
    "O2",
]
TEN_TEN_EXTRA = ["AF3", "FC1", "FC3", "FC5", "CP3", "C1", "C5", "FCz", "CPz", "PO7"]


@pytest.fixture(scope="module")
def template() -> Anatomy:
    return Anatomy.load_template()


def test_assets_are_small_loadable_meshes_in_metres() -> None:
    for name in ("lh.pial.ply", "rh.pial.ply", "scalp.ply"):
        path = TEMPLATE_DIR / name
        assert path.stat().st_size < 3_000_000
        mesh = trimesh.load(path, process=False)
        assert isinstance(mesh, trimesh.Trimesh) and len(mesh.faces) > 1000
        assert np.all(np.abs(mesh.vertices) < 0.2)  # metres, head-sized
    readme = (TEMPLATE_DIR / "README.md").read_text()
    assert "fsaverage" in readme and "BSD" in readme and "FreeSurfer" in readme


def test_landmarks_json_interface() -> None:
    data = json.loads((TEMPLATE_DIR / "landmarks.json").read_text())
    fids = data["fiducials"]
    assert set(fids) == {"nasion", "lpa", "rpa"}
    nas, lpa, rpa = (np.array(fids[k]) for k in ("nasion", "lpa", "rpa"))
    # RAS: x to the right ear, y to the nose, z up.
    assert lpa[0] < -0.06 and rpa[0] > 0.06 and nas[1] > 0.07
    assert abs(nas[0]) < 0.01 and abs(lpa[1] - rpa[1]) < 0.01
    eeg = data["eeg"]
    for label in TEN_TWENTY + TEN_TEN_EXTRA:
        assert len(eeg[label]) == 3
    assert eeg["F3"][0] < 0 < eeg["F4"][0] and eeg["Fz"][1] > eeg["Cz"][1] > eeg["Pz"][1]
    assert eeg["Cz"][2] == max(p[2] for p in eeg.values())  # the vertex is on top
    assert set(TEN_TWENTY) <= set(data["eeg_1020"]) and len(data["eeg_1010"]) >= 64


def test_template_geometry(template: Anatomy) -> None:
    assert template.surface_names == ("lh", "rh")
    assert template.surfaces["lh"].vertices[:, 0].mean() < -0.02
    assert template.surfaces["rh"].vertices[:, 0].mean() > 0.02
    assert template.scalp.is_watertight and template.scalp.volume > 0
    # The whole cortex lies inside the scalp, at least a centimetre deep.
    near = template.scalp_index.nearest(template.cortex.vertices)
    assert np.all(template.scalp.contains(template.cortex.vertices[::50]))
    assert near.distance.min() > 0.01
    # Sulcal depth kept for shading: sulci (sulc > 0) lie deeper than gyri.
    sulc = template.cortex_sulc
    assert sulc is not None and sulc.shape == (len(template.cortex.vertices),)
    assert np.median(near.distance[sulc > 0.5]) > np.median(near.distance[sulc < -0.5]) + 0.003
    assert template.cortex.visual.vertex_colors.shape[0] == len(template.cortex.vertices)


def test_eeg_labels_case_and_old_names(template: Anatomy) -> None:
    assert np.allclose(template.eeg_position_mri("t3"), template.eeg_position_mri("T7"))
    assert np.allclose(template.eeg_position_mri("fcz"), template.eeg_position_mri("FCz"))
    with pytest.raises(AnatomyError, match="no EEG position 'X9'"):
        template.eeg_position_mri("X9")


def _write_subject(tmp: Path, template: Anatomy, fmt: str) -> tuple[list[Path], Path]:
    """The template written in a subject's formats, in millimetres."""
    paths = []
    for hemi in ("lh", "rh"):
        m = template.surfaces[hemi]
        if fmt == "freesurfer":
            p = tmp / f"{hemi}.pial"
            nib.freesurfer.write_geometry(str(p), m.vertices * 1000.0, m.faces)
        elif fmt == "gifti":
            p = tmp / f"{hemi}.pial.gii"
            img = nib.gifti.GiftiImage(
                darrays=[
                    nib.gifti.GiftiDataArray(
                        np.float32(m.vertices * 1000.0), intent="NIFTI_INTENT_POINTSET"
                    ),
                    nib.gifti.GiftiDataArray(np.int32(m.faces), intent="NIFTI_INTENT_TRIANGLE"),
                ]
            )
            nib.save(img, str(p))
        else:
            p = tmp / f"{hemi}.{fmt}"
            trimesh.Trimesh(m.vertices * 1000.0, m.faces, process=False).export(p)
        paths.append(p)
    scalp = tmp / ("lh.seghead" if fmt == "freesurfer" else f"scalp.{fmt}")
    if fmt == "freesurfer":
        nib.freesurfer.write_geometry(
            str(scalp), template.scalp.vertices * 1000.0, template.scalp.faces
        )
    elif fmt == "gifti":
        scalp = tmp / "scalp.stl"
        trimesh.Trimesh(template.scalp.vertices * 1000, template.scalp.faces).export(scalp)
    else:
        trimesh.Trimesh(template.scalp.vertices * 1000, template.scalp.faces).export(scalp)
    return paths, scalp


@pytest.mark.parametrize("fmt", ["freesurfer", "gifti", "stl", "obj", "ply"])
def test_load_subject_formats(tmp_path: Path, template: Anatomy, fmt: str) -> None:
    cortex, scalp = _write_subject(tmp_path, template, fmt)
    fids = {k: (v * 1000.0).tolist() for k, v in template.fiducials_mri.items()}
    (tmp_path / "fiducials.json").write_text(json.dumps({"units": "mm", "fiducials": fids}))
    subject = Anatomy.load_subject(cortex, scalp, tmp_path / "fiducials.json")
    assert subject.surface_names == ("lh", "rh")
    for got, want in [
        (subject.surfaces["lh"], template.surfaces["lh"]),
        (subject.scalp, template.scalp),
    ]:
        assert got.vertices.shape == want.vertices.shape  # STL corners merged again
        assert SurfaceIndex(want).nearest(got.vertices).distance.max() < 1e-6
        assert got.volume == pytest.approx(want.volume, rel=1e-5)
    for k in ("nasion", "lpa", "rpa"):
        assert np.allclose(subject.fiducials_mri[k], template.fiducials_mri[k], atol=1e-9)
    # No cap positions in the file: the template's are carried over by the fiducials;
    # on the template itself that puts F3 where the template has it (on its scalp).
    assert subject.eeg_source.startswith("template")
    assert np.linalg.norm(subject.eeg_position_mri("F3") - template.eeg_position_mri("F3")) < 0.008
    assert subject.mri_space is None
    T = coil_pose(
        template.eeg_position_mri("C3") * 1.3, -template.eeg_position_mri("C3"), [0, -1, 0]
    )
    a, b = stimulation_point(template, T), stimulation_point(subject, T)
    assert np.allclose(a.point_head, b.point_head, atol=1e-6)


def test_freesurfer_sulc_is_read_beside_the_surface(tmp_path: Path, template: Anatomy) -> None:
    cortex, scalp = _write_subject(tmp_path, template, "freesurfer")
    n = len(template.surfaces["lh"].vertices)
    for hemi in ("lh", "rh"):
        nib.freesurfer.write_morph_data(str(tmp_path / f"{hemi}.sulc"), np.linspace(-1, 1, n))
    subject = Anatomy.load_subject({"lh": cortex[0], "rh": cortex[1]}, scalp)
    assert subject.cortex_sulc is not None and subject.cortex_sulc.shape == (2 * n,)
    assert subject.fiducials_mri == {} and subject.eeg_mri == {}


def test_units_auto_and_explicit(tmp_path: Path, template: Anatomy) -> None:
    p = tmp_path / "scalp_m.ply"
    template.scalp.export(p)
    assert np.allclose(load_mesh(p).vertices, template.scalp.vertices, atol=1e-6)
    q = tmp_path / "scalp_mm.obj"
    trimesh.Trimesh(template.scalp.vertices * 1000, template.scalp.faces).export(q)
    assert np.allclose(load_mesh(q).vertices, template.scalp.vertices, atol=1e-6)
    assert np.allclose(load_mesh(q, "m").vertices, template.scalp.vertices * 1000, atol=1e-3)
    r = tmp_path / "scalp_mm.stl"
    trimesh.Trimesh(template.scalp.vertices * 1000, template.scalp.faces).export(r)
    assert np.allclose(load_mesh(r).bounds, template.scalp.bounds, atol=1e-6)


def test_mesh_errors(tmp_path: Path, template: Anatomy) -> None:
    with pytest.raises(AnatomyError, match="no such mesh file"):
        load_mesh(tmp_path / "missing.ply")
    (tmp_path / "empty.stl").write_bytes(b"")
    with pytest.raises(AnatomyError, match="empty file"):
        load_mesh(tmp_path / "empty.stl")
    (tmp_path / "junk.ply").write_text("hello")
    with pytest.raises(AnatomyError, match=r"junk\.ply: not a mesh"):
        load_mesh(tmp_path / "junk.ply")
    trimesh.points.PointCloud(np.random.default_rng(0).normal(size=(10, 3))).export(
        tmp_path / "cloud.ply"
    )
    with pytest.raises(AnatomyError, match=r"cloud\.ply"):
        load_mesh(tmp_path / "cloud.ply")
    open_scalp = trimesh.Trimesh(template.scalp.vertices, template.scalp.faces[10:])
    open_scalp.export(tmp_path / "open.ply")
    cortex, _ = _write_subject(tmp_path, template, "ply")
    with pytest.raises(AnatomyError, match=r"open.ply: scalp is not closed \(\d+ boundary"):
        Anatomy.load_subject(cortex, tmp_path / "open.ply")
    (tmp_path / "bad.json").write_text(
        json.dumps({"fiducials": {"nasion": [0, 0], "lpa": [1, 0, 0], "rpa": [2, 0, 0]}})
    )
    with pytest.raises(AnatomyError, match=r"bad.json: fiducials.nasion: expected 3"):
        load_landmarks(tmp_path / "bad.json", require_fiducials=False)
    (tmp_path / "two.json").write_text(json.dumps({"fiducials": {"nasion": [0, 0, 0]}}))
    with pytest.raises(AnatomyError, match="missing lpa, rpa"):
        load_landmarks(tmp_path / "two.json", require_fiducials=False)
    assert issubclass(AnatomyError, ValueError)


def test_numpy_fallback_matches_embree(template: Anatomy) -> None:
    fast = template.cortex_index
    slow = SurfaceIndex(template.cortex, use_embree=False)
    assert slow.backend == "numpy"
    rng = np.random.default_rng(4)
    origins = rng.normal(size=(12, 3))
    origins = 0.15 * origins / np.linalg.norm(origins, axis=1, keepdims=True)
    dirs = -origins / np.linalg.norm(origins, axis=1, keepdims=True)
    dirs += rng.normal(scale=0.2, size=dirs.shape)
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    a, b = fast.cast(origins, dirs), slow.cast(origins, dirs)
    assert np.array_equal(a.face, b.face)
    hit = a.face >= 0
    assert hit.sum() >= 8
    assert np.allclose(a.t[hit], b.t[hit], atol=1e-6)


def test_stimulation_point_without_embree_matches(template: Anatomy) -> None:
    slow = Anatomy(template.surfaces, template.scalp.copy(), use_embree=False)
    assert slow.ray_backend == "numpy"
    for label, gap in [("C3", 0.01), ("Fz", -0.002), ("O1", 0.0)]:
        T, _ = _coil_over(template, label, gap)
        a, b = stimulation_point(template, T), stimulation_point(slow, T)
        assert a.hit and b.hit and a.surface == b.surface
        assert np.allclose(a.point_head, b.point_head, atol=1e-6)
        assert a.coil_to_scalp_m == pytest.approx(b.coil_to_scalp_m, abs=1e-6)


def _brute_nearest(mesh: trimesh.Trimesh, pts: np.ndarray) -> np.ndarray:
    tri = mesh.triangles
    return np.array(
        [
            np.linalg.norm(
                trimesh.triangles.closest_point(tri, np.repeat(p[None], len(tri), 0)) - p, axis=1
            ).min()
            for p in pts
        ]
    )


def test_nearest_is_exact(template: Anatomy) -> None:
    rng = np.random.default_rng(5)
    for mesh, index, n, noise in [
        (template.scalp, template.scalp_index, 100, 0.01),
        (template.cortex, template.cortex_index, 20, 0.005),
    ]:
        pts = mesh.vertices[rng.choice(len(mesh.vertices), n)]
        pts = pts + rng.normal(scale=noise, size=pts.shape)
        ours = index.nearest(pts)
        assert np.allclose(ours.distance, _brute_nearest(mesh, pts), atol=1e-12)
        assert np.allclose(np.linalg.norm(ours.point - pts, axis=1), ours.distance)


def _coil_over(template: Anatomy, label: str, gap: float) -> tuple[np.ndarray, np.ndarray]:
    near = template.scalp_index.nearest(template.eeg_position_mri(label)[None, :])
    n = template.scalp_index.smooth_normals(near.face, near.bary)[0]
    return coil_pose(near.point[0] + gap * n, -n, [0.0, -1.0, 0.0]), near.point[0]


def test_stimulation_point_hit_gap_and_depth(template: Anatomy) -> None:
    T, skin = _coil_over(template, "C3", 0.010)
    stim = stimulation_point(template, T)
    assert stim.hit and stim.surface == "lh"
    assert stim.coil_to_scalp_m == pytest.approx(0.010, abs=2e-4)
    assert np.linalg.norm(stim.scalp_point_head - skin) < 5e-4
    axis = T[:3, 2]
    assert stim.coil_to_cortex_m == pytest.approx(stim.coil_to_scalp_m + stim.scalp_to_cortex_m)
    assert np.allclose(stim.point_head, T[:3, 3] + stim.coil_to_cortex_m * axis, atol=1e-6)
    assert 0.010 < stim.scalp_to_cortex_m < 0.035
    assert abs(np.linalg.norm(stim.normal_head) - 1) < 1e-9 and stim.normal_head @ axis < 0
    # The point is on the cortex.
    assert template.cortex_index.nearest(stim.point_head[None, :]).distance[0] < 1e-6


def test_stimulation_point_coil_inside_scalp_and_on_skin(template: Anatomy) -> None:
    T, _ = _coil_over(template, "F4", -0.003)
    stim = stimulation_point(template, T)
    assert stim.coil_to_scalp_m == pytest.approx(-0.003, abs=2e-4)
    T0, _ = _coil_over(template, "F4", 0.0)
    stim0 = stimulation_point(template, T0)
    assert abs(stim0.coil_to_scalp_m) < 2e-4
    assert stim0.scalp_to_cortex_m == pytest.approx(stim.scalp_to_cortex_m, abs=5e-4)


def test_stimulation_point_miss_falls_back_to_nearest(template: Anatomy) -> None:
    T, _ = _coil_over(template, "Cz", 0.02)
    T_away = T @ make_T(so3_exp([np.pi, 0, 0]), np.zeros(3))  # axis pointing out of the head
    stim = stimulation_point(template, T_away)
    assert not stim.hit
    ref, dist, _ = trimesh.proximity.closest_point(template.cortex, T[:3, 3][None, :])
    assert np.allclose(stim.point_head, ref[0], atol=1e-9)
    assert stim.coil_to_cortex_m == pytest.approx(dist[0])
    assert stim.coil_to_scalp_m > 0.015
    assert stimulation_point(template, None) is None


@pytest.mark.parametrize("scale", [1.0, 1.08])
def test_stimulation_point_follows_registration(template: Anatomy, scale: float) -> None:
    T_head_mri = make_T(so3_exp([0.3, -0.5, 1.2]) * scale, [0.1, -0.2, 0.05])
    T_mri, _ = _coil_over(template, "P3", 0.005)
    base = stimulation_point(template, T_mri)
    # The same coil relative to the brain, seen from the head frame.
    R = T_head_mri[:3, :3] / scale
    T_head = make_T(R @ T_mri[:3, :3], transform_points(T_head_mri, T_mri[:3, 3]))
    stim = stimulation_point(template, T_head, T_head_mri)
    assert stim.hit
    assert np.allclose(stim.point_head, transform_points(T_head_mri, base.point_head), atol=1e-6)
    assert stim.coil_to_scalp_m == pytest.approx(base.coil_to_scalp_m * scale, abs=1e-6)
    assert stim.scalp_to_cortex_m == pytest.approx(base.scalp_to_cortex_m * scale, abs=1e-6)
    assert np.allclose(stim.normal_head, R @ base.normal_head, atol=1e-9)
