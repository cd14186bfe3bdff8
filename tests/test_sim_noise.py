"""Noise levels: the presets are DESIGN.md's table; draws have the table's sizes in random directions."""

from __future__ import annotations

import math

import numpy as np
import pytest

from spinemotion.errors import ConfigError
from spinemotion.geometry import distance
from spinemotion.mock_hw.noise import NOISE_LEVELS, draw, inject_outlier_points, jitter_pose, noise_level

MM, DEG = 1e-3, math.pi / 180


def test_presets_are_the_design_table():
    none, realistic, harsh = (NOISE_LEVELS[k] for k in ("none", "realistic", "harsh"))
    assert (none.probe_calibration_m, none.hand_eye_m, none.tracker_noise_rms_m, none.frame_latency_s) == (
        0,
        0,
        0,
        0,
    )
    assert none.spurious_echo_frame_fraction == 0 and none.outlier_point_fraction == 0
    assert (none.coarse_offset_m, none.coarse_offset_rad) == pytest.approx((2 * MM, 2 * DEG))
    assert (realistic.probe_calibration_m, realistic.probe_calibration_rad) == pytest.approx(
        (1 * MM, 1 * DEG)
    )
    assert (realistic.hand_eye_m, realistic.hand_eye_rad) == pytest.approx((0.5 * MM, 0.3 * DEG))
    assert realistic.tracker_noise_rms_m == pytest.approx(0.15 * MM) == realistic.robot_noise_rms_m
    assert realistic.frame_latency_s == pytest.approx(5e-3) and realistic.spurious_echo_frame_fraction == 0.03
    assert (realistic.coarse_offset_m, realistic.coarse_offset_rad) == pytest.approx((5 * MM, 5 * DEG))
    assert (harsh.probe_calibration_m, harsh.probe_calibration_rad) == pytest.approx((2 * MM, 2 * DEG))
    assert (harsh.hand_eye_m, harsh.hand_eye_rad) == pytest.approx((1 * MM, 0.6 * DEG))
    assert harsh.tracker_noise_rms_m == pytest.approx(0.3 * MM) and harsh.frame_latency_s == pytest.approx(
        0.02
    )
    assert harsh.outlier_point_fraction == 0.10
    assert (harsh.coarse_offset_m, harsh.coarse_offset_rad) == pytest.approx((10 * MM, 10 * DEG))
    with pytest.raises(ConfigError, match="unknown noise level"):
        noise_level("extreme")


@pytest.mark.parametrize("name", ["none", "realistic", "harsh"])
def test_draws_have_the_table_sizes_in_random_directions(name):
    level = NOISE_LEVELS[name]
    a, b = draw(name, np.random.default_rng(1)), draw(name, np.random.default_rng(2))
    for attr, (size_m, size_rad) in (
        ("T_F_U_error", (level.probe_calibration_m, level.probe_calibration_rad)),
        ("T_O_R_error", (level.hand_eye_m, level.hand_eye_rad)),
        ("T_coarse_offset", (level.coarse_offset_m, level.coarse_offset_rad)),
    ):
        t, r = distance(np.eye(4), getattr(a, attr))
        assert (t, r) == pytest.approx((size_m, size_rad), abs=1e-12)
        if size_m > 0:
            assert not np.allclose(getattr(a, attr), getattr(b, attr))
    assert abs(a.latency_s) == pytest.approx(level.frame_latency_s)
    assert a.tracker_sigma_m * math.sqrt(3) == pytest.approx(level.tracker_noise_rms_m)
    again = draw(name, np.random.default_rng(1))
    assert np.array_equal(again.T_F_U_error, a.T_F_U_error)


def test_pose_jitter_has_the_stated_rms():
    rng = np.random.default_rng(0)
    sigma = draw("realistic", rng).tracker_sigma_m
    offsets = np.array([jitter_pose(np.eye(4), sigma, rng)[:3, 3] for _ in range(4000)])
    assert np.sqrt(np.mean(np.sum(offsets**2, axis=1))) == pytest.approx(0.15 * MM, rel=0.05)


def test_outlier_points():
    points = np.zeros((1000, 3))
    moved, mask = inject_outlier_points(points, 0.1, 0.01, np.random.default_rng(0))
    assert mask.sum() == 100
    assert np.all(np.linalg.norm(moved[mask], axis=1) >= 0.003) and np.all(moved[~mask] == 0)
