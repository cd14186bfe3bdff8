"""Probe and temporal calibration from a recorded water-bath session, as `spinemotion calibrate` runs them.

The recording is written with the recorder's own MCAP sink: robot states (flange poses) and B-mode
frames that show a flat bottom rendered from a known probe calibration, frames stamped late by a
known latency. The commands must recover both from the file alone."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from spinemotion.bus import RawSample
from spinemotion.cli import build_app
from spinemotion.control.protocol import pose_msg
from spinemotion.fusion.calibration import load_transform, save_calibration
from spinemotion.fusion.calibration_recording import bottom_line_px
from spinemotion.geometry import from_rotvec, inv, make_T
from spinemotion.msgs import RobotState, UsFrame
from spinemotion.recording import McapSink

SPACING, SIZE = 0.2e-3, 256
R_R_U0 = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])  # image depth y_U points down, -z_R
T_F_U_TRUE = make_T(from_rotvec([0.01, -0.015, 0.02])[:3, :3], [0.002, -0.001, 0.21])


def bath_image(T_R_U: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """A frame of the bath: speckle, and the bottom (plane z = 0 in R) as a bright line per column."""
    o, ex, ey = T_R_U[:3, 3], T_R_U[:3, 0], T_R_U[:3, 1]
    x = np.arange(SIZE) * SPACING
    row = -(o[2] + x * ex[2]) / ey[2] / SPACING
    rows = np.arange(SIZE)[:, None]
    image = 200.0 * np.exp(-0.5 * ((rows - row[None, :]) / 1.2) ** 2) + rng.uniform(0, 40, (SIZE, SIZE))
    return np.clip(image, 0, 255).astype(np.uint8)


Stamped = list[tuple[float, np.ndarray]]


def write_session(path: Path, poses_R_U: Stamped, frames: Stamped,
                  rng: np.random.Generator) -> None:
    """Robot states at the flange poses of `poses_R_U` (time, T_R_U) and frames (stamp, T_R_U shown)."""
    sink = McapSink(path)
    samples = []
    for t, T_R_U in poses_R_U:
        msg = RobotState(stamp_ns=int(t * 1e9), T_R_F=pose_msg(T_R_U @ inv(T_F_U_TRUE)))
        samples.append((int(t * 1e9), "robot/state", "spinemotion.msgs.RobotState", msg))
    for i, (t, T_R_U) in enumerate(frames):
        msg = UsFrame(stamp_ns=int(t * 1e9), frame_counter=i, width=SIZE, height=SIZE, spacing_x=SPACING,
                      spacing_y=SPACING, data=bath_image(T_R_U, rng).tobytes())
        samples.append((int(t * 1e9), "us/frame", "spinemotion.msgs.UsFrame", msg))
    for stamp, stream, schema, msg in sorted(samples, key=lambda s: s[0]):
        sink.write(RawSample(f"spinemotion/bath/{stream}", msg.SerializeToString(), schema, stamp))
    sink.close()


def probe_pose(height_m: float, rotvec=(0.0, 0.0, 0.0)) -> np.ndarray:
    """T_R_U: the image origin `height_m` above the bottom, tilted about the probe tip."""
    T = make_T(R_R_U0, [0.5, 0.0, height_m])
    tip = make_T(t=[0.5, 0.0, height_m])
    return tip @ from_rotvec(rotvec) @ inv(tip) @ T


def test_bottom_line_is_found_to_sub_pixel_accuracy() -> None:
    rng = np.random.default_rng(0)
    T = probe_pose(0.03, (0.0, 0.1, 0.0))
    px = bottom_line_px(bath_image(T, rng))
    o, ex, ey = T[:3, 3], T[:3, 0], T[:3, 1]
    true_row = -(o[2] + px[:, 0] * SPACING * ex[2]) / ey[2] / SPACING
    error = np.abs(px[:, 1] - true_row)
    assert len(px) > 200 and np.sqrt(np.mean(error**2)) < 0.1 and error.max() < 0.3
    assert len(bottom_line_px(np.zeros((64, 64), np.uint8))) == 0


def run_cli(*args: str) -> dict:
    result = CliRunner().invoke(build_app(), list(args))
    assert result.exit_code == 0, result.output
    return json.loads(result.stdout[result.stdout.index("{"):])


@pytest.fixture
def rig_yaml(tmp_path: Path) -> Path:
    """A rig config whose probe calibration starts from a guess 3 mm / 3 deg off the truth."""
    guess = T_F_U_TRUE @ make_T(from_rotvec([0.03, 0.04, -0.03])[:3, :3], [0.003, -0.002, 0.001])
    path = save_calibration(tmp_path / "guess.json", "test guess", {}, guess)
    (tmp_path / "rig.yaml").write_text(f"rig: bath\ncalibration:\n  T_F_U: {path}\n")
    return tmp_path / "rig.yaml"


def test_probe_calibration_from_a_recording_recovers_T_F_U(tmp_path: Path, rig_yaml: Path) -> None:
    rng = np.random.default_rng(1)
    poses, frames = [], []
    for k in range(24):
        T = probe_pose(0.025 + 0.01 * rng.random(), rng.normal(size=3) * np.radians([6.0, 8.0, 3.0]))
        poses += [(k + dt, T) for dt in np.arange(0.0, 0.95, 0.1)]
        frames.append((k + 0.5, T))
    write_session(tmp_path / "bath.mcap", poses, frames, rng)
    report = run_cli("calibrate", "probe", str(tmp_path / "bath.mcap"), "--out", str(tmp_path / "T_F_U.json"),
                     "--config", str(rig_yaml))
    T = load_transform(tmp_path / "T_F_U.json")
    # Only points on the image plane are constrained: compare where image points land in F.
    corners_U = np.array([[0, 0, 0, 1], [SIZE * SPACING, 0, 0, 1], [0, SIZE * SPACING, 0, 1],
                          [SIZE * SPACING, SIZE * SPACING, 0, 1]]).T
    error_mm = np.linalg.norm((T @ corners_U - T_F_U_TRUE @ corners_U)[:3], axis=0).max() * 1e3
    assert error_mm < 0.5, (error_mm, report)
    assert report["rms_mm"] < 0.1 and report["frames"] == 24


def test_temporal_calibration_from_a_recording_finds_the_latency(tmp_path: Path, rig_yaml: Path) -> None:
    rng = np.random.default_rng(2)
    latency = 0.04
    height = lambda t: 0.03 + 0.006 * np.sin(2 * np.pi * 0.4 * t)  # noqa: E731
    poses = [(t, probe_pose(height(t))) for t in np.arange(0.0, 8.0, 0.005)]
    frames = [(t, probe_pose(height(t - latency))) for t in np.arange(0.1, 8.0, 1 / 30)]
    write_session(tmp_path / "updown.mcap", poses, frames, rng)
    result = run_cli("calibrate", "temporal", str(tmp_path / "updown.mcap"), "--out",
                     str(tmp_path / "latency.json"), "--config", str(rig_yaml))
    assert result["latency_s"] == pytest.approx(latency, abs=3e-3) and result["correlation"] > 0.99
    assert json.loads((tmp_path / "latency.json").read_text())["latency_s"] == result["latency_s"]
