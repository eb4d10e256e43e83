"""`navapp calibrate coil-centre` on rendered images, and on a coil that is not tilted enough.

The ``coilpivot`` preset rocks the coil on its true centre held in a divot; its rig.json
declares the coil frame 33 mm and 5 deg off (``truth/coil_pivot.json``), as a mount
measured by hand would. ``coilhandle`` rocks it on a mark 60 mm along its true +x axis.
"""

import json
import re
from dataclasses import replace

import numpy as np
import pytest

from navapp.calibration.layout import coil_centre_from_pivot
from navapp.calibration.pivot import pivot_calibration
from navapp.cli import main
from navapp.config import load_rig, rig_from_dict
from navapp.geometry import inv_T, make_T, rotation_angle_rad, so3_exp, so3_log
from navapp.sim import get_params, simulate

SCALE = 0.4  # 768x432 cameras: the coil tag is still 40-60 px wide
FRAMES = 60  # the preset's whole motion: two circles and one spin, 6 s at 10 frames/s


@pytest.fixture(scope="module")
def recs(tmp_path_factory):
    root = tmp_path_factory.mktemp("coilpivot")
    simulate(root / "centre", "coilpivot", FRAMES, 0, image_scale=SCALE)
    simulate(root / "handle", "coilhandle", FRAMES, 0, image_scale=SCALE)
    return root


def _coil_tag(rig_path) -> np.ndarray:
    return load_rig(rig_path).bodies["coil"].tags[0].T_body_tag


def _calibrate(rec, out, *extra) -> int:
    rig = str(rec / "rig.json")
    return main(["calibrate", "coil-centre", str(rec), "--rig", rig, "--out", str(out), *extra])


def _residual_mm(stdout: str, pivot: str = "centre") -> float:
    """The pivot residual the CLI printed; the coil must have been tracked in every frame."""
    if pivot == "centre":
        pattern = r"\((?:\d+ of )?(\d+) poses, pivot residual ([\d.]+) mm\)"
    else:
        pattern = r"handle pivot (?:\d+ of )?(\d+) poses, residual ([\d.]+) mm"
    m = re.search(pattern, stdout)
    assert m, stdout
    assert int(m.group(1)) == FRAMES, stdout
    return float(m.group(2))


@pytest.mark.slow  # rendered recording
def test_coil_centre_found_from_rendered_pivot(recs, tmp_path, capsys):
    rec = recs / "centre"
    truth = json.loads((rec / "truth" / "coil_pivot.json").read_text())
    assert np.linalg.norm(truth["centre_declared"]) > 0.03  # rig.json is 33 mm off
    out = tmp_path / "rig.json"
    assert _calibrate(rec, out) == 0
    residual = _residual_mm(capsys.readouterr().out)
    assert residual < 0.3  # measured 0.10 mm

    T_true_tag = _coil_tag(rec / "truth" / "rig.json")
    T_new_tag = _coil_tag(out)
    T_true_new = T_true_tag @ inv_T(T_new_tag)
    error_mm = 1000.0 * np.linalg.norm(T_true_new[:3, 3])
    print(f"coil centre error {error_mm:.3f} mm, pivot residual {residual:.2f} mm")
    assert error_mm < 0.5  # measured 0.18 mm at this scale (0.13 mm at half size)

    # Without a handle recording the declared axes are kept: the origin moves, nothing turns.
    T_declared_tag = _coil_tag(rec / "rig.json")
    T_declared_new = T_declared_tag @ inv_T(T_new_tag)
    assert np.allclose(T_declared_new[:3, :3], np.eye(3), atol=1e-9)
    assert np.allclose(T_declared_new[:3, 3], truth["centre_declared"], atol=5e-4)
    head_new = load_rig(out).bodies["head"].tags
    head_old = load_rig(rec / "rig.json").bodies["head"].tags
    assert all(
        np.allclose(a.T_body_tag, b.T_body_tag) for a, b in zip(head_new, head_old, strict=True)
    )


