"""Tag layouts, coil centre and moved-camera check: synthetic detections, then a rendered scene.

The synthetic observations come from ``test_extrinsics`` (six head tags, three coil tags,
three cameras); the acceptance test renders the ``noextrinsics`` preset.
"""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from navapp.calibration.bundle import FrameDetections
from navapp.calibration.camera_check import check_extrinsics
from navapp.calibration.extrinsics import collect_detections
from navapp.calibration.layout import (
    LayoutError,
    coil_centre_from_pivot,
    layout_errors,
    learn_layout,
)
from navapp.config import BodySpec, Rig, load_rig, save_rig
from navapp.geometry import inv_T, make_T, rotation_angle_rad, so3_exp, transform_points
from navapp.navigation import coil_in_head
from navapp.recording import Recording, RecordingWriter
from navapp.tracking.tracker import Tracker
from tests.test_extrinsics import body_poses, make_rig, relative_errors, synthesize


def hide_layout(rig: Rig, body: str, keep: int) -> Rig:
    """The rig with every tag of ``body`` but ``keep`` at the identity: positions unknown."""
    tags = tuple(
        t if t.id == keep else replace(t, T_body_tag=np.eye(4)) for t in rig.bodies[body].tags
    )
    return replace(rig, bodies={**rig.bodies, body: BodySpec(body, tags)})


@pytest.fixture(scope="module")
def scene():
    rig, truth = make_rig()
    poses = body_poses(np.random.default_rng(7), 60)
    dets = synthesize(rig, truth, poses, 0.1, np.random.default_rng(1))
    return rig, truth, dets


def test_learns_head_layout_and_cameras_together(scene):
    rig, truth, dets = scene
    res = learn_layout(hide_layout(rig, "head", 1), dets, "head", reference_tag=1)
    assert res.cameras_solved and res.rig.has_extrinsics
    for tid, (mm, deg) in layout_errors(res.rig, rig, "head", 1).items():  # about 0.02 mm
        assert mm < 0.2 and deg < 0.05, (tid, mm, deg)
    for name, (mm, deg) in relative_errors(res.rig, truth).items():
        assert mm < 0.5 and deg < 0.03, (name, mm, deg)
    ref = {t.id: t for t in res.rig.bodies["head"].tags}[1]
    assert np.array_equal(ref.T_body_tag, rig.bodies["head"].tags[1].T_body_tag)
    assert res.rms_px < 0.16 and res.n_rejected == 0
    assert all(n > 20 for n in res.n_views.values())


def test_learns_coil_tags_relative_to_a_known_one_with_fixed_cameras(scene):
    rig, truth, dets = scene
    posed = hide_layout(rig, "coil", 11).with_camera_poses(truth)
    res = learn_layout(posed, dets, "coil", reference_tag=11)
    assert not res.cameras_solved
    for name in truth:
        assert np.array_equal(res.rig.camera(name).T_world_cam, truth[name])
    learned = res.T_body_tag()
    for t in rig.bodies["coil"].tags:  # coil frame kept: compare T_coil_tag directly
        assert np.linalg.norm(learned[t.id][:3, 3] - t.T_body_tag[:3, 3]) < 2e-4, t.id


def test_tag_never_seen_with_the_others_is_named(scene):
    rig, truth, dets = scene
    # Tag 4 is seen only by cam0, in frames where no camera sees anything else.
    cut = []
    for fd in dets:
        lone = fd.frame % 2 == 0
        cams = {
            c: tuple(d for d in ds if (d.tag_id == 4) == lone and (c == "cam0" or not lone))
            for c, ds in fd.cameras.items()
        }
        cut.append(FrameDetections(fd.frame, cams))
    with pytest.raises(LayoutError) as info:
        learn_layout(hide_layout(rig, "head", 0).with_camera_poses(truth), cut, "head", 0)
    msg = str(info.value)
    assert msg.startswith("head: tag 4 ") and "\n" not in msg, msg
    assert "never seen together" in msg


def test_undetected_tag_and_wrong_reference_are_named(scene):
    rig, _, dets = scene
    blind = [
        FrameDetections(
            fd.frame, {c: tuple(d for d in ds if d.tag_id != 5) for c, ds in fd.cameras.items()}
        )
        for fd in dets
    ]
    with pytest.raises(LayoutError, match=r"^head: tag 5 was not detected"):
        learn_layout(hide_layout(rig, "head", 0), blind, "head")
    with pytest.raises(LayoutError, match=r"^head: reference tag 10 is not one of its tags"):
        learn_layout(rig, dets, "head", reference_tag=10)
    with pytest.raises(LayoutError, match=r"^no body 'pointer'"):
        learn_layout(rig, dets, "pointer")


