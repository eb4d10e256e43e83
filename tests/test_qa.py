"""`navapp qa` on a recording without truth, and its per-camera verdicts."""

from __future__ import annotations

import json
import shutil
from dataclasses import replace

import numpy as np
import pytest

from navapp.cli import main
from navapp.config import load_rig
from navapp.evaluation.tracked import TagSample, TrackedRun
from navapp.qa import camera_verdicts
from navapp.report.document import MEASURED, NEEDS_TRUTH
from navapp.sim import simulate

FRAMES = 30


@pytest.fixture(scope="module")
def qa_run(tmp_path_factory):
    """qa on a still head and coil (`static`, half size) whose truth/ was removed."""
    base = tmp_path_factory.mktemp("qa")
    simulate(base / "rec", "static", FRAMES, 2, image_scale=0.5)
    shutil.rmtree(base / "rec" / "truth")
    assert main(["qa", str(base / "rec"), "--out", str(base / "report")]) == 0
    return base / "rec", base / "report"


@pytest.fixture(scope="module")
def report(qa_run):
    return qa_run[1]


@pytest.mark.slow
def test_qa_writes_the_report_and_marks_what_needs_truth(report):
    d = json.loads((report / "report.json").read_text())
    assert d["kind"] == "navapp-qa/1"
    s = d["sections"]
    assert list(s) == ["reprojection", "precision", "stimulation", "acquisition"]
    assert s["stimulation"]["status"] == NEEDS_TRUTH and s["stimulation"]["navapp"] is None
    assert s["stimulation"]["published"]["mean_error_mm"] == 4.94
    for key in ("reprojection", "precision", "acquisition"):
        assert s[key]["status"] == MEASURED
        assert "published" in s[key] and s[key]["navapp"]
    assert "corner_error_vs_truth" not in s["reprojection"]
    assert any("needs ground truth" in n for n in s["reprojection"]["notes"])
    assert any("needs ground truth" in n for n in s["precision"]["notes"])
    page = (report / "report.html").read_text()
    assert page.count("needs ground truth") >= 3
    for name in s["reprojection"]["plots"] + s["precision"]["plots"] + s["acquisition"]["plots"]:
        assert (report / name).is_file()


@pytest.mark.slow
def test_qa_measures_the_still_coil_without_truth(report):
    s = json.loads((report / "report.json").read_text())["sections"]
    positions = s["precision"]["positions"]
    assert len(positions) == 1 and positions["S1"]["frames"] >= 20  # the whole still clip
    cams = s["precision"]["navapp"]["joint"]["S1"]
    assert cams
    for c in cams.values():
        assert c["distance_mm"]["abs_error"] is None and c["distance_mm"]["true"] is None
        assert 300.0 < c["distance_mm"]["mean"] < 900.0 and c["distance_mm"]["sd"] < 0.5
    rep = s["reprojection"]["navapp"]["own pose"]
    assert all(rep[c]["n"] > 0 and rep[c]["mean"] < 0.5 for c in rep if rep[c]["n"])
    acq = s["acquisition"]["navapp"]["joint"]["one_thread"]
    assert acq["n"] == FRAMES and acq["share_under_limit"] is not None


@pytest.mark.slow
def test_qa_gives_a_verdict_per_camera(qa_run):
    rec, report = qa_run
    d = json.loads((report / "report.json").read_text())
    names = [c.name for c in load_rig(rec / "rig.json").cameras]
    assert [v["camera"] for v in d["verdicts"]] == names
    assert all(
        v["verdict"] in ("ok", "check", "recalibrate", "no tags seen") for v in d["verdicts"]
    )


def _run(rig, residuals: dict[str, list[float]]) -> TrackedRun:
    run = TrackedRun("joint", rig)
    T = np.eye(4)
    T[2, 3] = 0.5
    for cam, values in residuals.items():
        for i, r in enumerate(values):
            run.samples.append(TagSample(i, cam, 0, "head", np.zeros((4, 2)), T, r / 2, r))
    return run


def test_a_camera_whose_residuals_grew_since_calibration(rig_dict):
    from navapp.config import rig_from_dict

    rig_dict["cameras"].append({**rig_dict["cameras"][0], "name": "cam1"})
    rig_dict["cameras"].append({**rig_dict["cameras"][0], "name": "cam2"})
    rig_dict["calibration"] = {"extrinsics": {"residual_px": {"cam0": 0.08, "cam1": 0.08}}}
    rig = rig_from_dict(rig_dict)
    verdicts = camera_verdicts(_run(rig, {"cam0": [0.09] * 30, "cam1": [0.4] * 30}))
    by_cam = {v.camera: v for v in verdicts}
    assert by_cam["cam0"].verdict == "ok"
    assert by_cam["cam1"].verdict == "recalibrate" and "grew" in by_cam["cam1"].why
    assert by_cam["cam2"].verdict == "no tags seen"
    no_record = replace(rig, extra={})
    by_cam = {
        v.camera: v
        for v in camera_verdicts(
            _run(no_record, {"cam0": [0.2] * 30, "cam1": [0.9] * 30, "cam2": [0.2] * 5})
        )
    }
    assert by_cam["cam0"].verdict == "ok" and by_cam["cam1"].verdict == "check"
    assert by_cam["cam2"].verdict == "check" and "only 5 tag views" in by_cam["cam2"].why
