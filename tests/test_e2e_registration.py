"""The registration chain end to end against ground truth, and its failures.

A short rendered ``registration`` session (half-size images, a few frames per step) goes
through the two commands a user runs (``navapp register``, then ``navapp track
--registration``); the workflow's own logic is checked on the scene's true poses with
tracking-sized noise, which needs no rendering. Full-size figures: benchmarks/bench_e2e.py.
"""

from __future__ import annotations

import itertools
import json
import shutil
from dataclasses import replace

import numpy as np
import pytest
import trimesh

from navapp.anatomy import Anatomy
from navapp.anatomy.digitize import (
    DigitizationError,
    DigitizationLogError,
    DigitizationStep,
    digitize_fiducial,
    load_digitization_log,
    parse_digitization_log,
    poses_from_jsonl,
    register_digitization,
)
from navapp.cli import main
from navapp.geometry import inv_T, make_T, so3_exp, transform_points
from navapp.sim import SimScene, get_params, simulate
from navapp.sim.presets import SHORT_DIGITIZATION, Events
from navapp.targeting import stimulation_point

COIL_FRAMES = 10
SHORT = replace(get_params("registration"), digitization=SHORT_DIGITIZATION, events=Events())


@pytest.fixture(scope="module")
def anatomy() -> Anatomy:
    return Anatomy.load_template()


@pytest.fixture(scope="module")
def scene() -> SimScene:
    with SimScene(SHORT, 3, image_scale=0.25) as sc:
        yield sc


@pytest.fixture(scope="module")
def full_scene() -> SimScene:
    """The benchmark's session (120 scalp points); only its true poses are used."""
    with SimScene("registration", 0, image_scale=0.25) as sc:
        yield sc


@pytest.fixture(scope="module")
def rec(tmp_path_factory, scene):
    path = tmp_path_factory.mktemp("e2e") / "rec"
    simulate(path, SHORT, scene.digitization_frames + COIL_FRAMES, 3, image_scale=0.5)
    return path


@pytest.fixture(scope="module")
def registered(rec, tmp_path_factory):
    base = tmp_path_factory.mktemp("reg")
    out = base / "registration.json"
    assert main(["register", str(rec), "--out", str(out), "--report", str(base / "report")]) == 0
    return out


@pytest.fixture(scope="module")
def tracked(rec, registered, tmp_path_factory):
    out = tmp_path_factory.mktemp("track") / "poses.jsonl"
    args = ["track", str(rec), "--out", str(out), "--quiet", "--registration", str(registered)]
    assert main(args) == 0
    return out


def cortex_error_mm(anatomy: Anatomy, T_est: np.ndarray, T_true: np.ndarray) -> np.ndarray:
    v = anatomy.cortex.vertices[::10]
    return np.linalg.norm(transform_points(T_est, v) - transform_points(T_true, v), axis=1) * 1e3


def truth_poses(scene: SimScene, rot_deg: float = 0.1, trans_m: float = 0.2e-3, seed: int = 0):
    """The scene's poses over the session, each perturbed like a tracked pose."""
    rng = np.random.default_rng(seed)
    table = {}
    for f in range(scene.digitization_frames):
        table[f] = {
            k: T
            @ make_T(
                so3_exp(rng.normal(scale=np.radians(rot_deg), size=3)),
                rng.normal(scale=trans_m, size=3),
            )
            for k, T in scene.state(f).T_world_body.items()
        }
    return table


# ---- the simulated session -------------------------------------------------------


