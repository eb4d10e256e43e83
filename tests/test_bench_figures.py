"""`navapp bench tracking`'s figures: the count of poses whose own sigma does not cover
their error (issue 14: no pose more than 5 mm wrong may claim under 1 mm)."""

from __future__ import annotations

import json

import numpy as np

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
