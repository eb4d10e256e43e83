"""The simulator's rolling shutter: each image row shows the tag where it was when that
row was exposed, so a vertical edge of a tag moving sideways is slanted by its image
velocity times the row time, in the pixels and in the truth alike."""

from __future__ import annotations

import numpy as np

from navapp.config import CameraModel
from navapp.geometry import make_T
from navapp.sim import SimScene
from navapp.sim.presets import get_params
from navapp.sim.render import CameraRenderer, FrameScene, RollingShutter, TagInstance, tag_texture

FX = 1000.0
W, H = 640, 480
DEPTH_M = 0.5
SPEED_M_S = 0.4  # sideways, along the camera's x
ROW_TIME_S = 40e-6  # 19 ms readout
SIZE_M = 0.06
T0_S = 1.0


def _T_cam_tag(t_s: float) -> np.ndarray:
    """Facing the camera (tag z towards it, tag y up = image up), moving along +x."""
    R = np.diag([1.0, -1.0, -1.0])
    return make_T(R, [-0.01 + SPEED_M_S * (t_s - T0_S), 0.0, DEPTH_M])


def _render(rolling: bool):
    cam = CameraModel(
        "cam0",
        W,
        H,
        np.array([[FX, 0, (W - 1) / 2], [0, FX, (H - 1) / 2], [0, 0, 1]]),
        np.zeros(5),
        np.eye(4),
    )
    r = CameraRenderer(cam, 0, get_params("paper"), 3, np.array([0.0, 0.0, 0.6]))
    rs = RollingShutter(T0_S, ROW_TIME_S, _T_cam_tag) if rolling else None
    t_mid = T0_S + ROW_TIME_S * H / 2
    tag = TagInstance(0, "coil", SIZE_M, tag_texture(0), _T_cam_tag(t_mid), 200.0, rolling=rs)
    fs = FrameScene(0, [], np.zeros((0, 3), np.float32), [tag], np.array([0.0, 0.0, 0.6]))
    lay = r.layout(fs, [])
    img = r.compose(lay, fs, seed=1)
    return img[..., 1].astype(float), lay.truth.tags[0].corners_px


def _left_edge(img: np.ndarray, rows: range, u_guess: float) -> np.ndarray:
    """Per row, where the printed white margin turns into the black square (sub-pixel)."""
    out = []
    for v in rows:
        u0 = int(u_guess) - 12
        prof = img[v, u0 : u0 + 24]
        hi, lo = np.median(prof[:6]), np.median(prof[-6:])
        mid = 0.5 * (hi + lo)
        k = int(np.nonzero(prof < mid)[0][0])
        out.append(u0 + k - 1 + (prof[k - 1] - mid) / (prof[k - 1] - prof[k]))
    return np.array(out)


def test_a_moving_tag_is_slanted_by_velocity_times_row_time():
    img, corners = _render(rolling=True)
    # Tag corners: top-left, top-right, bottom-right, bottom-left (OpenCV order).
    v_top, v_bottom = corners[0, 1], corners[3, 1]
    u_px_per_row = FX * SPEED_M_S / DEPTH_M * ROW_TIME_S  # 0.032 px per row
    # The truth: the bottom-left corner is later, so further along +u.
    slant_truth = corners[3, 0] - corners[0, 0]
    expected = u_px_per_row * (v_bottom - v_top)
    assert abs(slant_truth - expected) < 0.05
    assert expected > 3.0  # a slant worth measuring
    # The pixels: the black square's left edge, row by row, on the line the truth says.
    rows = range(int(v_top) + 6, int(v_bottom) - 5)
    edge = _left_edge(img, rows, corners[0, 0])
    line = corners[0, 0] + (np.array(rows) - v_top) * (corners[3, 0] - corners[0, 0]) / (
        v_bottom - v_top
    )
    assert np.max(np.abs(edge - line)) < 0.5
    slope = np.polyfit(np.array(rows, float), edge, 1)[0]
    assert abs(slope - u_px_per_row) * (v_bottom - v_top) < 1.0


def test_a_global_shutter_tag_has_upright_edges():
    img, corners = _render(rolling=False)
    assert abs(corners[3, 0] - corners[0, 0]) < 1e-6
    rows = range(int(corners[0, 1]) + 6, int(corners[3, 1]) - 5)
    edge = _left_edge(img, rows, corners[0, 0])
    assert np.ptp(edge) < 0.5


def test_a_moving_coil_mount_does_not_hide_its_own_tag():
    # unsync, seed 1, frames 126-130: the coil moves at 60-110 mm/s; its meshes posed at
    # the middle row's time hid its tag (0.5 mm above its mount plate) from cam0 and cam1,
    # which the synchronized twin saw whole. Posed at the tag's own row, they do not.
    for preset in ("unsync", "unsync-sync"):
        with SimScene(preset, 1, image_scale=0.5) as sc:
            coil_tag = sc.rig.bodies["coil"].tags[0].id
            for f in (126, 128, 130):
                for cam in sc.truth(f).values():
                    assert cam.tags[coil_tag].visible_fraction > 0.95, (preset, f, cam.camera)
