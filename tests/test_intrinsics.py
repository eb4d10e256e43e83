"""Intrinsic calibration: published results on real data, bad input, frame selection.

Real data (../shared/data/calibration, README sections 2a and 2b): OpenCV's left
chessboard images against its published ``left_intrinsics.yml`` (flags=2), and the
opencv_contrib ChArUco tutorial images against ``tutorial_camera_charuco.yml`` (flags=0).
Synthetic data: a chessboard rendered through a known camera with distortion and noise.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from navapp.calibration.boards import BoardSpec
from navapp.calibration.intrinsics import (
    BoardDetector,
    CalibrationError,
    CameraIntrinsics,
    calibrate_intrinsics,
    load_intrinsics,
    save_calibration,
    select_views,
)
from navapp.cli import main
from navapp.config import load_rig

CHESS = BoardSpec("chessboard", 9, 6, 0.025)
CHESS_ARGS = ["--board", "chessboard", "--cols", "9", "--rows", "6", "--square-mm", "25"]
CHARUCO = BoardSpec("charuco", 5, 7, 0.04, 0.02, "DICT_6X6_250")


def _read_fs(path: Path) -> dict:
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    assert fs.isOpened(), path
    out = {
        "K": fs.getNode("camera_matrix").mat(),
        "dist": fs.getNode("distortion_coefficients").mat().ravel(),
        "width": int(fs.getNode("image_width").real()),
        "height": int(fs.getNode("image_height").real()),
        "rms": fs.getNode("avg_reprojection_error").real(),
        "flags": int(fs.getNode("flags").real()),
    }
    fs.release()
    return out


def _files_source(files: list[Path]):
    def frames(wanted):
        for p in files:
            if wanted is None or p.name in wanted:
                yield p.name, cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)

    return frames


@pytest.fixture
def chess_dir(shared_data: Path) -> Path:
    return shared_data / "calibration" / "opencv_stereo_chessboard"


@pytest.fixture
def left_images(chess_dir: Path) -> list[Path]:
    refs = json.loads((chess_dir / "published_references.json").read_text())
    return [chess_dir / name for name in refs["images"]["left"]]


# ---------------------------------------------------------------- real data


def test_chessboard_reproduces_opencv_published_left(tmp_path, chess_dir, left_images, capsys):
    out = tmp_path / "cam.yml"
    rc = main(["calibrate", "intrinsics", *map(str, left_images), *CHESS_ARGS, "--out", str(out)])
    assert rc == 0, capsys.readouterr().err
    got = _read_fs(out)  # OpenCV's own reader, as any OpenCV user would
    ref = _read_fs(chess_dir / "left_intrinsics.yml")
    assert got["flags"] == ref["flags"] == cv2.CALIB_FIX_ASPECT_RATIO  # the CLI default
    assert (got["width"], got["height"]) == (ref["width"], ref["height"]) == (640, 480)
    assert abs(got["K"][0, 0] / ref["K"][0, 0] - 1) < 0.005
    assert abs(got["K"][1, 1] / ref["K"][1, 1] - 1) < 0.005
    assert abs(got["K"][0, 2] - ref["K"][0, 2]) < 2.0
    assert abs(got["K"][1, 2] - ref["K"][1, 2]) < 2.0
    assert abs(got["rms"] - ref["rms"]) < 0.05
    assert len(got["dist"]) == 5
    fs = cv2.FileStorage(str(out), cv2.FILE_STORAGE_READ)
    assert fs.getNode("per_view_reprojection_errors").mat().shape == (13, 1)
    assert int(fs.getNode("nb_frames").real()) == 13
    fs.release()
    assert out.read_text().startswith("%YAML")


def test_charuco_reproduces_opencv_contrib_tutorial(shared_data):
    d = shared_data / "calibration" / "opencv_charuco"
    ref = json.loads((d / "board_and_reference.json").read_text())
    b = ref["board"]
    spec = BoardSpec(
        "charuco",
        b["squares_x"],
        b["squares_y"],
        b["square_length_m"],
        b["marker_length_m"],
        "DICT_6X6_250",
    )
    files = [d / name for name in ref["calibration_images"]]
    result = calibrate_intrinsics(_files_source(files), spec, flags=0, source=str(d))
    pub = _read_fs(d / "tutorial_camera_charuco.yml")
    K = result.intrinsics.K
    assert len(result.views) == 4
    assert abs(K[0, 0] / pub["K"][0, 0] - 1) < 0.01
    assert abs(K[1, 1] / pub["K"][1, 1] - 1) < 0.01
    assert abs(result.intrinsics.rms_px - pub["rms"]) < 0.05
    assert result.poorly_constrained  # 4 views at one tilt: fx is only known to ~3 %


def test_loads_opencv_published_files_and_own_json(tmp_path, chess_dir, shared_data):
    left = load_intrinsics(chess_dir / "left_intrinsics.yml", expected_size=(640, 480))
    assert left.fx == pytest.approx(535.915733961632)
    assert left.dist.shape == (5,)
    tut = load_intrinsics(shared_data / "calibration/opencv_charuco/tutorial_camera_charuco.yml")
    assert tut.K[1, 1] == pytest.approx(456.7670793514689)  # a 1x5 distortion row also works
    for suffix in (".yml", ".json"):
        path = tmp_path / f"c{suffix}"
        save_calibration(left, path)
        back = load_intrinsics(path, expected_size=(640, 480))
        np.testing.assert_allclose(back.K, left.K)
        np.testing.assert_allclose(back.dist, left.dist)
        assert back.rms_px == pytest.approx(left.rms_px)
    json.loads((tmp_path / "c.json").read_text())  # plain JSON, no FileStorage comments
    plain = tmp_path / "plain.json"
    plain.write_text(json.dumps(left.rig_camera_entry("cam0")))
    np.testing.assert_allclose(load_intrinsics(plain).K, left.K)


def test_rig_camera_entry_and_apply(tmp_path, chess_dir, rig_dict, capsys):
    rig_path = tmp_path / "rig.json"
    rig_path.write_text(json.dumps(rig_dict))  # cam0 is 640x480
    cal = chess_dir / "left_intrinsics.yml"
    assert main(["calibrate", "apply", str(cal), "--rig", str(rig_path), "--camera", "cam0"]) == 0
    cam = load_rig(rig_path).camera("cam0")
    assert cam.fx == pytest.approx(535.915733961632)
    assert cam.T_world_cam is not None  # the pose is kept
    entry = load_intrinsics(cal).rig_camera_entry("cam1")
    assert set(entry) == {"name", "width", "height", "K", "dist", "T_world_cam"}
    capsys.readouterr()


# ---------------------------------------------------------------- bad input


def _one_line_error(capsys, *words: str) -> str:
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and err.startswith("error: "), err
    for w in words:
        assert w in err, err
    return err


def test_images_without_a_board(tmp_path, capsys):
    rng = np.random.default_rng(0)
    for i in range(3):
        img = cv2.GaussianBlur(rng.integers(0, 255, (240, 320), dtype=np.uint8), (0, 0), 3)
        cv2.imwrite(str(tmp_path / f"noise{i}.png"), img)
    assert main(["calibrate", "intrinsics", str(tmp_path), *CHESS_ARGS]) == 2
    _one_line_error(capsys, str(tmp_path), "no chessboard 9x6", "3 images")


def test_board_of_the_wrong_size(left_images, capsys):
    files = list(map(str, left_images))
    smaller = ["--board", "chessboard", "--cols", "8", "--rows", "6", "--square-mm", "25"]
    assert main(["calibrate", "intrinsics", *files, *smaller]) == 2
    _one_line_error(capsys, "left02.jpg", "larger than the chessboard 8x6", "--cols/--rows")
    larger = ["--board", "chessboard", "--cols", "10", "--rows", "7", "--square-mm", "25"]
    assert main(["calibrate", "intrinsics", *files, *larger]) == 2
    _one_line_error(capsys, "no chessboard 10x7", "--cols 9 --rows 6")


def test_charuco_of_the_wrong_size(shared_data):
    files = sorted((shared_data / "calibration/opencv_charuco").glob("img_*.jpg"))
    with pytest.raises(CalibrationError, match="lacks"):
        calibrate_intrinsics(_files_source(files), BoardSpec("charuco", 5, 6, 0.04, 0.02))
    with pytest.raises(CalibrationError, match="do not form a 7x5 board"):
        calibrate_intrinsics(_files_source(files), BoardSpec("charuco", 7, 5, 0.04, 0.02))
    with pytest.raises(CalibrationError, match="--dict DICT_6X6_250"):
        calibrate_intrinsics(
            _files_source(files), BoardSpec("charuco", 5, 7, 0.04, 0.02, "DICT_4X4_50")
        )


def test_calibration_of_another_resolution(tmp_path, chess_dir, rig_dict, capsys):
    cal = chess_dir / "left_intrinsics.yml"
    with pytest.raises(CalibrationError, match=r"left_intrinsics.yml: calibrated at 640x480"):
        load_intrinsics(cal, expected_size=(1280, 720))
    rig_dict["cameras"][0].update(width=1280, height=720)
    rig_path = tmp_path / "rig.json"
    rig_path.write_text(json.dumps(rig_dict))
    assert main(["calibrate", "apply", str(cal), "--rig", str(rig_path), "--camera", "cam0"]) == 2
    _one_line_error(capsys, "left_intrinsics.yml", "640x480", "1280x720")
    assert load_rig(rig_path).camera("cam0").fx == 600.0  # untouched


def test_unreadable_calibration_files(tmp_path):
    bad = tmp_path / "bad.yml"
    bad.write_text("%YAML:1.0\ncamera_matrix: [1, 2\n")
    with pytest.raises(CalibrationError, match=r"bad\.yml"):
        load_intrinsics(bad)
    partial = tmp_path / "partial.json"
    partial.write_text(
        json.dumps(
            {
                "image_width": 640,
                "image_height": 480,
                "camera_matrix": [[500, 0, 320], [0, 500, 240], [0, 0, 1]],
            }
        )
    )
    with pytest.raises(CalibrationError, match=r"partial\.json: distortion_coefficients: missing"):
        load_intrinsics(partial)
    with pytest.raises(CalibrationError, match="no such file"):
        load_intrinsics(tmp_path / "missing.yml")


# ---------------------------------------------------------------- frame selection

W, H = 640, 480
K_TRUE = np.array([[620.0, 0, 318.0], [0, 620.0, 244.0], [0, 0, 1]])
DIST_TRUE = np.array([-0.28, 0.09, 0.0008, -0.0006, 0.0])
TEX_PX = 24  # texture pixels per square


class ChessboardCamera:
    """Renders CHESS through K_TRUE and DIST_TRUE: every pixel's undistorted ray is cut
    with the board plane and looked up in a texture, then blurred and noised."""

    def __init__(self) -> None:
        sx, sy = CHESS.squares
        cells = (np.add.outer(np.arange(sy), np.arange(sx)) % 2 == 1).astype(np.uint8) * 255
        self.texture = np.full(((sy + 2) * TEX_PX, (sx + 2) * TEX_PX), 255, np.uint8)
        self.texture[TEX_PX:-TEX_PX, TEX_PX:-TEX_PX] = np.kron(cells, np.ones((TEX_PX, TEX_PX)))
        j, i = np.meshgrid(np.arange(W, dtype=float), np.arange(H, dtype=float))
        pix = np.stack([j.ravel(), i.ravel()], 1).reshape(-1, 1, 2)
        crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-12)
        self.rays = cv2.undistortPoints(pix, K_TRUE, DIST_TRUE, criteria=crit).reshape(H, W, 2)
        self.points = CHESS.chessboard_points()

    def render(self, rvec: np.ndarray, tvec: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        R = cv2.Rodrigues(rvec)[0]
        Hinv = np.linalg.inv(np.column_stack([R[:, 0], R[:, 1], tvec]))
        x, y = self.rays[..., 0], self.rays[..., 1]
        p = [Hinv[k, 0] * x + Hinv[k, 1] * y + Hinv[k, 2] for k in range(3)]
        # board frame origin = first inner corner = 2 squares into the texture
        u = (p[0] / p[2] / CHESS.square_m + 2) * TEX_PX - 0.5
        v = (p[1] / p[2] / CHESS.square_m + 2) * TEX_PX - 0.5
        img = cv2.remap(
            self.texture,
            u.astype(np.float32),
            v.astype(np.float32),
            cv2.INTER_LINEAR,
            borderValue=110,
        )
        img = cv2.GaussianBlur(img, (0, 0), 0.7).astype(np.float32) * 0.8 + 20
        return np.clip(img + rng.normal(0, 2.0, img.shape), 0, 255).astype(np.uint8)

    def pose(self, rng, tilt_max_deg: float, spread: float, z=(0.35, 0.6)):
        """A board pose fully in view: random tilt axis, image position and distance."""
        centre = self.points.mean(axis=0)
        while True:
            axis = rng.normal(size=2)
            axis /= np.linalg.norm(axis)
            tilt = np.radians(rng.uniform(0, tilt_max_deg))
            R = (
                cv2.Rodrigues(np.array([axis[0], axis[1], 0]) * tilt)[0]
                @ cv2.Rodrigues(np.array([0.0, 0.0, rng.uniform(-0.3, 0.3)]))[0]
            )
            c = np.linalg.inv(K_TRUE) @ [
                W / 2 + rng.uniform(-1, 1) * spread * W / 2,
                H / 2 + rng.uniform(-1, 1) * spread * H / 2,
                1,
            ]
            t = c * rng.uniform(*z) - R @ centre
            rvec = cv2.Rodrigues(R)[0].ravel()
            px = cv2.projectPoints(self.points, rvec, t, K_TRUE, DIST_TRUE)[0].reshape(-1, 2)
            if px.min() > 15 and px[:, 0].max() < W - 15 and px[:, 1].max() < H - 15:
                return rvec, t


@pytest.fixture(scope="module")
def camera() -> ChessboardCamera:
    return ChessboardCamera()


@pytest.fixture(scope="module")
def moving_board(camera) -> list[tuple[str, np.ndarray]]:
    """90 frames of a board waved about: the raw material of a calibration video."""
    rng = np.random.default_rng(7)
    return [(f"f{k:03d}", camera.render(*camera.pose(rng, 45, 0.75), rng)) for k in range(90)]


def test_selection_recovers_known_intrinsics(moving_board):
    result = calibrate_intrinsics(lambda wanted: iter(moving_board), CHESS, max_views=15)
    assert result.frames_with_board == 90
    assert len(result.views) == 15
    K = result.intrinsics.K
    assert abs(K[0, 0] / K_TRUE[0, 0] - 1) < 0.005
    assert abs(K[0, 2] - K_TRUE[0, 2]) < 2 and abs(K[1, 2] - K_TRUE[1, 2]) < 2
    assert not result.poorly_constrained, result.warnings
    assert result.coverage > 0.8 and result.tilt_range_deg[1] > 25


def test_selection_beats_the_first_frames(moving_board):
    """D-optimal choice constrains the camera better than the first N frames do."""
    det = BoardDetector(CHESS)
    views = [det.detect(img, name) for name, img in moving_board]
    chosen = select_views(views, (W, H), max_views=10)
    assert len(chosen) == 10 and chosen == sorted(set(chosen))
    picked = calibrate_intrinsics(lambda w: iter([moving_board[i] for i in chosen]), CHESS)
    first = calibrate_intrinsics(lambda w: iter(moving_board[:10]), CHESS)
    assert picked.std["fy"] < first.std["fy"]


def test_poorly_constrained_set_warns(camera):
    rng = np.random.default_rng(3)
    frames = []
    for k in range(12):  # frontal, one position: focal length and distance trade off
        rvec = rng.normal(0, 0.01, 3)
        t = np.array([0, 0, 0.45]) - cv2.Rodrigues(rvec)[0] @ camera.points.mean(axis=0)
        frames.append((f"g{k:02d}", camera.render(rvec, t + rng.normal(0, 0.002, 3), rng)))
    result = calibrate_intrinsics(lambda wanted: iter(frames), CHESS)
    assert result.poorly_constrained
    assert any("frontal" in w for w in result.warnings)
    assert any("cover only" in w for w in result.warnings)
    summary = "\n".join(result.summary_lines())
    assert "warning: " in summary


def test_video_through_the_cli(tmp_path, moving_board, capsys):
    video = tmp_path / "board.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10, (W, H), False)
    assert writer.isOpened()
    for _, img in moving_board[:60]:
        writer.write(img)
    writer.release()
    out = tmp_path / "cam.json"
    rc = main(
        [
            "calibrate",
            "intrinsics",
            str(video),
            *CHESS_ARGS,
            "--max-frames",
            "12",
            "--out",
            str(out),
        ]
    )
    assert rc == 0, capsys.readouterr().err
    got = load_intrinsics(out, expected_size=(W, H))
    assert isinstance(got, CameraIntrinsics)
    assert abs(got.fx / K_TRUE[0, 0] - 1) < 0.005
    text = capsys.readouterr().out
    assert "60 examined" in text and "12 views used" in text


def test_live_capture_from_a_camera_device(tmp_path, moving_board, capsys):
    """--camera reads a live source (here a video path, as a webcam device would be read)."""
    video = tmp_path / "live.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter_fourcc(*"MJPG"), 10, (W, H), False)
    for _, img in moving_board[:60]:
        writer.write(img)
    writer.release()
    out = tmp_path / "cam.yml"
    args = ["calibrate", "intrinsics", "--camera", str(video), *CHESS_ARGS]
    rc = main([*args, "--capture-fps", "1000", "--max-frames", "12", "--out", str(out)])
    assert rc == 0, capsys.readouterr().err
    got = load_intrinsics(out, expected_size=(W, H))
    assert abs(got.fx / K_TRUE[0, 0] - 1) < 0.005
    assert (
        main(["calibrate", "intrinsics", "--camera", str(tmp_path / "none.avi"), *CHESS_ARGS]) == 2
    )
    assert "cannot be opened" in capsys.readouterr().err


def test_stereo_folder_calibrates_the_left_camera(shared_data, tmp_path, capsys):
    folder = shared_data / "calibration" / "opencv_stereo_chessboard"
    out = tmp_path / "cam.yml"
    args = ["calibrate", "intrinsics", str(folder), "--board", "chessboard", "--cols", "9"]
    assert main([*args, "--rows", "6", "--square-mm", "25", "--out", str(out)]) == 0
    assert "calibrating the left camera" in capsys.readouterr().err
    got = load_intrinsics(out)
    ref = cv2.FileStorage(str(folder / "left_intrinsics.yml"), cv2.FILE_STORAGE_READ)
    K_ref = ref.getNode("camera_matrix").mat()
    assert abs(got.K[0, 0] / K_ref[0, 0] - 1) < 0.005
    assert abs(got.K[0, 2] - K_ref[0, 2]) < 2 and abs(got.K[1, 2] - K_ref[1, 2]) < 2
