"""`navapp bench tracking`'s figures: the count of poses whose own sigma does not cover
their error (issue 14: no pose more than 5 mm wrong may claim under 1 mm)."""

from __future__ import annotations

import json

import numpy as np
import pytest

from navapp.bench import RunFigures, evaluate
from navapp.config import rig_from_dict


def test_overconfident_counts_errors_beyond_3_sigma_and_confident_gross_errors() -> None:
    fig = RunFigures("p", "apriltag", "joint", 3)
    fig.trans_err_mm = [0.1, 4.0, 6.0]
    fig.sigma_mm = [0.1, 1.0, 0.5]
    assert fig.overconfident() == {"beyond_3_sigma": 2, "over_5mm_at_sigma_under_1mm": 1}
    fig.sigma_mm = []  # poses written without their sigma: unknown, not zero
    assert fig.overconfident()["beyond_3_sigma"] is None


def test_evaluate_reads_each_pose_with_its_sigma(tmp_path, rig_dict) -> None:
    rig = rig_from_dict(rig_dict)
    T_true = np.eye(4)
    T_est = np.eye(4)
    T_est[:3, 3] = [0.006, 0.0, 0.0]  # 6 mm off
    (tmp_path / "truth").mkdir()
    (tmp_path / "truth" / "poses.jsonl").write_text(
        json.dumps({"frame": 0, "T_head_coil": T_true.tolist()}) + "\n"
    )
    line = {"frame": 0, "T_head_coil": T_est.tolist(),
            "T_head_coil_sigma": {"translation_mm": 0.4, "rotation_deg": 0.1}}  # fmt: skip
    (tmp_path / "poses.jsonl").write_text(json.dumps(line) + "\n")
    fig = RunFigures("p", "apriltag", "joint", 1)
    evaluate(tmp_path, tmp_path / "poses.jsonl", fig, rig)
    assert np.isclose(fig.trans_err_mm[0], 6.0)
    j = fig.to_json()
    assert j["overconfident"] == {"beyond_3_sigma": 1, "over_5mm_at_sigma_under_1mm": 1}


def test_errors_are_split_into_in_motion_and_still(tmp_path, rig_dict) -> None:
    """The +20 mm point's true speed in the head decides: over 20 mm/s in motion, under
    2 mm/s still, between them neither (free-running cameras are judged in motion)."""
    rig = rig_from_dict(rig_dict)
    speeds_mm_s = [0.0, 0.0, 0.0, 10.0, 50.0, 50.0, 50.0]  # per frame interval
    x_mm = np.concatenate([[0.0], np.cumsum(np.array(speeds_mm_s) / 30)])
    truth, est = [], []
    for f, x in enumerate(x_mm):
        T = np.eye(4)
        T[0, 3] = x / 1000
        truth.append({"frame": f, "timestamp_s": f / 30, "T_head_coil": T.tolist()})
        T_est = T.copy()
        T_est[1, 3] += (0.1 if f < 3 else 1.0) / 1000  # 0.1 mm off while still, 1 mm moving
        est.append({"frame": f, "T_head_coil": T_est.tolist()})
    (tmp_path / "truth").mkdir()
    (tmp_path / "truth" / "poses.jsonl").write_text("".join(json.dumps(t) + "\n" for t in truth))
    (tmp_path / "poses.jsonl").write_text("".join(json.dumps(e) + "\n" for e in est))
    fig = RunFigures("p", "apriltag", "joint", len(est))
    evaluate(tmp_path, tmp_path / "poses.jsonl", fig, rig)
    # Frames 0-2 still (central differences 0 mm/s), 3 (5 mm/s) neither, 4 (30) to 7 moving.
    assert np.allclose(fig.p20_still_err_mm, [0.1] * 3)
    assert np.allclose(fig.p20_moving_err_mm, [1.0] * 4)
    assert fig.to_json()["point_20mm_moving_mm"]["frames"] == 4


def test_share_of_coil_poses_from_two_or_more_cameras(tmp_path, rig_dict) -> None:
    """bodies.coil.cameras per frame; the unoccluded share leaves out frames in which some
    camera had a hand before it or its lens covered (truth/visibility.jsonl)."""
    rig = rig_from_dict(rig_dict)
    (tmp_path / "truth").mkdir()
    cameras = [["cam0", "cam1"], ["cam0"], ["cam1"], None, ["cam0", "cam1", "cam2"]]
    hands = [False, True, False, False, False]
    truth, vis, poses = [], [], []
    for f, (cams, hand) in enumerate(zip(cameras, hands, strict=True)):
        truth.append({"frame": f, "T_head_coil": np.eye(4).tolist()})
        cam_vis = {"cam0": {"blocked": False, "hand": hand, "tags": {}}}
        vis.append({"frame": f, "cameras": cam_vis})
        coil = None if cams is None else {"cameras": cams, "tags": [4]}
        poses.append({"frame": f, "T_head_coil": None, "bodies": {"head": None, "coil": coil}})
    for name, rows in (("truth/poses", truth), ("truth/visibility", vis), ("poses", poses)):
        (tmp_path / f"{name}.jsonl").write_text("".join(json.dumps(r) + "\n" for r in rows))
    fig = RunFigures("p", "apriltag", "joint", len(cameras))
    evaluate(tmp_path, tmp_path / "poses.jsonl", fig, rig)
    assert fig.coil_cameras == [2, 1, 1, 3]
    shares = fig.to_json()["coil_fused_from_2_or_more_cameras_pct"]
    assert shares == pytest.approx({"all": 50.0, "unoccluded": 100.0 * 2 / 3})


def test_cost_table_pairs_six_cameras_with_the_paper_rig_and_prints_the_ratio() -> None:
    """The 3-to-6 camera cost row: each preset's times and the ratio of the medians; a run
    without its twin gets no row (there is nothing to divide by)."""
    from navapp.bench import BenchReport

    def run(preset: str, cameras: int, ms: list[float], fusion: str = "joint") -> RunFigures:
        fig = RunFigures(preset, "apriltag", fusion, len(ms), cameras=cameras)
        fig.frame_ms, fig.frame_cpu_ms = ms, [2 * m for m in ms]
        return fig

    report = BenchReport(
        [
            run("paper", 3, [10.0, 10.0, 12.0]),
            run("six", 6, [19.0, 20.0, 21.0]),
            run("six", 6, [30.0], fusion="paper"),
        ]
    )
    pairs = report.cost_pairs()
    assert [(a.preset, b.preset, b.fusion) for a, b in pairs] == [("paper", "six", "joint")]
    row = report.cost_table().splitlines()[-1]
    assert "| paper -> six | apriltag | joint | 3 -> 6 |" in row
    assert row.endswith("| 2.00x / 2.00x |")
    assert report.cost_table() in report.table()
    assert BenchReport([run("paper", 3, [10.0])]).cost_table() == ""
