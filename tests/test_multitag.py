"""The multi-tag coil (issue 14, section 3): declared, printed, learned, and fused from
several cameras on the paper's rig (one camera in front, one at each side)."""

from __future__ import annotations

import json
import re
import zlib
from dataclasses import replace

import cv2
import numpy as np
import pytest

from navapp.calibration.layout import layout_errors
from navapp.cli import main
from navapp.coilmesh import MULTI_TAG_COIL, CoilSpec, figure8_coil
from navapp.config import BodySpec, load_rig, save_rig
from navapp.geometry import make_T, so3_exp
from navapp.printkit import png_dpi

WING_IDS = (7, 8)


def test_multi_tag_coil_tags_sit_on_their_wings_facing_outward():
    _, single = figure8_coil(CoilSpec())
    _, multi = figure8_coil(MULTI_TAG_COIL)
    assert [t.id for t in single] == [4]
    assert [t.id for t in multi] == [4, *WING_IDS]
    assert np.array_equal(single[0].T_coil_tag, multi[0].T_coil_tag)  # the post tag unchanged
    for t, side in zip(multi[1:], (+1, -1), strict=True):
        centre, normal = t.T_coil_tag[:3, 3], t.T_coil_tag[:3, 2]
        assert side * centre[1] > MULTI_TAG_COIL.wing_radius_m  # over its own wing's outer half
        assert centre[2] < -MULTI_TAG_COIL.thickness_m  # above the wing's top face
        assert side * normal[1] > 0.5 and normal[2] < -0.7  # outward, away from the head
        assert t.size_m == pytest.approx(0.028)


def test_multi_tag_coil_rig_json_round_trip(tmp_path):
    sim = pytest.importorskip("navapp.sim")
    with sim.SimScene("paper-multitag", 0, image_scale=0.25) as scene:
        rig = scene.rig_for_recording
    save_rig(rig, tmp_path / "rig.json")
    coil = json.loads((tmp_path / "rig.json").read_text())["bodies"]["coil"]["tags"]
    assert [(t["id"], t["size_m"]) for t in coil] == [(4, 0.030), (7, 0.028), (8, 0.028)]
    back = load_rig(tmp_path / "rig.json")
    for a, b in zip(rig.bodies["coil"].tags, back.bodies["coil"].tags, strict=True):
        assert (a.id, a.size_m) == (b.id, b.size_m)
        assert np.allclose(a.T_body_tag, b.T_body_tag, atol=1e-12)


def _black_square_sizes_mm(img: np.ndarray, dpi: float) -> list[float]:
    """Edge (mm) of each tag's black square on a kit page, top to bottom."""
    n, _, stats, _ = cv2.connectedComponentsWithStats((img < 128).astype(np.uint8), 8)
    boxes = [tuple(int(v) for v in stats[k, :5]) for k in range(1, n)]
    squares = [b for b in boxes if abs(b[2] - b[3]) <= 2 and b[2] * 25.4 / dpi > 10]
    return [b[2] * 25.4 / dpi for b in sorted(squares, key=lambda b: b[1])]


def test_coil_kit_page_prints_each_tag_at_its_size_beside_its_mount(tmp_path, capsys):
    png, pdf = tmp_path / "coil.png", tmp_path / "coil.pdf"
    assert main(["print-tags", "--coil", "multi", "--out", str(png)]) == 0
    assert "multi-tag coil's kit" in capsys.readouterr().out
    dpi = png_dpi(png)
    img = cv2.imread(str(png), cv2.IMREAD_GRAYSCALE)
    sizes = _black_square_sizes_mm(img, dpi)
    px_mm = 25.4 / dpi  # cell edges snap to whole pixels: the square's two edges, half each
    assert len(sizes) == 3
    for got, want in zip(sizes, (30.0, 28.0, 28.0), strict=True):
        assert abs(got - want) <= px_mm + 1e-9, sizes
    pyapriltags = pytest.importorskip("pyapriltags")
    small = cv2.resize(img, None, fx=0.25, fy=0.25, interpolation=cv2.INTER_AREA)
    found = pyapriltags.Detector(families="tag36h11").detect(small)
    assert sorted(d.tag_id for d in found) == [4, *WING_IDS]
    # Where each goes is written beside it, in the PDF's text.
    assert main(["print-tags", "--coil", "multi", "--out", str(pdf)]) == 0
    data = pdf.read_bytes()
    streams = re.findall(rb"stream\n(.*?)\nendstream", data, re.S)
    text = b"".join(zlib.decompress(s) for s in streams).decode("ascii")
    for line in ("id 4  30 mm", "id 7  28 mm", "id 8  28 mm", "left \\(+y\\) wing", "right"):
        assert f"({line}" in text, line
    assert "on the post" in text


