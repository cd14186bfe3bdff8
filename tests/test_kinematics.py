"""LBR iiwa 14 R820 model: the URDF against DESIGN.md's facts, Jacobians, DLS IK, probe force."""

from __future__ import annotations

import itertools

import numpy as np
import pinocchio as pin
import pytest

from spinemotion.control.kinematics import (
    FLANGE,
    PROBE,
    ForceEstimatorConfig,
    IkConfig,
    LbrModel,
    ProbeForceEstimator,
    solve_ik,
    wrench_from_joint_torques,
)
from spinemotion.errors import ConfigError

HOME = np.radians([0.0, 30.0, 0.0, -60.0, 0.0, 90.0, 0.0])


@pytest.fixture(scope="module")
def model() -> LbrModel:
    return LbrModel()


def test_zero_pose_stacks_the_published_offsets(model: LbrModel) -> None:
    pin.forwardKinematics(model.model, model.data, np.zeros(7))
    heights = [model.data.oMi[j].translation[2] for j in range(1, 8)]
    np.testing.assert_allclose(heights, np.cumsum([0.1575, 0.2025, 0.2045, 0.2155, 0.1845, 0.2155, 0.081]),
                               atol=1e-12)
    T = model.fk(np.zeros(7), FLANGE)
    np.testing.assert_allclose(T[:3, 3], [0.0, 0.0, 1.306], atol=1e-12)
    np.testing.assert_allclose(T[:3, :3], np.eye(3), atol=1e-12)


def test_every_axis_is_z_and_consecutive_axes_are_perpendicular(model: LbrModel) -> None:
    pin.forwardKinematics(model.model, model.data, np.zeros(7))
    axes = [model.data.oMi[j].rotation[:, 2] for j in range(1, 8)]
    for a, b in itertools.pairwise(axes):
        assert abs(a @ b) < 1e-12  # alternating +-90 degree frames
    assert abs(axes[0] @ axes[2]) == pytest.approx(1.0)  # A1, A3, A5, A7 are aligned at zero


def test_limits_are_the_datasheet_values(model: LbrModel) -> None:
    np.testing.assert_allclose(np.degrees(model.q_max), [170, 120, 170, 120, 170, 120, 175], atol=1e-3)
    np.testing.assert_allclose(np.degrees(model.q_min), [-170, -120, -170, -120, -170, -120, -175], atol=1e-3)
    np.testing.assert_allclose(np.degrees(model.v_max), [85, 85, 100, 75, 130, 135, 135], atol=1e-3)
    assert model.limit_violation(HOME) is None
    bad = HOME.copy()
    bad[3] = np.radians(-121)
    assert "A4" in model.limit_violation(bad)


def test_probe_frame_sits_on_the_flange_axis(model: LbrModel) -> None:
    T_F = model.fk(HOME, FLANGE)
    T_P = model.fk(HOME, PROBE)
    np.testing.assert_allclose(np.linalg.inv(T_F) @ T_P, model.T_F_probe, atol=1e-12)
    # home: probe pointing straight down in front of the base
    np.testing.assert_allclose(T_P[:3, 2], [0, 0, -1], atol=1e-9)
    assert T_P[0, 3] == pytest.approx(0.61, abs=1e-3)


def test_jacobian_matches_finite_differences(model: LbrModel) -> None:
    rng = np.random.default_rng(1)
    q = HOME + rng.uniform(-0.3, 0.3, 7)
    J = model.jacobian(q, PROBE)
    eps = 1e-7
    T0 = model.fk(q, PROBE)
    for j in range(7):
        dq = np.zeros(7)
        dq[j] = eps
        T1 = model.fk(q + dq, PROBE)
        np.testing.assert_allclose((T1[:3, 3] - T0[:3, 3]) / eps, J[:3, j], atol=1e-5)
        dR = T1[:3, :3] @ T0[:3, :3].T
        w = np.array([dR[2, 1] - dR[1, 2], dR[0, 2] - dR[2, 0], dR[1, 0] - dR[0, 1]]) / (2 * eps)
        np.testing.assert_allclose(w, J[3:, j], atol=1e-5)


def test_ik_recovers_reachable_poses_within_limits(model: LbrModel) -> None:
    rng = np.random.default_rng(2)
    for _ in range(10):
        q_true = HOME + rng.uniform(-0.4, 0.4, 7)
        target = model.fk(q_true, PROBE)
        result = solve_ik(model, target, HOME)
        assert result.success, result.reason
        assert model.within_limits(result.q)
        np.testing.assert_allclose(model.fk(result.q, PROBE), target, atol=1e-4)


def test_ik_respects_joint_limits_and_reports_unreachable(model: LbrModel) -> None:
    far = model.fk(HOME, PROBE)
    far[:3, 3] = [2.0, 0.0, 0.5]  # beyond the arm's reach
    result = solve_ik(model, far, HOME, config=IkConfig(max_iterations=100))
    assert not result.success
    assert "no IK solution" in result.reason
    assert model.within_limits(result.q)


def test_force_from_external_torques_recovers_a_known_wrench(model: LbrModel) -> None:
    J = model.jacobian(HOME, PROBE)
    wrench = np.array([1.0, -2.0, 10.0, 0.0, 0.0, 0.0])
    estimate = wrench_from_joint_torques(J, J.T @ wrench, damping=1e-4)
    np.testing.assert_allclose(estimate, wrench, atol=1e-5)


def test_filtered_force_estimate_is_within_half_a_newton_under_torque_noise(model: LbrModel) -> None:
    rng = np.random.default_rng(3)
    estimator = ProbeForceEstimator(model)
    J = model.jacobian(HOME, PROBE)
    force = np.array([0.0, 0.0, 10.0])
    tau = J[:3].T @ force
    for _ in range(2000):  # 2 s at 1 kHz
        estimate = estimator.update(HOME, tau + rng.normal(0.0, 0.1, 7), 0.001)
    assert np.linalg.norm(estimate[:3] - force) < 0.5
    assert np.linalg.norm(estimator.raw[:3] - force) > np.linalg.norm(estimate[:3] - force)  # filter helps


def test_deadband_reads_small_forces_as_no_contact(model: LbrModel) -> None:
    estimator = ProbeForceEstimator(model, config=ForceEstimatorConfig(force_deadband_n=0.5))
    J = model.jacobian(HOME, PROBE)
    for _ in range(500):
        estimate = estimator.update(HOME, J[:3].T @ np.array([0.0, 0.0, 0.3]), 0.001)
    assert np.all(estimate[:3] == 0.0)
    assert estimator.filtered[2] == pytest.approx(0.3, abs=0.01)


def test_missing_urdf_and_frame_are_config_errors(tmp_path, model: LbrModel) -> None:
    with pytest.raises(ConfigError, match="does not exist"):
        LbrModel(tmp_path / "none.urdf")
    with pytest.raises(ConfigError, match="no frame"):
        model.fk(HOME, "camera")