def test_check_flags_the_camera_that_moved(scene):
    rig, truth, dets = scene
    posed = rig.with_camera_poses(truth)
    assert not check_extrinsics(posed, dets).moved
    bumped = dict(truth)
    bumped["cam2"] = truth["cam2"] @ make_T(so3_exp(np.radians([0.4, 0.0, 0.3])), [0.003, 0, 0])
    check = check_extrinsics(rig.with_camera_poses(bumped), dets)
    checks = {c.name: c for c in check.cameras}
    assert check.moved == ["cam2"]
    assert checks["cam2"].shift_mm > 2.0 and checks["cam2"].residual_rig_px > 0.5
    assert checks["cam2"].sigma_mm < 1.0  # the move is many sigmas, not noise
    assert "MOVED" in checks["cam2"].line() and "ok" in checks["cam0"].line()
    # The updated rig re-estimates cam2 in the rig's own world and keeps the others.
    fixed = check.updated_rig
    for name in ("cam0", "cam1"):
        assert np.array_equal(fixed.camera(name).T_world_cam, bumped[name])
    D = inv_T(truth["cam2"]) @ fixed.camera("cam2").T_world_cam
    assert 1000 * np.linalg.norm(D[:3, 3]) < 1.0
    assert np.degrees(rotation_angle_rad(D[:3, :3])) < 0.1


def test_coil_centre_from_pivot_moves_the_origin():
    rig, _ = make_rig()
    centre_old = np.array([0.004, -0.003, 0.012])  # where the true centre is, in the old frame
    handle_old = centre_old + np.array([0.06, 0.0, 0.004])
    rng = np.random.default_rng(3)
    divot = np.array([0.1, 0.2, 1.0])

    def rocking(point_old: np.ndarray) -> list[np.ndarray]:
        out = []
        for _ in range(30):
            R = so3_exp(rng.normal(0.0, np.radians(20.0), 3))
            out.append(make_T(R, divot - R @ point_old + rng.normal(0, 2e-4, 3)))
        return out

    res = coil_centre_from_pivot(rig, rocking(centre_old), "coil", rocking(handle_old))
    assert np.linalg.norm(res.centre_old - centre_old) < 5e-4
    assert res.rms_mm < 1.0
    first_old = rig.bodies["coil"].tags[0].T_body_tag
    first_new = res.rig.bodies["coil"].tags[0].T_body_tag
    T_new_old = first_new @ inv_T(first_old)
    for t_old, t_new in zip(rig.bodies["coil"].tags, res.rig.bodies["coil"].tags, strict=True):
        assert np.allclose(T_new_old @ t_old.T_body_tag, t_new.T_body_tag)  # one rigid move
    assert np.linalg.norm(transform_points(T_new_old, centre_old)) < 5e-4  # origin at centre
    mark = transform_points(T_new_old, handle_old)
    assert mark[0] > 0.05 and abs(mark[1]) < 1e-3 and abs(mark[2]) < 1e-3  # +x to the mark
    assert 1.0 < res.rotation_deg < 10.0
    with pytest.raises(LayoutError, match=r"^coil: pivot: too little rotation"):
        still = [make_T(np.eye(3), divot - centre_old)] * 20
        coil_centre_from_pivot(rig, still, "coil")


# ----------------------------------------------------------------------------- acceptance

STRIDE = 3  # a 10 fps recording of the 30 fps scene: more motion for the same frames
FRAMES = 80
SCALE = 0.5


@pytest.fixture(scope="module")
def rendered(tmp_path_factory) -> tuple[Recording, Rig, dict[int, np.ndarray]]:
    """The ``noextrinsics`` scene, every third frame at half size; truth T_head_coil."""
    sim = pytest.importorskip("navapp.sim")
    path = tmp_path_factory.mktemp("layout") / "rec"
    truth = {}
    with (
        sim.SimScene("noextrinsics", 0, image_scale=SCALE) as scene,
        RecordingWriter(path, scene.rig_for_recording, ".jpg", 90) as writer,
    ):
        for i in range(FRAMES):
            f = STRIDE * i
            st = scene.state(f)
            writer.write_frame(i, st.timestamp_s, scene.render(f))
            truth[i] = st.T("head", "coil")
        true_rig = scene.rig
    return Recording.open(path), true_rig, truth