def test_print_tags_needs_ids_and_size_or_coil(capsys):
    assert main(["print-tags", "--out", "x.pdf"]) == 2
    assert "give --ids and --size-mm, or --coil" in capsys.readouterr().err
    assert main(["print-tags", "--coil", "multi", "--ids", "1", "--out", "x.pdf"]) == 2
    assert "drop --ids/--size-mm" in capsys.readouterr().err


# ----------------------------------------------------------------------------- rendered

STRIDE = 3  # 10 frames/s of the 30 frames/s scene: more motion for the same frames
FRAMES = 45
SCALE = 0.5


@pytest.fixture(scope="module")
def recording(tmp_path_factory):
    """``paper-multitag`` at half size, every third frame, and the true rig."""
    sim = pytest.importorskip("navapp.sim")
    from navapp.recording import RecordingWriter

    path = tmp_path_factory.mktemp("multitag") / "rec"
    with (
        sim.SimScene("paper-multitag", 1, image_scale=SCALE) as scene,
        RecordingWriter(path, scene.rig_for_recording, ".jpg", 90) as writer,
    ):
        for i in range(FRAMES):
            f = STRIDE * i
            writer.write_frame(i, scene.state(f).timestamp_s, scene.render(f))
        return path, scene.rig


def _misplaced(rig, body: str, ids: tuple[int, ...]):
    """The rig with the tags ``ids`` of ``body`` off by 3-4 mm and 3-4 deg (a hand-made mount)."""
    off = make_T(so3_exp(np.radians([3.0, -2.0, 2.0])), [0.003, -0.002, 0.002])
    tags = tuple(
        replace(t, T_body_tag=t.T_body_tag @ off) if t.id in ids else t
        for t in rig.bodies[body].tags
    )
    return replace(rig, bodies={**rig.bodies, body: BodySpec(body, tags)})


@pytest.mark.slow  # rendered recording
def test_calibrate_layout_learns_the_wing_tags(recording, tmp_path, capsys):
    path, true_rig = recording
    start = _misplaced(true_rig, "coil", WING_IDS)
    before = layout_errors(start, true_rig, "coil", 4)
    assert all(mm > 3.0 and deg > 3.0 for mm, deg in (before[7], before[8])), before
    save_rig(start, tmp_path / "start.json")
    out = tmp_path / "rig.json"
    args = [
        "calibrate",
        "layout",
        str(path),
        "--body",
        "coil",
        "--rig",
        str(tmp_path / "start.json"),
    ]
    assert main([*args, "--out", str(out)]) == 0
    print(capsys.readouterr().out)
    learned = load_rig(out)
    errors = layout_errors(learned, true_rig, "coil", 4)
    print(
        "layout error (mm, deg):", {k: (round(a, 3), round(b, 3)) for k, (a, b) in errors.items()}
    )
    for tid in WING_IDS:
        mm, deg = errors[tid]
        assert mm < 0.3 and deg < 0.3, (tid, mm, deg)
    post = {t.id: t for t in learned.bodies["coil"].tags}[4]
    assert np.allclose(post.T_body_tag, true_rig.bodies["coil"].tags[0].T_body_tag, atol=1e-9)


@pytest.mark.slow  # rendered recording
def test_multi_tag_coil_is_fused_from_several_cameras(recording, tmp_path):
    path, _ = recording
    out = tmp_path / "poses.jsonl"
    assert main(["track", str(path), "--out", str(out), "--no-anatomy"]) == 0
    coil = [json.loads(line)["bodies"]["coil"] for line in out.read_text().splitlines()]
    cameras = [len(c["cameras"]) for c in coil if c is not None]
    tags = {t for c in coil if c is not None for t in c["tags"]}
    share = np.mean(np.array(cameras) >= 2)
    print(f"coil tracked in {len(cameras)} of {len(coil)} frames, {100 * share:.0f} % from >= 2")
    assert len(cameras) >= 0.9 * FRAMES
    assert tags == {4, *WING_IDS}
    assert share >= 0.8