@pytest.mark.slow  # rendered recording
def test_recording_has_the_session_log_and_the_truth(rec, scene):
    steps = load_digitization_log(rec / "session.json")
    assert [s.kind for s in steps] == ["pivot", "fiducial", "fiducial", "fiducial", "scalp", "coil"]
    assert [s.name for s in steps[1:4]] == ["nasion", "lpa", "rpa"]
    assert (
        steps[0].divot == "world" and steps[-1].last == scene.digitization_frames + COIL_FRAMES - 1
    )
    assert all(a.last < b.first for a, b in itertools.pairwise(steps))
    reg = json.loads((rec / "truth" / "registration.json").read_text())
    T = np.array(reg["T_head_mri_true"])
    assert np.linalg.norm(T[:3, :3], axis=0) == pytest.approx([1.03] * 3)
    tip = np.array(json.loads((rec / "truth" / "pointer.json").read_text())["tip_pointer"])
    assert 0.12 <= np.linalg.norm(tip) <= 0.15
    rig = json.loads((rec / "rig.json").read_text())
    assert [t["id"] for t in rig["bodies"]["pointer"]["tags"]] == [5, 6]
    line = json.loads((rec / "truth" / "poses.jsonl").read_text().splitlines()[30])
    T_hp = inv_T(np.array(line["T_world_head"])) @ np.array(line["T_world_pointer"])
    np.testing.assert_allclose(T_hp, np.array(line["T_head_pointer"]), atol=1e-9)


def test_scripted_tip_touches_the_fiducials_and_sweeps_the_skin(scene):
    steps = scene.digitization_steps(scene.digitization_frames)
    tip = scene.pointer_tip
    for st in (s for s in steps if s.kind == "fiducial"):
        hold = range(st.first + SHORT.digitization.early_press_frames, st.last + 1)
        pts = [transform_points(scene.state(f).T("head", "pointer"), tip) for f in hold]
        touched = scene.script.touched_head[st.name]
        assert np.max(np.linalg.norm(np.array(pts) - touched, axis=1)) < 1e-9
        # within the operator's error of the template fiducial mapped by the true T_head_mri
        assert np.linalg.norm(touched - scene.head.fiducials_head[st.name]) < 0.004
    sweep = next(s for s in steps if s.kind == "scalp")
    pts = np.array(
        [transform_points(scene.state(f).T("head", "pointer"), tip) for f in sweep.frames]
    )
    _, gap, _ = trimesh.proximity.closest_point(scene.head.mesh, pts)
    assert np.median(gap) < 1e-4 and gap.max() > 0.002  # on the skin, bar one lift
    assert pts[:, 2].min() > -0.03  # the upper head


def test_pivot_swings_about_a_fixed_tip(scene):
    st = scene.digitization_steps(scene.digitization_frames)[0]
    T = np.array([scene.state(f).T_world_body["pointer"] for f in st.frames])
    tips = np.einsum("nij,j->ni", T[:, :3, :3], scene.pointer_tip) + T[:, :3, 3]
    np.testing.assert_allclose(tips, np.broadcast_to(tips[0], tips.shape), atol=1e-9)
    tilt = np.degrees(np.arccos(np.clip(T[:, :3, 2] @ T[0, :3, 2], -1, 1)))
    assert 20.0 < tilt.max() < 40.0


def test_script_does_not_depend_on_the_image_size(scene):
    with SimScene(SHORT, 3, image_scale=0.5) as other:
        for f in (5, 40, scene.digitization_frames - 5):
            np.testing.assert_allclose(
                other.state(f).T_world_body["pointer"], scene.state(f).T_world_body["pointer"]
            )


# ---- the chain on rendered images --------------------------------------------------