def _point_errors_mm(rec: Recording, rig: Rig, truth: dict[int, np.ndarray]) -> np.ndarray:
    """Per tracked frame: error of the point 20 mm along the coil's +z, in the head frame."""
    tracker = Tracker(rig)
    p_coil = np.array([0.0, 0.0, 0.020])
    out = []
    for info in rec.frames:
        images = {c: rec.read_gray(info.index, c) for c in rig.camera_names}
        T, _ = coil_in_head(tracker.process(images, info.index, info.timestamp_s))
        if T is not None:
            err = transform_points(T, p_coil) - transform_points(truth[info.index], p_coil)
            out.append(1000.0 * np.linalg.norm(err))
    return np.array(out)


@pytest.mark.slow  # rendered recording
def test_learned_layout_and_cameras_track_as_well_as_the_known_ones(rendered, tmp_path):
    """Issue 6's acceptance: within a factor 1.5 of tracking with the true layout and poses.

    The reference tag keeps its true ``T_body_tag``, so the learned head frame is the true
    one up to the learning error and positions compare directly.
    """
    rec, true_rig, truth = rendered
    assert not rec.rig.has_extrinsics
    hidden = hide_layout(rec.rig, "head", 0)
    dets = collect_detections(rec, hidden, workers=2)
    res = learn_layout(hidden, dets, "head", reference_tag=0)
    errors = layout_errors(res.rig, true_rig, "head", 0)
    print(
        "layout error (mm, deg):", {k: (round(a, 3), round(b, 3)) for k, (a, b) in errors.items()}
    )
    true_cams = {c.name: c.T_world_cam for c in true_rig.cameras}
    cams = relative_errors(res.rig, true_cams)
    print("camera error (mm, deg):", {k: (round(a, 2), round(b, 3)) for k, (a, b) in cams.items()})
    assert all(mm < 0.5 and deg < 0.3 for mm, deg in (errors[1], errors[2])), errors
    assert errors[3][0] < 5.0, errors  # seen by one camera alone, placed by the head's motion
    known = _point_errors_mm(rec, true_rig, truth)
    learned = _point_errors_mm(rec, res.rig, truth)
    ratio = np.median(learned) / np.median(known)
    print(
        f"coil-in-head +20 mm point: known {np.median(known):.3f} mm, "
        f"learned {np.median(learned):.3f} mm median, ratio {ratio:.2f}"
    )
    assert len(learned) == len(known) >= 0.9 * FRAMES
    assert ratio <= 1.5
    # What `calibrate layout` writes is what `navapp track` reads back.
    save_rig(res.rig, tmp_path / "rig.json")
    back = load_rig(tmp_path / "rig.json")
    assert np.allclose(
        back.bodies["head"].tags[3].T_body_tag, res.rig.bodies["head"].tags[3].T_body_tag
    )
    assert np.allclose(inv_T(back.cameras[0].T_world_cam), np.eye(4))


@pytest.mark.slow  # rendered recording
def test_check_command_reestimates_only_the_moved_camera(rendered, tmp_path, capsys):
    """`calibrate check --out`: the bumped camera is found and re-placed in the rig's own
    world; the cameras that stayed keep their poses, so registrations stay valid."""
    from navapp.cli import main

    rec, true_rig, _ = rendered
    truth = {c.name: c.T_world_cam for c in true_rig.cameras}
    bump = make_T(so3_exp(np.radians([0.0, 0.8, 0.0])), [0.012, 0.0, 0.0])
    bumped = true_rig.with_camera_poses({"cam1": truth["cam1"] @ bump})
    save_rig(bumped, tmp_path / "bumped.json")
    args = ["calibrate", "check", str(rec.path), "--rig", str(tmp_path / "bumped.json")]
    rc = main([*args, "--max-frames", "40", "--out", str(tmp_path / "fixed.json")])
    out = capsys.readouterr().out
    print(out)
    assert rc == 1
    assert "cameras moved since calibration: cam1\n" in out
    fixed = load_rig(tmp_path / "fixed.json")
    for name in ("cam0", "cam2"):  # kept, up to the JSON's decimals
        assert np.allclose(fixed.camera(name).T_world_cam, truth[name], atol=1e-9)
    D = inv_T(truth["cam1"]) @ fixed.camera("cam1").T_world_cam
    err_mm, err_deg = 1000 * np.linalg.norm(D[:3, 3]), np.degrees(rotation_angle_rad(D[:3, :3]))
    print(f"re-estimated cam1: {err_mm:.2f} mm, {err_deg:.3f} deg from the truth")
    assert err_mm < 1.0 and err_deg < 0.1
    assert fixed.extra["calibration"]["extrinsics"]["rms_px"] < 0.2
    # The fixed rig passes the check.
    rc = main(["calibrate", "check", str(rec.path), "--rig", str(tmp_path / "fixed.json")])
    assert rc == 0, capsys.readouterr().out
