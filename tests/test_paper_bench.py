"""`navapp bench paper` end to end on a tiny run: every experiment, every file of the report."""

from __future__ import annotations

import json

import pytest

from navapp.paperbench import scenes
from navapp.paperbench.run import readme_table, run_paper_bench

TINY = scenes.TINY
SECTIONS = ["reprojection", "precision", "stimulation", "acquisition"]


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    base = tmp_path_factory.mktemp("paper")
    report = run_paper_bench(base / "out", sizes=TINY, workdir=base / "work", command="test")
    return base, report


@pytest.mark.slow
def test_report_has_every_section_beside_the_papers_figures(run):
    base, _ = run
    d = json.loads((base / "out" / "report.json").read_text())
    assert d["kind"] == "navapp-bench-paper/1" and list(d["sections"]) == SECTIONS
    for key in SECTIONS:
        s = d["sections"][key]
        assert s["status"] == "measured" and s["published"], key
        assert {"joint", "paper"} <= set(s["navapp"]), key
        for plot in s["plots"]:
            assert (base / "out" / plot).read_bytes().startswith(b"\x89PNG"), plot
    assert d["sections"]["reprojection"]["published"]["mean_px"]["cam0"] == 0.063
    assert d["sections"]["stimulation"]["published"]["mean_error_mm"] == 4.94
    assert "data:image/png;base64," in (base / "out" / "report.html").read_text()
    assert set(d["meta"]["timings"]) >= {"1. reprojection", "3. stimulation", "total"}


@pytest.mark.slow
def test_each_experiment_measured_as_the_paper_ran_it(run):
    base, _ = run
    s = json.loads((base / "out" / "report.json").read_text())["sections"]
    rep = s["reprojection"]
    assert rep["corner_error_vs_truth"]  # the simulator's truth is used
    assert max(rep["images_per_camera"].values()) <= 2 * 2  # distances x frames
    assert rep["navapp"]["own pose"]["cam0"]["n"] > 0
    pre = s["precision"]
    assert list(pre["positions"]) == ["P1", "P2", "P3", "P4", "P5"]
    assert all(p["truth"] for p in pre["positions"].values())
    cells = [c for p in pre["navapp"]["joint"].values() for c in p.values()]
    assert cells and all(c["distance_mm"]["abs_error"] is not None for c in cells)
    stim = s["stimulation"]["navapp"]
    for f in ("joint", "paper"):
        assert [t["target"] for t in stim[f]["targets"]][:3] == ["A1", "A2", "A3"]
        assert len(stim[f]["targets"]) == 15
        assert [b["bin"] for b in stim[f]["bins"]] == ["< 4 mm", "4-6 mm", "> 6 mm"]
        assert sum(b["count"] for b in stim[f]["bins"]) == stim[f]["n"]
        assert stim[f]["registration"]["scalp_points"] > 0
    acq = s["acquisition"]["navapp"]["joint"]
    assert acq["one_thread"]["n"] == TINY.acquisition_frames
    assert set(acq["stages_ms"]) == {"decode", "detect", "pose", "fuse", "stimulation"}


@pytest.mark.slow
def test_readme_table_and_a_second_run_reuses_the_recordings(run):
    base, report = run
    table = readme_table(report)
    assert table.startswith("| experiment") and "4.94" in table and "0.063" in table
    work = sorted(p.name for p in (base / "work").iterdir())
    mtimes = {p: (base / "work" / p / "frames.csv").stat().st_mtime for p in work}
    run_paper_bench(base / "again", sizes=TINY, workdir=base / "work")
    assert sorted(p.name for p in (base / "work").iterdir()) == work
    assert all((base / "work" / p / "frames.csv").stat().st_mtime == t for p, t in mtimes.items())