@pytest.mark.slow  # rendered recording
def test_register_then_track_against_truth(rec, registered, tracked, anatomy):
    reg = json.loads(registered.read_text())
    for key in ("T_head_mri", "fre_mm", "icp_rms_mm", "tip_pointer", "pivot_rms_mm"):
        assert reg[key] is not None, key
    assert set(reg["fre_mm"]) == {"nasion", "lpa", "rpa"}
    truth = json.loads((rec / "truth" / "registration.json").read_text())
    T_true = np.array(truth["T_head_mri_true"])
    tip_true = np.array(json.loads((rec / "truth" / "pointer.json").read_text())["tip_pointer"])
    assert np.linalg.norm(np.array(reg["tip_pointer"]) - tip_true) < 0.6e-3
    assert reg["pivot_rms_mm"] < 1.0
    assert reg["scale"][0] == pytest.approx(1.03, abs=0.006)
    err = cortex_error_mm(anatomy, np.array(reg["T_head_mri"]), T_true)
    assert err.mean() < 1.0 and err.max() < 2.0
    assert 0.0 < reg["icp_rms_mm"] < 1.0 and reg["n_scalp_points"] >= 15

    coil = load_digitization_log(rec / "session.json")[-1]
    true_hc = {}
    for line in (rec / "truth" / "poses.jsonl").read_text().splitlines():
        d = json.loads(line)
        true_hc[d["frame"]] = np.array(d["T_head_coil"])
    errs, unregistered = [], []
    for line in tracked.read_text().splitlines():
        d = json.loads(line)
        if d["frame"] in coil.frames and d["stim_point_head"] is not None:
            p_true = stimulation_point(anatomy, true_hc[d["frame"]], T_true).point_head
            errs.append(np.linalg.norm(np.array(d["stim_point_head"]) - p_true) * 1e3)
            p_id = stimulation_point(anatomy, np.array(d["T_head_coil"])).point_head
            unregistered.append(np.linalg.norm(p_id - p_true) * 1e3)
    assert len(errs) >= COIL_FRAMES - 2
    # 24 scalp points from a fast half-size sweep leave ~0.6 mm at the cortex (the
    # benchmark's full session: 0.1 mm); the template unregistered is off by > 4 mm.
    assert np.median(errs) < 2.0 and np.median(unregistered) > 4.0, (errs, unregistered)


@pytest.mark.slow  # rendered recording
def test_register_writes_its_report(registered):
    report = registered.parent / "report"
    d = json.loads((report / "report.json").read_text())
    reg = json.loads(registered.read_text())
    assert d["kind"] == "navapp-registration-report/1"
    assert d["sections"]["scalp"]["points"] == reg["n_scalp_points"]
    assert d["sections"]["fiducials"]["fre_mm"] == pytest.approx(reg["fre_mm"])
    for name in ("scalp_points.png", "fiducial_errors.png", "report.html"):
        assert (report / name).is_file(), name


@pytest.mark.slow  # rendered recording
def test_pointer_never_seen_while_pivoting_keeps_the_registration(rec, tracked, tmp_path, capsys):
    """The pivot step logged over frames where the pointer lies out of view."""
    steps = load_digitization_log(rec / "session.json")
    coil = steps[-1]
    bad = [DigitizationStep("pivot", "pivot", coil.first, coil.last), *steps[1:]]
    session = tmp_path / "session.json"
    session.write_text(json.dumps({"steps": [s.to_json() for s in bad]}))
    out = tmp_path / "registration.json"
    out.write_text('{"T_head_mri": [[1,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]}')
    before = out.read_text()
    args = ["register", str(rec), "--out", str(out), "--session", str(session)]
    assert main([*args, "--poses", str(tracked)]) == 2
    err = capsys.readouterr().err
    assert f"pivot step 'pivot' (frames {coil.first}-{coil.last})" in err
    assert "tracked in 0 of" in err
    assert out.read_text() == before  # the registration already set is still there


@pytest.mark.slow  # rendered recording
def test_register_bad_input_is_one_line(rec, tmp_path, capsys):
    out = tmp_path / "r.json"
    assert main(["register", str(rec), "--out", str(out), "--session", "/nope.json"]) == 2
    assert "/nope.json: cannot read" in capsys.readouterr().err
    assert main(["register", str(rec), "--out", str(out), "--pointer", "wand"]) == 2
    assert "no 'wand'" in capsys.readouterr().err
    copy = tmp_path / "rec"
    shutil.copytree(rec, copy, ignore=shutil.ignore_patterns("cam*"))
    (copy / "session.json").write_text('{"steps": [{"kind": "pivot", "frames": [5, 2]}]}')
    assert main(["register", str(copy), "--out", str(out)]) == 2
    assert "steps[0].frames: expected 0 <= first <= last" in capsys.readouterr().err
    assert not out.exists()


@pytest.mark.slow  # rendered recording
def test_without_a_pointer_body_the_coil_digitizes(rec, tracked, tmp_path, capsys):
    """No 'pointer' in rig.json: the coil's centre is the tool (here it was parked)."""
    copy = tmp_path / "rec"
    shutil.copytree(rec, copy, ignore=shutil.ignore_patterns("cam*"))
    rig = json.loads((copy / "rig.json").read_text())
    del rig["bodies"]["pointer"]
    (copy / "rig.json").write_text(json.dumps(rig))
    out = tmp_path / "r.json"
    assert main(["register", str(copy), "--out", str(out), "--poses", str(tracked)]) == 2
    captured = capsys.readouterr()
    assert "digitizing with the coil's centre" in captured.out
    assert "fiducial step 'nasion'" in captured.err and "the 'coil' body" in captured.err


