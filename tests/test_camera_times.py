"""Per-camera capture times: frames.csv's t_<camera> columns and rig.json's row_time_s,
read back as written, optional (recordings without them read as before), and refused in
one line naming the file, line and column when they cannot be capture times."""

from __future__ import annotations

import copy
import re

import numpy as np
import pytest

from navapp.config import RigError, rig_from_dict, rig_to_dict
from navapp.frames import CameraFrame, FrameSet
from navapp.recording import Recording, RecordingError, RecordingWriter


def _two_camera_rig(rig_dict: dict) -> dict:
    d = copy.deepcopy(rig_dict)
    cam1 = copy.deepcopy(d["cameras"][0])
    cam1["name"] = "cam1"
    d["cameras"].append(cam1)
    return d


def _write(path, rig_dict, times: list[dict[str, float]] | None):
    rig = rig_from_dict(rig_dict)
    img = np.full((480, 640), 128, np.uint8)
    with RecordingWriter(path, rig, camera_times=times is not None) as w:
        for i in range(3):
            w.write_frame(
                i, i / 30, {"cam0": img, "cam1": img}, None if times is None else times[i]
            )
    return path


def test_round_trip_without_camera_times(tmp_path, rig_dict):
    path = _write(tmp_path / "rec", _two_camera_rig(rig_dict), None)
    assert (path / "frames.csv").read_text().splitlines()[0] == "frame,timestamp_s"
    rec = Recording.open(path)
    assert [f.camera_times_s for f in rec.frames] == [None, None, None]
    fs = FrameSet(0, rec.frames[0].timestamp_s, {}, camera_times_s=rec.frames[0].camera_times_s)
    assert fs.capture_times() == {}  # every camera at the frame set's time


def test_round_trip_with_camera_times(tmp_path, rig_dict):
    times = [
        {"cam0": 0.012345, "cam1": 0.000002},
        {"cam0": 1 / 30 + 0.0151, "cam1": 1 / 30 - 0.0029},
        {"cam0": 2 / 30 + 0.0008},  # cam1 delivered no frame: an empty cell
    ]
    path = _write(tmp_path / "rec", _two_camera_rig(rig_dict), times)
    lines = (path / "frames.csv").read_text().splitlines()
    assert lines[0] == "frame,timestamp_s,t_cam0,t_cam1"
    assert lines[3].endswith(",")
    rec = Recording.open(path)
    assert rec.warnings == []
    for info, want in zip(rec.frames, times, strict=True):
        assert info.camera_times_s.keys() == want.keys()
        for cam, t in want.items():
            assert info.camera_times_s[cam] == pytest.approx(t, abs=5e-7)


def test_live_frames_carry_their_own_times():
    frames = {
        "cam0": CameraFrame("cam0", 10.010, jpeg=b"\xff\xd8..."),
        "cam1": CameraFrame("cam1", 10.027, jpeg=b"\xff\xd8..."),
        "cam2": CameraFrame("cam2", 10.010, error="no frame in time"),
    }
    fs = FrameSet(4, 10.010, frames)
    assert fs.capture_times() == {"cam0": 10.010, "cam1": 10.027}


@pytest.mark.parametrize(
    ("header", "row", "message"),
    [
        (
            "frame,timestamp_s,t_cam0,t_cam1",
            "1,0.033,0.04,abc",
            "line 3: column t_cam1: expected seconds, got 'abc'",
        ),
        (
            "frame,timestamp_s,t_cam0,t_cam1",
            "1,0.033,nan,0.03",
            "line 3: column t_cam0: expected seconds, got 'nan'",
        ),
        (
            "frame,timestamp_s,t_cam0,t_cam1",
            "1,0.033,inf,0.03",
            "line 3: column t_cam0: expected seconds, got 'inf'",
        ),
        (
            "frame,timestamp_s,t_cam0,t_cam1",
            "1,0.033,33.0,0.03",
            "line 3: column t_cam0: 33 s is +32.967 s from timestamp_s",
        ),
        (
            "frame,timestamp_s,t_cam0,t_cam7",
            "1,0.033,0.03,0.03",
            "line 1: column t_cam7: no camera 'cam7' in rig.json",
        ),
        (
            "frame,timestamp_s,t_cam0,t_cam0",
            "1,0.033,0.03,0.03",
            "line 1: column t_cam0 is given twice",
        ),
    ],
)
def test_malformed_camera_times_name_file_line_and_column(tmp_path, rig_dict, header, row, message):
    path = _write(tmp_path / "rec", _two_camera_rig(rig_dict), None)
    (path / "frames.csv").write_text(f"{header}\n0,0.0,0.001,0.002\n{row}\n")
    with pytest.raises(RecordingError) as e:
        Recording.open(path)
    text = str(e.value)
    assert "\n" not in text
    assert text.startswith(str(path / "frames.csv") + ": ")
    assert message in text


