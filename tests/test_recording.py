"""Recording folders: round trip, and bad input that names the file at fault."""

import re

import numpy as np
import pytest

from navapp.config import rig_from_dict
from navapp.recording import (
    FrameError,
    Recording,
    RecordingError,
    RecordingWriter,
    decode_gray,
)


def _write(tmp_path, rig_dict, n=3):
    rig = rig_from_dict(rig_dict)
    rng = np.random.default_rng(0)
    with RecordingWriter(tmp_path / "rec", rig) as w:
        for i in range(n):
            w.write_frame(i, i / 30, {"cam0": rng.integers(0, 255, (480, 640), dtype=np.uint8)})
    return tmp_path / "rec"


def test_round_trip(tmp_path, rig_dict):
    rec = Recording.open(_write(tmp_path, rig_dict))
    assert [f.index for f in rec.frames] == [0, 1, 2]
    assert rec.frames[1].timestamp_s == pytest.approx(1 / 30, abs=1e-6)
    assert rec.read_gray(2, "cam0").shape == (480, 640)


def test_png_frames_are_read(tmp_path, rig_dict):
    path = _write(tmp_path, rig_dict, 1)
    import cv2

    img = np.full((480, 640), 77, np.uint8)
    (path / "cam0" / "000000.jpg").unlink()
    cv2.imwrite(str(path / "cam0" / "000000.png"), img)
    assert Recording.open(path).read_gray(0, "cam0")[0, 0] == 77


def test_truncated_frames_csv_keeps_good_rows(tmp_path, rig_dict):
    path = _write(tmp_path, rig_dict)
    text = (path / "frames.csv").read_text()
    (path / "frames.csv").write_text(text[: text.rindex(",") + 1])  # last row cut after comma
    rec = Recording.open(path)
    assert [f.index for f in rec.frames] == [0, 1]
    assert "frames.csv: line 4: bad row" in rec.warnings[0]


def test_bad_header_and_missing_rig(tmp_path, rig_dict):
    path = _write(tmp_path, rig_dict)
    (path / "frames.csv").write_text("idx,t\n0,0\n")
    with pytest.raises(RecordingError, match=re.escape("frames.csv: header must start")):
        Recording.open(path)
    (path / "rig.json").unlink()
    with pytest.raises(ValueError, match=re.escape("rig.json: cannot read")):
        Recording.open(path)


def test_missing_and_corrupt_images_name_the_file(tmp_path, rig_dict):
    path = _write(tmp_path, rig_dict)
    rec = Recording.open(path)
    (path / "cam0" / "000001.jpg").unlink()
    with pytest.raises(FrameError, match=re.escape("cam0/000001.jpg: missing image")):
        rec.read_gray(1, "cam0")
    data = (path / "cam0" / "000002.jpg").read_bytes()
    (path / "cam0" / "000002.jpg").write_bytes(data[: len(data) // 2])
    with pytest.raises(FrameError, match=re.escape("000002.jpg: truncated JPEG")):
        rec.read_gray(2, "cam0")
    with pytest.raises(FrameError, match=re.escape("x.jpg: not a decodable image")):
        decode_gray(b"\x89PNG garbage garbage", "x.jpg")


def test_wrong_image_size_is_rejected(tmp_path, rig_dict):
    path = _write(tmp_path, rig_dict, 1)
    rig_dict["cameras"][0]["width"] = 800
    rig = rig_from_dict(rig_dict)
    data = (path / "cam0" / "000000.jpg").read_bytes()
    msg = "image is 640x480, rig.json says cam0 is 800x480"
    with pytest.raises(FrameError, match=re.escape(msg)):
        decode_gray(data, "000000.jpg", rig.camera("cam0"))
