"""The report writer (report.html, report.json, PNGs) and the --report of calibrate and register."""

from __future__ import annotations

import json
import re
from dataclasses import replace

import numpy as np
import pytest

from navapp.anatomy import Anatomy
from navapp.anatomy.digitize import register_digitization
from navapp.cli import main
from navapp.geometry import make_T, so3_exp
from navapp.report import plots
from navapp.report.document import NEEDS_TRUTH, Plot, Report, Section, Table, cell, write_report
from navapp.report.pictures import registration_report
from navapp.sim import SimScene, get_params
from navapp.sim.presets import SHORT_DIGITIZATION, Events

PNG = b"\x89PNG\r\n\x1a\n"


def _report() -> Report:
    png = plots.grouped_bars(["a", "b"], {"x": [1.0, None]}, title="t", ylabel="y (mm)")
    return Report(
        title="a <test> report",
        kind="navapp-test/1",
        sections=[
            Section(
                "first",
                "First",
                summary="what & how",
                data={"published": {"mean_px": 0.063}, "navapp": {"joint": float("nan")}},
                tables=[Table("t1", ["name", "value"], [["x", 0.1234567], ["y", None]])],
                plots=[Plot("first_plot", "a plot", png)],
                notes=["a note"],
            ),
            Section("second", "Second", status=NEEDS_TRUTH, summary="needs the truth"),
        ],
        meta={"command": "navapp test"},
        verdicts=[{"camera": "cam0", "verdict": "recalibrate", "why": "grew"}],
    )


def test_writes_html_json_and_pngs(tmp_path):
    written = write_report(_report(), tmp_path / "out")
    assert sorted(p.name for p in written) == ["first_plot.png", "report.html", "report.json"]
    assert (tmp_path / "out" / "first_plot.png").read_bytes().startswith(PNG)
    d = json.loads((tmp_path / "out" / "report.json").read_text())
    assert list(d["sections"]) == ["first", "second"]
    first = d["sections"]["first"]
    assert first["published"] == {"mean_px": 0.063}
    assert first["navapp"] == {"joint": None}  # NaN is not JSON
    assert first["plots"] == ["first_plot.png"]
    assert first["tables"][0]["rows"] == [["x", 0.1234567], ["y", None]]
    assert d["sections"]["second"]["status"] == NEEDS_TRUTH
    assert d["verdicts"][0]["verdict"] == "recalibrate"


def test_html_is_self_contained_and_escaped(tmp_path):
    write_report(_report(), tmp_path)
    page = (tmp_path / "report.html").read_text()
    assert "data:image/png;base64," in page
    assert not re.search(r"(src|href)=['\"](https?:)?//", page)  # nothing fetched from a network
    assert "a &lt;test&gt; report" in page and "what &amp; how" in page
    assert "needs ground truth" in page and "verdict-bad" in page
    assert "0.1235" in page and "<td>-</td>" in page


def test_cells_read_as_people_read_them():
    assert [cell(x) for x in (None, float("nan"), 0.0, 3, True)] == ["-", "-", "0", "3", "yes"]
    assert cell(0.06312) == "0.0631" and cell(4.9412) == "4.94" and cell(590.4) == "590.4"
    assert cell(0.00042) == "0.00042"


def test_each_plot_renders_a_png():
    edges = [300.0, 350.0, 400.0]
    images = [
        plots.box_by_distance(
            {"cam0": {"own": [[0.05, 0.06], [0.07]]}},
            edges,
            title="t",
            ylabel="px",
            reference={"cam0": 0.063},
        ),
        plots.precision_panels(
            ["P1 cam0"], [("sd", "mm", {"joint": [0.01]}, (0.07, 0.09), None)], "t"
        ),
        plots.target_errors(
            ["A1", "A2"],
            [("cortex", {"joint": [1.0, None]})],
            bins_mm=(4.0, 6.0),
            paper_mean_mm=4.94,
            title="t",
        ),
        plots.timing(
            {"joint": [30.0, 35.0]},
            {"joint": {"decode": 5.0, "detect": 20.0}},
            paper_mean_s=0.59,
            paper_range_s=(0.34, 0.88),
            limit_s=0.8,
            title="t",
        ),
        plots.coverage_map(
            [np.array([[10.0, 10.0], [600.0, 400.0]])], [0.2], (640, 480), title="t", grid=(8, 6)
        ),
        plots.scalp_distances(
            np.array([[0.0, 0.0, 0.1], [0.05, 0.0, 0.08]]), np.array([0.2, 1.5]), title="t"
        ),
    ]
    for im in images:
        assert im.startswith(PNG) and len(im) > 5000


def test_calibrate_intrinsics_report(tmp_path, shared_data, capsys):
    chess = shared_data / "calibration" / "opencv_stereo_chessboard"
    refs = json.loads((chess / "published_references.json").read_text())
    left = [str(chess / name) for name in refs["images"]["left"]]
    out = tmp_path / "report"
    args = ["--board", "chessboard", "--cols", "9", "--rows", "6", "--square-mm", "25"]
    rc = main(["calibrate", "intrinsics", *left, *args, "--report", str(out)])
    assert rc == 0, capsys.readouterr().err
    d = json.loads((out / "report.json").read_text())
    cov, views = d["sections"]["coverage"], d["sections"]["views"]
    assert cov["image_size"] == [640, 480] and 0.3 < cov["coverage"] <= 1.0
    assert len(views["views"]) == 13 == len(views["tables"][0]["rows"])
    assert 0.2 < views["rms_px"] < 0.6  # OpenCV publishes 0.393 px for these
    for name in ("coverage.png", "view_residuals.png"):
        assert (out / name).read_bytes().startswith(PNG)


@pytest.fixture(scope="module")
def registration():
    """A registration from the simulated session's true poses with tracking-sized noise."""
    short = replace(get_params("registration"), digitization=SHORT_DIGITIZATION, events=Events())
    rng = np.random.default_rng(0)
    with SimScene(short, 3, image_scale=0.25) as sc:
        poses = {
            f: {
                k: T
                @ make_T(
                    so3_exp(rng.normal(scale=np.radians(0.1), size=3)),
                    rng.normal(scale=0.2e-3, size=3),
                )
                for k, T in sc.state(f).T_world_body.items()
            }
            for f in range(sc.digitization_frames)
        }
        steps = sc.digitization_steps(sc.digitization_frames)
    return register_digitization(poses, steps, Anatomy.load_template(), tool="pointer")


def test_registration_report(tmp_path, registration):
    write_report(registration_report(registration, "navapp register REC"), tmp_path)
    d = json.loads((tmp_path / "report.json").read_text())
    scalp, fid = d["sections"]["scalp"], d["sections"]["fiducials"]
    assert scalp["points"] == len(registration.scalp_points_head) > 10
    assert scalp["distances_mm"]["median"] < 1.0
    assert set(fid["fre_mm"]) == {"nasion", "lpa", "rpa"}
    assert [r[0] for r in fid["tables"][0]["rows"]] == list(registration.fiducial_error_mm)
    for name in ("scalp_points.png", "fiducial_errors.png"):
        assert (tmp_path / name).read_bytes().startswith(PNG)