# ---- the workflow on true poses ----------------------------------------------------


@pytest.mark.parametrize("scaling", ["isotropic", "anisotropic"])
def test_workflow_recovers_the_true_registration(full_scene, anatomy, scaling):
    """Tracking-sized noise (0.1 deg, 0.2 mm a pose): within 1 mm everywhere on the cortex
    (noise-free, 0.08 mm: the template's fiducials float 2 mm off its scalp)."""
    sc = full_scene
    steps = sc.digitization_steps(sc.digitization_frames)
    res = register_digitization(truth_poses(sc), steps, anatomy, scaling=scaling)
    assert np.linalg.norm(res.tip_tool - sc.pointer_tip) < 0.3e-3
    spec = sc.params.digitization
    hold, early = spec.hold_frames, spec.early_press_frames
    assert all(hold <= p.frames_used <= hold + early for p in res.fiducials.values())
    err = cortex_error_mm(anatomy, res.T_head_mri, sc.T_head_mri_true)
    assert err.mean() < 0.6 and err.max() < 1.0
    # Every point where the tip left the skin by more than 3 mm is an ICP outlier.
    sweep = next(s for s in steps if s.kind == "scalp")
    tips = [
        transform_points(sc.state(f).T("head", "pointer"), sc.pointer_tip) for f in sweep.frames
    ]
    _, gap, _ = trimesh.proximity.closest_point(sc.head.mesh, np.array(tips))
    assert (gap > 0.003).sum() >= 3 and not res.icp.inliers[gap > 0.003].any()
    d = res.to_json()
    assert set(d["fre_mm"]) == {"nasion", "lpa", "rpa"} and d["icp_outliers"] >= 3
    assert d["pivot_frames"] == len(steps[0].frames)


def test_rigid_registration_cannot_absorb_the_head_scale(full_scene, anatomy):
    sc = full_scene
    steps = sc.digitization_steps(sc.digitization_frames)
    res = register_digitization(truth_poses(sc), steps, anatomy, scaling="none")
    assert cortex_error_mm(anatomy, res.T_head_mri, sc.T_head_mri_true).mean() > 1.5


def test_coil_centre_as_the_pointer(full_scene, anatomy):
    """The coil's centre placed where the stylus tip was: no pivot, the same registration."""
    sc = full_scene
    poses = truth_poses(sc)
    tip = make_T(np.eye(3), sc.pointer_tip)
    coil = {f: {"head": r["head"], "coil": r["pointer"] @ tip} for f, r in poses.items()}
    steps = sc.digitization_steps(sc.digitization_frames)
    res = register_digitization(coil, steps, anatomy, tool="coil")
    assert res.pivot is None and np.allclose(res.tip_tool, 0)
    err = cortex_error_mm(anatomy, res.T_head_mri, sc.T_head_mri_true)
    assert err.mean() < 0.6 and err.max() < 1.0
    assert res.to_json()["pivot_rms_mm"] is None


def test_divot_on_the_head(scene, anatomy):
    """A divot fixed to the head: solved in the head frame; as a world divot it fails."""
    poses = truth_poses(scene)
    steps = scene.digitization_steps(scene.digitization_frames)
    pivot = steps[0]
    rest = scene.T_world_head_rest
    for i, f in enumerate(pivot.frames):  # the head turns 6 deg; the divot moves with it
        r = poses[f]
        moved = r["head"] @ make_T(so3_exp([0.0, 0.0, np.radians(6.0) * i / 19]), [0, 0, 0])
        r["pointer"] = moved @ inv_T(rest) @ r["pointer"]
        r["head"] = moved
    head_steps = [replace(pivot, divot="head"), *steps[1:]]
    res = register_digitization(poses, head_steps, anatomy)
    assert np.linalg.norm(res.tip_tool - scene.pointer_tip) < 0.3e-3
    with pytest.raises(DigitizationError, match=r"pivot step 'pivot' \(frames 0-19\): pivot RMS"):
        register_digitization(poses, steps, anatomy)


