"""The six-camera preset (issue 14: the cost of more cameras): it renders, and the three
cameras it adds to the paper's rig really take part in tracking."""

from __future__ import annotations

import json

import pytest

FRAMES = 12


@pytest.mark.slow  # rendered recording, six cameras
def test_six_camera_preset_renders_and_tracks(tmp_path) -> None:
    from navapp.bench import RunFigures, evaluate
    from navapp.offline import offline_pipeline, track_to_file
    from navapp.recording import Recording
    from navapp.sim import get_params, simulate

    params = get_params("six")
    assert [c.name for c in params.cameras] == [f"cam{i}" for i in range(6)]
    assert params.cameras[:3] == get_params("paper").cameras  # the paper's rig, plus three
    rec = tmp_path / "six"
    simulate(rec, "six", FRAMES, 1, image_scale=0.5)
    rig = Recording.open(rec).rig
    assert len(rig.cameras) == 6
    out = tmp_path / "poses.jsonl"
    summary = track_to_file(rec, out, offline_pipeline(rig), progress=False)
    assert summary.frames == FRAMES and summary.frames_with == {"head": FRAMES, "coil": FRAMES}
    lines = [json.loads(line) for line in out.read_text().splitlines()]
    added = {"cam3", "cam4", "cam5"}
    # the cameras behind the head see the back tag: the head is fused from them too
    assert all(added & set(ln["bodies"]["head"]["cameras"]) for ln in lines)
    assert all(ln["cameras"][c]["tags"] for ln in lines for c in added)
    fig = RunFigures("six", "apriltag", "joint", summary.frames, cameras=len(rig.cameras))
    evaluate(rec, out, fig, rig)
    assert len(fig.p20_err_mm) == FRAMES and max(fig.p20_err_mm) < 1.0
