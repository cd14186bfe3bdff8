"""Calibration chain, hand-eye, probe (point and plane) and temporal calibration on synthetic rigs."""

from __future__ import annotations

import numpy as np
import pytest

from spinemotion.config import CalibrationConfig
from spinemotion.errors import ConfigError
from spinemotion.fusion.calibration import (
    CalibrationChain,
    hand_eye,
    load_transform,
    probe_calibration_plane,
    probe_calibration_point,
    save_calibration,
    temporal_calibration,
)
from spinemotion.geometry import distance, from_rotvec, inv, transform_points

RNG = np.random.default_rng(7)
T_O_R_TRUE = from_rotvec([0.2, -0.4, 1.1], [1.2, 0.4, 0.9])
T_F_M_TRUE = from_rotvec([0.1, 0.3, -0.2], [0.03, -0.02, 0.08])
T_F_U_TRUE = from_rotvec([np.pi / 2 + 0.02, 0.01, -0.015], [-0.019, 0.002, 0.16])


def flange_poses(count: int, tilt: float = 0.4, z: tuple[float, float] = (0.3, 0.6)) -> list[np.ndarray]:
    lo, hi = np.array([0.4, -0.2, z[0]]), np.array([0.7, 0.2, z[1]])
    down = np.array([np.pi, 0.0, 0.0])                       # tool pointing down, tilted at random
    return [from_rotvec(RNG.uniform(-tilt, tilt, 3) + down, RNG.uniform(lo, hi)) for _ in range(count)]


def jitter(T: np.ndarray, trans: float, rot: float) -> np.ndarray:
    return T @ from_rotvec(RNG.normal(0, rot, 3), RNG.normal(0, trans, 3))


@pytest.mark.parametrize("method", ["robot_world", "hand_eye"])
def test_hand_eye_recovers_the_tracker_and_marker(method: str) -> None:
    T_R_F = flange_poses(25)
    T_O_M = [jitter(T_O_R_TRUE @ T @ T_F_M_TRUE, 0.1e-3, 0.0005) for T in T_R_F]
    T_O_R, T_F_M, report = hand_eye(T_R_F, T_O_M, method)
    t_err, r_err = distance(T_O_R, T_O_R_TRUE)
    assert t_err < 1.5e-3 and r_err < np.radians(0.2), (t_err, r_err)
    assert distance(T_F_M, T_F_M_TRUE)[0] < 1e-3
    assert report["translation_rms_mm"] < 1.0 and report["pairs"] == 25
    with pytest.raises(ConfigError, match="at least 3 paired poses"):
        hand_eye(T_R_F[:2], T_O_M[:2])


def test_point_phantom_probe_calibration() -> None:
    point_R = np.array([0.55, 0.02, 0.05])
    T_R_F, points_U = [], []
    for T in flange_poses(40, tilt=0.3):
        # put the flange so that the bead lies in the image plane somewhere in the image
        x_U = np.array([RNG.uniform(0.005, 0.033), RNG.uniform(0.02, 0.06), 0.0])
        T_R_U = T @ T_F_U_TRUE
        T = T @ from_rotvec([0, 0, 0], inv(T_R_U)[:3, :3].T @ np.zeros(3))
        T_R_U = T @ T_F_U_TRUE
        shift = point_R - transform_points(T_R_U, x_U[None])[0]
        T = from_rotvec([0, 0, 0], shift) @ T
        T_R_F.append(T)
        points_U.append(x_U + np.append(RNG.normal(0, 0.1e-3, 2), 0.0))
    guess = T_F_U_TRUE @ from_rotvec([0.03, -0.02, 0.04], [0.003, -0.002, 0.004])
    T_F_U, p, report = probe_calibration_point(T_R_F, np.array(points_U), guess)
    assert distance(T_F_U, T_F_U_TRUE)[0] < 1e-3 and np.linalg.norm(p - point_R) < 1e-3
    assert report["rms_mm"] < 0.3


def test_plane_phantom_probe_calibration() -> None:
    n, d = np.array([0.0, 0.0, 1.0]), 0.02  # the tank floor at z = 2 cm in R
    T_R_F, lines = [], []
    for T in flange_poses(80, tilt=0.35, z=(0.21, 0.24)):
        T_R_U = T @ T_F_U_TRUE
        xs = np.linspace(0.002, 0.036, 40)
        # depth of the floor along each scan line: solve n . (o + x e_x + y e_y) = d for y
        o, ex, ey = T_R_U[:3, 3], T_R_U[:3, 0], T_R_U[:3, 1]
        ys = (d - n @ o - xs * (n @ ex)) / (n @ ey)
        ok = (ys > 0.005) & (ys < 0.08)
        if ok.sum() < 10:
            continue
        T_R_F.append(T)
        lines.append(np.column_stack([xs[ok], ys[ok] + RNG.normal(0, 0.1e-3, ok.sum()), np.zeros(ok.sum())]))
    guess = T_F_U_TRUE @ from_rotvec([0.02, -0.02, 0.03], [0.002, -0.002, 0.003])
    T_F_U, plane, report = probe_calibration_plane(T_R_F, lines, guess)
    t_err, r_err = distance(T_F_U, T_F_U_TRUE)
    assert t_err < 1.5e-3 and r_err < np.radians(0.5), (t_err, np.degrees(r_err))
    assert abs(abs(plane[3]) - d) < 1e-3 and report["rms_mm"] < 0.3


def test_temporal_calibration_finds_the_latency() -> None:
    t_robot = np.arange(0.0, 10.0, 0.001)
    height = 0.01 * np.sin(2 * np.pi * 0.4 * t_robot) + 0.003 * np.sin(2 * np.pi * 1.3 * t_robot)
    latency = 0.037
    t_frames = np.arange(0.0, 10.0, 1 / 30)
    depth = np.interp(t_frames - latency, t_robot, height) + RNG.normal(0, 1e-4, len(t_frames))
    result = temporal_calibration(t_robot, height, t_frames, depth, max_lag_s=0.1)
    assert result["latency_s"] == pytest.approx(latency, abs=2e-3)


def test_chain_from_config_files(tmp_path) -> None:
    files = {}
    for name, T in (
        ("T_C_O", from_rotvec([0, 0, 0.3], [0.1, 0, 0])),
        ("T_O_R", T_O_R_TRUE),
        ("T_F_U", T_F_U_TRUE),
    ):
        files[name] = save_calibration(tmp_path / f"{name}.json", name, {"rms_mm": 0.1}, T)
    chain = CalibrationChain.from_config(CalibrationConfig(**files, frame_latency_s=0.012))
    T_R_F = flange_poses(1)[0]
    np.testing.assert_allclose(
        chain.T_C_U(T_R_F), load_transform(files["T_C_O"]) @ T_O_R_TRUE @ T_R_F @ T_F_U_TRUE
    )
    assert chain.frame_latency_s == 0.012
    (tmp_path / "bad.json").write_text('{"T": [[1, 0], [0, 1]]}')
    with pytest.raises(ConfigError, match=r"bad\.json"):
        load_transform(tmp_path / "bad.json")
    with pytest.raises(ConfigError, match="no file for T_F_U"):
        CalibrationChain.from_config(CalibrationConfig(T_C_O=files["T_C_O"], T_O_R=files["T_O_R"]))