def test_errors_name_the_step(scene, anatomy):
    steps = scene.digitization_steps(scene.digitization_frames)
    pivot, nasion = steps[0], steps[1]
    poses = truth_poses(scene)

    def without(rows, frames, body="pointer"):
        return {
            f: {k: (None if f in frames and k == body else v) for k, v in r.items()}
            for f, r in rows.items()
        }

    never = without(poses, set(pivot.frames))
    with pytest.raises(DigitizationError, match=r"pivot step 'pivot' \(frames 0-19\).*0 of 20"):
        register_digitization(never, steps, anatomy)
    rarely = without(poses, set(pivot.frames[3:]))
    with pytest.raises(DigitizationError, match=r"tracked in 3 of 20 frames, need at least 10"):
        register_digitization(rarely, steps, anatomy)
    with pytest.raises(DigitizationError, match=r"fiducial step 'nasion'"):
        register_digitization(without(poses, set(nasion.frames)), steps, anatomy)
    no_head = without(poses, set(steps[4].frames), "head")
    with pytest.raises(DigitizationError, match=r"scalp step 'scalp'.*0 scalp points"):
        register_digitization(no_head, steps, anatomy)
    with pytest.raises(DigitizationError, match="no pivot step"):
        register_digitization(poses, steps[1:], anatomy)
    with pytest.raises(DigitizationError, match="need at least 3"):
        register_digitization(poses, [s for s in steps if s.name != "rpa"], anatomy)
    # A redo of the pivot that fails falls back to the earlier one, with a warning.
    n = scene.digitization_frames
    redo = DigitizationStep("pivot", "pivot again", n, n + 9)  # frames nobody tracked
    res = register_digitization(poses, [*steps, redo], anatomy)
    assert any("ignored" in w and "pivot again" in w for w in res.warnings)
    assert np.linalg.norm(res.tip_tool - scene.pointer_tip) < 0.3e-3


def test_fiducial_averages_the_still_frames_only():
    step = DigitizationStep("fiducial", "nasion", 0, 12)
    rng = np.random.default_rng(0)
    T_world_head = make_T(so3_exp([0.1, -0.2, 0.3]), [0.1, 0.0, 1.2])
    tip = np.array([0.0, 0.0, 0.13])
    point = np.array([0.0, 0.09, 0.0])
    poses = {}
    for f in step.frames:
        R = so3_exp(rng.normal(scale=0.2, size=3))
        slide = [0.0, 0.0, 0.004 * (3 - f)] if f < 3 else rng.normal(scale=1e-4, size=3)
        T_head_ptr = make_T(R, point + slide - R @ tip)
        poses[f] = {"head": T_world_head, "pointer": T_world_head @ T_head_ptr}
    p = digitize_fiducial(poses, step, "pointer", tip)
    assert p.frames_used == 10 and p.frames_tracked == 13  # the tip still sliding: dropped
    assert np.linalg.norm(p.point_head - point) < 1e-4 and p.spread_mm < 0.3


def test_session_log_validation():
    ok = parse_digitization_log({"steps": [{"kind": "scalp", "frames": [3, 9]}]})
    assert ok == (DigitizationStep("scalp", "scalp", 3, 9),)
    bad = [
        ({"step": []}, "list 'steps'"),
        ({"steps": [{"kind": "wave", "frames": [0, 1]}]}, r"steps\[0\].kind"),
        ({"steps": [{"kind": "pivot", "frames": [0]}]}, r"steps\[0\].frames"),
        ({"steps": [{"kind": "pivot", "frames": [0, 9], "divot": "table"}]}, "divot"),
    ]
    for data, msg in bad:
        with pytest.raises(DigitizationLogError, match=msg):
            parse_digitization_log(data, "s.json")


@pytest.mark.slow  # rendered recording
def test_poses_from_a_track_output(tracked):
    table = poses_from_jsonl(tracked)
    row = next(iter(table.values()))
    assert {"head", "coil", "pointer"} <= set(row)
