"""Where the tracker looks: on the first frame every camera searches its whole image
(before, only the camera whose turn it was did, and the others reported windows around
nothing); afterwards the tracked tags are searched in windows; a body lost to a quick
move is searched, undecimated, around where it was last seen."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from navapp.frames import decode_gray
from navapp.recording import Recording
from navapp.sim import SimScene, simulate
from navapp.tracking import tracker as tracker_mod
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
    # Windows search undecimated: they find every tag the full search found, and oblique
    # ones it missed (the front camera's cheek tags at 72 deg on the paper's placement).
    found = {c: (len(first[c].views), len(r.views)) for c, r in later.items()}
    assert all(n_later >= n_first for n_first, n_later in found.values()), found


# On `hard` (seed 1) the coil is tracked at frame 118, then blurred by a quick move (8-15 px)
# until frame 124; in frames 125-127 its tag is blurred 3-8 px and dim, which a full
# image searched decimated misses and a window searched undecimated reads.
HARD_FRAMES = range(118, 128)
RECOVERED = (125, 126, 127)


@pytest.fixture(scope="module")
def hard_frames() -> tuple[SimScene, list[dict]]:
    """The frames as a recording holds them: JPEG at the preset's quality, read grey."""
    scene = SimScene("hard", 1)
    q = [cv2.IMWRITE_JPEG_QUALITY, scene.params.sensor.jpeg_quality]
    frames = []
    for f in HARD_FRAMES:
        images = {
            c: cv2.imencode(".jpg", img, q)[1].tobytes() for c, img in scene.render(f).items()
        }
        frames.append({c: decode_gray(data, f"{c}/{f}") for c, data in images.items()})
    return scene, frames


def _track(scene: SimScene, frames: list[dict]) -> dict[int, np.ndarray | None]:
    """Track from frame 118 on, the bodies tracked at frame 117 where they truly were."""
    tracker = Tracker(scene.rig)
    tracker.last = dict(scene.state(HARD_FRAMES[0] - 1).T_world_body)
    tracker.last_seen = dict(tracker.last)
    tracker.lost_frames = dict.fromkeys(tracker.lost_frames, 0)
    out = {}
    for f, images in zip(HARD_FRAMES, frames, strict=True):
        out[f] = tracker.process(images, f, f / scene.fps).T_world("coil")
    return out


@pytest.mark.slow
def test_a_coil_lost_to_blur_is_found_again_around_its_last_pose(hard_frames, monkeypatch):
    scene, frames = hard_frames
    T_world_coil = _track(scene, frames)
    assert T_world_coil[118] is not None
    for f in RECOVERED:
        assert T_world_coil[f] is not None, f"frame {f}: coil not found"
        true = scene.state(f).T_world_body["coil"]
        assert np.linalg.norm(T_world_coil[f][:3, 3] - true[:3, 3]) < 2e-3, f
    monkeypatch.setattr(tracker_mod, "COAST_FRAMES", 0)  # the search as it was before...
    # ...without the pattern fit of smeared tags (tests/test_blur_track.py)
    monkeypatch.setattr(Tracker, "_fit_blurred", lambda self, images, cams, t_s: (cams, False))
    assert all(_track(scene, frames)[f] is None for f in RECOVERED)
