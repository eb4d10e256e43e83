"""Where the tracker looks: on the first frame every camera searches its whole image
(before, only the camera whose turn it was did, and the others reported windows around
nothing); afterwards the tracked tags are searched in windows."""

from __future__ import annotations

from pathlib import Path

import pytest

from navapp.recording import Recording
from navapp.sim import simulate
from navapp.tracking.tracker import Tracker


@pytest.fixture(scope="module")
def rec(tmp_path_factory) -> Recording:
    path: Path = tmp_path_factory.mktemp("rec") / "paper"
    simulate(path, "paper", 3, 1, image_scale=0.5)
    return Recording.open(path)


def test_every_camera_searches_its_full_image_on_the_first_frame(rec) -> None:
    tracker = Tracker(rec.rig)
    results = []
    for info in rec.frames:
        images = {c: rec.read_gray(info.index, c) for c in rec.rig.camera_names}
        results.append(tracker.process(images, info.index, info.timestamp_s))
    first = results[0].cameras
    assert {c: r.search for c, r in first.items()} == dict.fromkeys(first, "full")
    assert all(r.views for r in first.values()), {c: len(r.views) for c, r in first.items()}
    assert results[0].T_world("head") is not None
    later = results[-1].cameras
    assert {c: r.search for c, r in later.items()} == dict.fromkeys(later, "roi")
    assert [len(r.views) for r in later.values()] == [len(r.views) for r in first.values()]
