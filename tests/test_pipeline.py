"""One navigation pipeline: ``navapp track`` and the live app run the same steps on the
same frames and write the same ``poses.jsonl``; a bad image is refused in the same words."""

from __future__ import annotations

import asyncio
import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from navapp.anatomy import Anatomy
from navapp.cli import main
from navapp.frames import CameraFrame, FrameSet
from navapp.pipeline import NavigationPipeline
from navapp.poses_jsonl import pose_record
from navapp.recording import Recording
from navapp.server.service.app import NavApp
from navapp.sim import simulate

FRAMES = 10
TRUNCATED = "truncated JPEG (no end-of-image marker)"


@pytest.fixture(scope="module")
def rec(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("rec") / "paper"
    simulate(path, "paper", FRAMES, 5, image_scale=0.5)
    return path


def frame_sets(rec: Recording) -> list[FrameSet]:
    """The recording's frames as a live source delivers them: JPEG bytes, capture times."""
    out = []
    for i, info in enumerate(rec.frames):
        frames = {}
        for cam in rec.rig.camera_names:
            _, data = rec.read_bytes(info.index, cam)
            frames[cam] = CameraFrame(cam, info.timestamp_s, jpeg=data)
        out.append(FrameSet(i, info.timestamp_s, frames))
    return out


class ReplaySource:
    """A live source replaying frame sets, each once the app has tracked the one before,
    so none is skipped (a live source is never waited for; this one waits for the test)."""

    kind = "replay"

    def __init__(self, rig, sets: list[FrameSet]) -> None:
        self.rig = rig
        self.sets = sets
        self.go = asyncio.Event()
        self.tracked = lambda: 0

    async def frames(self):
        await self.go.wait()
        for i, fs in enumerate(self.sets):
            while self.tracked() < i:
                await asyncio.sleep(0.002)
            yield fs
        await asyncio.Event().wait()  # all delivered: a source that ends is restarted

    def status(self) -> dict:
        return {}

    def close(self) -> None:
        pass


def without_timings(line: dict) -> dict:
    """A poses.jsonl line without what measures the machine (detection time)."""
    for c in line["cameras"].values():
        del c["detect_ms"]
    return line


def read_lines(path: Path) -> list[dict]:
    return [without_timings(json.loads(x)) for x in path.read_text().splitlines()]


def test_the_live_app_records_what_navapp_track_gives_for_the_same_frames(rec, tmp_path) -> None:
    recording = Recording.open(rec)
    source = ReplaySource(recording.rig, frame_sets(recording))
    anatomy = Anatomy.load_template()

    async def live() -> Path:
        app = NavApp(source, anatomy, session_dir=tmp_path / "session")
        source.tracked = lambda: app.frames_tracked
        await app.start()
        try:
            app.start_recording("take")
            source.go.set()
            while app.frames_tracked < FRAMES:
                await asyncio.sleep(0.01)
            return Path(app.stop_recording()["last"]["path"])
        finally:
            await app.stop()

    live_dir = asyncio.run(asyncio.wait_for(live(), 300))
    out = tmp_path / "retracked.jsonl"
    assert main(["track", str(live_dir), "--out", str(out), "--quiet"]) == 0
    shown, retracked = read_lines(live_dir / "poses.jsonl"), read_lines(out)
    assert [d["frame"] for d in shown] == list(range(FRAMES))
    assert sum(d["T_head_coil"] is not None for d in shown) >= FRAMES // 2
    assert any(d["frames_averaged"] > 1 for d in shown)  # the filter ran
    assert any(d["stim"] is not None for d in shown)
    assert shown == retracked  # every key, every number: one pipeline, one writer


def test_navapp_track_output_is_the_pipeline_step_of_each_frame(rec, tmp_path) -> None:
    out = tmp_path / "poses.jsonl"
    assert main(["track", str(rec), "--out", str(out), "--quiet"]) == 0
    recording = Recording.open(rec)
    pipeline = NavigationPipeline(recording.rig, Anatomy.load_template())
    stepped = [without_timings(pose_record(pipeline.step(fs))) for fs in frame_sets(recording)]
    assert stepped == read_lines(out)


def _bad_images(rec: Path, cam: str, frame: int) -> dict[str, bytes]:
    data = (rec / cam / f"{frame:06d}.jpg").read_bytes()
    small = cv2.imencode(".jpg", np.zeros((100, 120, 3), np.uint8))[1].tobytes()
    return {TRUNCATED: data[: len(data) // 3], "image is 120x100, rig.json says": small}


@pytest.mark.parametrize("kind", [TRUNCATED, "image is 120x100, rig.json says"])
def test_a_bad_image_is_reported_the_same_way_live_and_offline(rec, tmp_path, kind) -> None:
    cam, frame = "cam1", 3
    bad = _bad_images(rec, cam, frame)[kind]
    offline = tmp_path / "rec"
    shutil.copytree(rec, offline)
    (offline / cam / f"{frame:06d}.jpg").write_bytes(bad)
    out = tmp_path / "poses.jsonl"
    assert main(["track", str(offline), "--out", str(out), "--quiet"]) == 0
    offline_line = json.loads(out.read_text().splitlines()[frame])
    offline_error = offline_line["cameras"][cam]["error"]

    recording = Recording.open(rec)
    pipeline = NavigationPipeline(recording.rig)
    fs = frame_sets(recording)[frame]
    fs.frames[cam] = CameraFrame(cam, fs.timestamp_s, jpeg=bad)
    st = pipeline.step(fs)
    live_error = st.cameras[cam].error
    assert st.cameras[cam].state == "no frame"
    assert pose_record(st)["cameras"][cam] == offline_line["cameras"][cam] | {"error": live_error}
    assert offline_error == f"{offline / cam / f'{frame:06d}.jpg'}: {live_error.split(': ', 1)[1]}"
    assert live_error.startswith(f"{cam} frame {frame}: {kind}")
