"""The paper's metrics (navapp/evaluation/metrics.py) on inputs whose answer is known."""

from __future__ import annotations

import numpy as np
import pytest

from navapp.evaluation import metrics
from navapp.geometry import so3_exp


def test_eq6_is_the_mean_norm_of_the_corner_residuals():
    corners = np.array([[10.0, 10.0], [50.0, 10.0], [50.0, 50.0], [10.0, 50.0]])
    shifted = corners + [0.3, 0.4]  # every residual 0.5 px
    assert metrics.corner_residual_px(shifted, corners) == pytest.approx(0.5)
    # residuals 0, 1, 2, 3 px: mean 1.5 (an RMS would be 1.87)
    uneven = corners + np.array([[0, 0], [1, 0], [0, 2], [3, 0]])
    assert metrics.corner_residual_px(uneven, corners) == pytest.approx(1.5)


def test_rotation_magnitude_keeps_its_digits_near_180_degrees():
    for deg in (0.0, 37.5, 179.99):
        R = so3_exp(np.radians(deg) * np.array([0.6, 0.0, 0.8]))
        assert metrics.rotation_magnitude_deg(R) == pytest.approx(deg, abs=1e-9)
    # a tag seen face-on is turned by ~180 deg: two poses 0.01 deg apart stay 0.01 apart
    a = metrics.rotation_magnitude_deg(so3_exp(np.radians(179.95) * np.array([1.0, 0, 0])))
    b = metrics.rotation_magnitude_deg(so3_exp(np.radians(179.96) * np.array([1.0, 0, 0])))
    assert b - a == pytest.approx(0.01, abs=1e-8)


def test_precision_of_known_samples():
    p = metrics.precision([1.0, 2.0, 3.0, 4.0], true_value=2.0)
    assert p["n"] == 4 and p["mean"] == pytest.approx(2.5)
    assert p["sd"] == pytest.approx(np.sqrt(5.0 / 3.0))  # n - 1
    assert p["abs_error"] == pytest.approx(0.5)
    no_truth = metrics.precision([1.0, 3.0])
    assert no_truth["abs_error"] is None and no_truth["true"] is None
    assert metrics.precision([5.0])["sd"] is None


def test_the_papers_bins_and_their_edges():
    bins = metrics.error_bins([3.9, 4.0, 5.99, 6.0, 6.1, 1.0], (4.0, 6.0))
    assert [b["bin"] for b in bins] == ["< 4 mm", "4-6 mm", "> 6 mm"]
    assert [b["count"] for b in bins] == [2, 2, 2]  # 4.0 in the middle bin, 6.0 above
    assert [b["share"] for b in bins] == pytest.approx([1 / 3] * 3)
    assert [b["count"] for b in metrics.error_bins([], (4.0, 6.0))] == [0, 0, 0]


def test_timing_share_under_the_limit():
    t = metrics.timing([0.3, 0.5, 0.9, 0.7], limit_s=0.8)
    assert t["share_under_limit"] == pytest.approx(0.75)
    assert (t["min"], t["max"]) == (0.3, 0.9)
    assert t["mean"] == pytest.approx(0.6)
    assert t["sd"] == pytest.approx(np.std([0.3, 0.5, 0.9, 0.7], ddof=1))


def test_distance_bins_and_grouping():
    edges = metrics.distance_bin_edges(300.0, 750.0, 50.0)
    np.testing.assert_allclose(edges, np.arange(300.0, 751.0, 50.0))
    groups = metrics.bin_by([1.0, 2.0, 3.0, 4.0], [310.0, 349.9, 350.0, 900.0], edges)
    assert groups[0] == [1.0, 2.0] and groups[1] == [3.0]
    assert sum(len(g) for g in groups) == 3  # 900 mm is outside the edges


def test_trend_is_the_slope_per_metre():
    d = np.linspace(300.0, 750.0, 10)
    assert metrics.trend_per_m(d, 0.05 + 0.02 * d / 1000.0) == pytest.approx(0.02)
    assert metrics.trend_per_m([400.0, 400.0, 400.0], [1.0, 2.0, 3.0]) is None


def test_still_periods_found_in_a_synthetic_series():
    rng = np.random.default_rng(0)
    still_a = np.zeros((30, 3)) + rng.normal(scale=0.05e-3, size=(30, 3))
    move = np.linspace(0.0, 0.02, 10)[:, None] * [1.0, 0.0, 0.0]
    still_b = np.array([0.02, 0.0, 0.0]) + rng.normal(scale=0.05e-3, size=(25, 3))
    gap = np.full((1, 3), np.nan)
    short = np.array([0.03, 0.0, 0.0]) + np.zeros((10, 3))  # too short to count
    p = np.concatenate([still_a, move, still_b, gap, short])
    R = np.tile(np.eye(3), (len(p), 1, 1))
    found = metrics.find_still_periods(p, R, radius_mm=0.5, angle_deg=0.5, min_frames=20)
    # the move starts and ends on the still positions, so its first and last frames join
    assert [(s.start, s.stop) for s in found] == [(0, 31), (39, 65)]


def test_a_slow_drift_or_a_turn_ends_a_still_period():
    n = 60
    drift = np.linspace(0.0, 1.2e-3, n)[:, None] * [0.0, 1.0, 0.0]  # 1.2 mm over 60 frames
    R = np.tile(np.eye(3), (n, 1, 1))
    found = metrics.find_still_periods(drift, R, radius_mm=0.5, angle_deg=0.5, min_frames=20)
    assert [s.frames for s in found] == [25, 25]  # never one period of the whole drift
    turn = np.array([so3_exp([0.0, 0.0, np.radians(0.021 * i)]) for i in range(n)])
    found = metrics.find_still_periods(
        np.zeros((n, 3)), turn, radius_mm=0.5, angle_deg=0.5, min_frames=20
    )
    assert [s.frames for s in found] == [24, 24]