def test_other_extra_columns_are_still_ignored(tmp_path, rig_dict):
    path = _write(tmp_path / "rec", _two_camera_rig(rig_dict), None)
    (path / "frames.csv").write_text("frame,timestamp_s,note\n0,0.0,hello\n")
    assert Recording.open(path).frames[0].camera_times_s is None


def test_row_time_round_trip_and_bad_values(rig_dict):
    assert "row_time_s" not in rig_to_dict(rig_from_dict(rig_dict))["cameras"][0]
    d = copy.deepcopy(rig_dict)
    d["cameras"][0]["row_time_s"] = 2.4e-5
    rig = rig_from_dict(d)
    assert rig.cameras[0].row_time_s == 2.4e-5
    assert rig_from_dict(rig_to_dict(rig)).cameras[0].row_time_s == 2.4e-5
    for bad in (-1e-6, 0.024, "fast", True):
        d["cameras"][0]["row_time_s"] = bad
        with pytest.raises(RigError, match=re.escape("rig.json: cameras[0].row_time_s: expected")):
            rig_from_dict(d)


def test_live_recorder_writes_each_cameras_capture_time(tmp_path, rig_dict):
    import cv2

    from navapp.cameras.live_recording import LiveRecorder

    rig = rig_from_dict(_two_camera_rig(rig_dict))
    jpeg = cv2.imencode(".jpg", np.full((480, 640), 90, np.uint8))[1].tobytes()
    rec = LiveRecorder(tmp_path / "live", rig)
    for i, (t0, t1) in enumerate([(100.000, 100.021), (100.034, 100.052)]):
        frames = {
            "cam0": CameraFrame("cam0", t0, jpeg=jpeg),
            "cam1": CameraFrame("cam1", t1, jpeg=jpeg),
        }
        assert rec.offer(FrameSet(i, min(t0, t1), frames))
    rec.stop()
    read = Recording.open(tmp_path / "live")
    assert [f.timestamp_s for f in read.frames] == pytest.approx([0.0, 0.034], abs=1e-6)
    assert read.frames[0].camera_times_s == pytest.approx({"cam0": 0.0, "cam1": 0.021}, abs=1e-6)
    assert read.frames[1].camera_times_s == pytest.approx({"cam0": 0.034, "cam1": 0.052}, abs=1e-6)


def test_simulated_free_running_cameras_write_their_times(tmp_path):
    import json

    from navapp.config import load_rig
    from navapp.sim import simulate

    simulate(tmp_path / "u", "unsync", 2, 1, image_scale=0.2)
    rec = Recording.open(tmp_path / "u")
    assert all(c.row_time_s > 0 for c in load_rig(tmp_path / "u" / "rig.json").cameras)
    truth = [
        json.loads(x) for x in (tmp_path / "u" / "truth" / "poses.jsonl").read_text().splitlines()
    ]
    for info, tr in zip(rec.frames, truth, strict=True):
        times = info.camera_times_s
        assert set(times) == {"cam0", "cam1", "cam2"}
        assert info.timestamp_s == pytest.approx(min(times.values()), abs=1e-6)  # the earliest
        assert tr["timestamp_s"] == pytest.approx(info.timestamp_s, abs=1e-6)
        for cam, t in times.items():
            assert tr["cameras"][cam]["t_s"] == pytest.approx(t, abs=1e-6)
            assert set(tr["cameras"][cam]) >= {"T_world_head", "T_world_coil", "T_head_coil"}
    simulate(tmp_path / "s", "unsync-sync", 1, 1, image_scale=0.2)
    assert (tmp_path / "s" / "frames.csv").read_text().startswith("frame,timestamp_s\n")