@pytest.mark.slow  # rendered recording
def test_handle_pivot_turns_x_onto_the_handle(recs, tmp_path, capsys):
    rec = recs / "centre"
    out = tmp_path / "rig.json"
    assert _calibrate(rec, out, "--handle", str(recs / "handle")) == 0
    stdout = capsys.readouterr().out
    assert _residual_mm(stdout) < 0.3
    assert _residual_mm(stdout, "handle") < 0.5  # measured 0.22 mm, 3 of 60 poses dropped

    T_true_new = _coil_tag(rec / "truth" / "rig.json") @ inv_T(_coil_tag(out))
    assert 1000.0 * np.linalg.norm(T_true_new[:3, 3]) < 0.5
    x_error_deg = np.degrees(np.arccos(np.clip(T_true_new[0, 0], -1.0, 1.0)))
    assert x_error_deg < 0.3  # measured 0.05 deg (the declared x was 5.0 deg off)
    # The roll about the handle axis is what no pivot sees: +z stays as close to the
    # declared +z as +x allows, so 2.2 deg of the declared 5.4 deg remain, all about x.
    w_deg = np.degrees(so3_log(T_true_new[:3, :3]))
    assert np.all(np.abs(w_deg[1:]) < 0.3), w_deg
    truth = json.loads((rec / "truth" / "coil_pivot.json").read_text())
    R_declared_coil = np.array(truth["T_declared_coil"])[:3, :3]
    x = R_declared_coil[:, 0]
    y = np.cross([0.0, 0.0, 1.0], x)
    y /= np.linalg.norm(y)
    R_expected = np.column_stack([x, y, np.cross(x, y)])  # new axes in the declared frame
    T_declared_new = _coil_tag(rec / "rig.json") @ inv_T(_coil_tag(out))
    assert np.degrees(rotation_angle_rad(R_expected.T @ T_declared_new[:3, :3])) < 0.3


def test_a_mistracked_pose_does_not_move_the_centre(rig_dict):
    """One pose 20 mm off (a partly hidden tag read wrongly: seen on ``coilhandle`` at
    1080p, where it turned +x by 0.6 deg) is dropped, not averaged into the pivot."""
    rig = rig_from_dict(rig_dict)
    rng = np.random.default_rng(4)
    centre_old = np.array([-0.009, 0.020, 0.025])
    poses = []
    for k in range(60):
        R = so3_exp(np.radians([22 * np.sin(k / 4.8), 20 * np.cos(k / 4.8), 15 * np.sin(k / 9.5)]))
        poses.append(make_T(R, [0.05, 0.0, 1.3] - R @ centre_old + rng.normal(0, 3e-5, 3)))
    poses[16] = make_T(np.eye(3), [0.003, -0.017, 0.005]) @ poses[16]
    res = coil_centre_from_pivot(rig, poses)
    assert res.poses_used == 59
    assert np.linalg.norm(res.centre_old - centre_old) < 3e-5
    assert res.rms_mm < 0.1
    plain = pivot_calibration(poses)  # what one least-squares fit makes of it
    assert np.linalg.norm(plain.tip_pointer - centre_old) > 3e-4 and plain.rms_mm > 2.0  # 0.66 mm


def test_too_little_tilt_is_one_line_error(tmp_path, capsys):
    base = get_params("coilpivot")
    still = replace(base, coil_pivot=replace(base.coil_pivot, tilt_deg=(4.0, 3.0), spin_deg=3.0))
    rec = tmp_path / "still"
    simulate(rec, still, 12, 0, image_scale=SCALE)
    out = tmp_path / "rig.json"
    assert _calibrate(rec, out) == 2
    captured = capsys.readouterr()
    err = captured.err.strip()
    assert re.fullmatch(
        r"error: coil: pivot: too little rotation \(spread [\d.]+ and [\d.]+ deg; "
        r"need 10 deg about two axes\)",
        err,
    ), err
    assert "Traceback" not in captured.out + captured.err
    assert not out.exists()
