"""The robot emulator's parts without the network: joint-impedance arm, contact, fault link, quality."""

from __future__ import annotations

import time

import numpy as np
import pytest

from spinemotion.control.kinematics import PROBE, LbrModel
from spinemotion.drivers.kuka.protocol import ControlMode, Quality
from spinemotion.drivers.kuka.realtime import StallWatch
from spinemotion.mock_hw.kuka.arm import ArmParams, ImpedanceArm
from spinemotion.mock_hw.kuka.contact import GelatinContact, PhantomSurface, PlaneSurface
from spinemotion.mock_hw.kuka.controller import HOME_Q, quality_of
from spinemotion.mock_hw.kuka.faults import FaultyLink, FriFaults


@pytest.fixture(scope="module")
def model() -> LbrModel:
    return LbrModel()


def _arm(model: LbrModel, contact=None, **params) -> ImpedanceArm:
    return ImpedanceArm(model, HOME_Q, ArmParams(torque_noise_nm=0.0, **params), contact)


def test_position_mode_follows_a_command_without_overshoot(model: LbrModel) -> None:
    arm = _arm(model)
    target = HOME_Q + 0.01
    errors = []
    for _ in range(300):
        arm.step(target, 0.001)
        errors.append(np.abs(arm.q - target).max())
    assert errors[-1] < 1e-6 and max(errors) <= 0.01 + 1e-9


def test_velocity_and_position_limits_hold(model: LbrModel) -> None:
    arm = _arm(model)
    target = HOME_Q.copy()
    target[0] += 1.0  # a jump: the arm may not move faster than its limit
    arm.step(target, 0.001)
    assert np.all(np.abs(arm.qd) <= model.v_max + 1e-12)
    beyond = HOME_Q.copy()
    beyond[1] = model.q_max[1] + 0.5
    for _ in range(3000):
        arm.step(beyond, 0.001)
    assert arm.q[1] <= model.q_max[1] and arm.limit_hits > 0


def test_contact_force_is_a_spring_on_the_penetration(model: LbrModel) -> None:
    z = model.fk(HOME_Q, PROBE)[2, 3]
    contact = GelatinContact(PlaneSurface(np.array([0.0, 0.0, z + 0.004]), np.array([0.0, 0.0, 1.0])), 2000.0)
    arm = _arm(model, contact)
    for _ in range(500):
        arm.step(HOME_Q, 0.001)
    depth = z + 0.004 - model.fk(arm.q, PROBE)[2, 3]
    assert arm.in_contact
    assert arm.force_R[2] == pytest.approx(2000.0 * depth, rel=1e-3)
    assert 7.0 < arm.force_R[2] < 8.0  # the stiff servo gives a little, the gelatin most
    J = model.jacobian(arm.q, PROBE)
    np.testing.assert_allclose(arm.tau_ext, J[:3].T @ arm.force_R, atol=1e-9)


def test_joint_impedance_is_softer_than_position_control(model: LbrModel) -> None:
    z = model.fk(HOME_Q, PROBE)[2, 3]
    forces = {}
    for mode in (ControlMode.POSITION, ControlMode.JOINT_IMP):
        plane = PlaneSurface(np.array([0.0, 0.0, z + 0.004]), np.array([0.0, 0.0, 1.0]))
        arm = _arm(model, GelatinContact(plane, 2000.0))
        arm.set_control_mode(mode)
        for _ in range(1500):
            arm.step(HOME_Q, 0.001)
        forces[mode] = arm.force_R[2]
    assert forces[ControlMode.JOINT_IMP] < forces[ControlMode.POSITION]


class _TiltedPhantom:
    """Stands in for mock_hw.phantom.Phantom: a gelatin top z = 0.15 + 0.1 x over a block."""

    block_min_P = np.array([-0.05, -0.05, -0.1])
    block_max_P = np.array([0.05, 0.05, 0.1])
    T_R_P = np.eye(4)

    def __init__(self) -> None:
        self.T_R_P = np.eye(4)
        self.T_R_P[:3, 3] = [0.6, 0.0, 0.1]

    def surface_height(self, x, y):
        x, y = np.asarray(x, dtype=float), np.asarray(y, dtype=float)
        on = (np.abs(x - 0.6) <= 0.05) & (np.abs(y) <= 0.05)
        return np.where(on, 0.15 + 0.1 * (x - 0.6), np.nan)


def test_phantom_surface_interpolates_height_and_normal() -> None:
    surface = PhantomSurface(_TiltedPhantom())
    depth, normal = surface.depth(np.array([0.62, 0.01, 0.15]))
    n = np.array([-0.1, 0.0, 1.0]) / np.linalg.norm([-0.1, 0.0, 1.0])
    np.testing.assert_allclose(normal, n, atol=1e-6)
    assert depth == pytest.approx((0.152 - 0.15) * n[2], abs=1e-6)
    assert surface.depth(np.array([0.9, 0.0, 0.0]))[0] < 0  # off the block: no contact


def test_fault_link_drops_duplicates_reorders_and_silences() -> None:
    faults = FriFaults()
    link = FaultyLink(faults, seed=1)
    assert link.outgoing(b"a", 0) == [b"a"]
    faults.duplicate = 1.0
    assert link.outgoing(b"b", 0) == [b"b", b"b"]
    faults.duplicate, faults.reorder = 0.0, 1.0
    assert link.outgoing(b"c", 0) == []            # held back
    faults.reorder = 0.0
    assert link.outgoing(b"d", 0) == [b"d", b"c"]  # and sent after the next
    faults.monitor_loss = 1.0
    assert link.outgoing(b"e", 0) == []
    faults.monitor_loss, faults.silence_until_ns = 0.0, 10
    assert link.outgoing(b"f", 5) == [] and link.outgoing(b"g", 11) == [b"g"]
    faults.delay_s = 1e-3
    assert link.outgoing(b"h", 20) == [] and link.due(500_000) == [] and link.due(1_000_020) == [b"h"]
    faults.delay_s, faults.corrupt = 0.0, 1.0
    assert link.outgoing(b"some bytes here", 20) != [b"some bytes here"]
    assert link.counts["dropped"] == 1 and link.counts["reordered"] == 1 and link.counts["corrupted"] == 1


def test_quality_follows_the_share_of_missed_answers() -> None:
    assert quality_of(0.0) == Quality.EXCELLENT
    assert quality_of(0.04) == Quality.GOOD   # a few per cent lost keeps commanding alive
    assert quality_of(0.2) == Quality.FAIR
    assert quality_of(0.9) == Quality.POOR


def _pressing(model: LbrModel, tick_s: float, substeps: int) -> np.ndarray:
    """Contact force every 5 ms (the mock rig's FRI period) while the command presses 6 mm into
    gelatin over 0.5 s and holds, with the command stepped on every tick."""
    z = model.fk(HOME_Q, PROBE)[2, 3]
    plane = PlaneSurface(np.array([0.0, 0.0, z + 0.002]), np.array([0.0, 0.0, 1.0]))
    arm = _arm(model, GelatinContact(plane, 2000.0, 30.0), substeps=substeps)
    J = model.jacobian(HOME_Q, PROBE)
    dq_down = np.linalg.pinv(J[:3]) @ np.array([0.0, 0.0, -0.006])
    ticks, every = round(1.0 / tick_s), round(0.005 / tick_s)
    forces = []
    for k in range(1, ticks + 1):
        arm.step(HOME_Q + dq_down * min(1.0, k * tick_s / 0.5), tick_s)
        if k % every == 0:
            forces.append(arm.force_R[2])
    return np.array(forces)


def test_the_mock_rigs_coarser_tick_presses_as_the_controllers_1_ms_tick(model: LbrModel) -> None:
    """configs/mock.yaml runs the emulator at 2.5 ms ticks with 3 substeps (CPU); the contact force
    at every FRI period must stay what 1 ms ticks give."""
    fine, coarse = _pressing(model, 0.001, 2), _pressing(model, 0.0025, 3)
    assert fine.shape == coarse.shape and fine[-1] > 5.0  # pressed: ~2000 N/m over ~4 mm
    assert np.abs(coarse - fine).max() < 0.01 * fine.max()


def test_a_send_period_that_is_not_a_whole_number_of_ticks_is_refused() -> None:
    from spinemotion.errors import CommandRejected
    from spinemotion.mock_hw.kuka.controller import FriControllerEmulator

    emulator = FriControllerEmulator(tick_s=0.0025)
    try:
        with pytest.raises(CommandRejected, match="not a whole number"):
            emulator.open_session(("127.0.0.1", 30299), send_period_ms=1)
        emulator.open_session(("127.0.0.1", 30299), send_period_ms=5)
    finally:
        emulator.close()


def test_a_stalled_loop_dumps_every_threads_stack_and_one_on_time_does_not(tmp_path):
    """The mock rig's `stall_dump_ms`: faulthandler's watchdog, re-armed by the loop, writes where
    every thread is when the loop stops coming round (it needs no interpreter lock to do so)."""
    with (tmp_path / "stacks.txt").open("w+") as out:
        watch = StallWatch(0.2, out)
        try:
            for _ in range(60):  # 0.3 s of a loop on its 5 ms cycle
                watch.arm(time.monotonic_ns())
                time.sleep(0.005)
            assert out.tell() == 0 and (tmp_path / "stacks.txt").read_text() == ""
            watch.arm(time.monotonic_ns())
            time.sleep(0.6)  # the loop stalls
        finally:
            watch.disarm()
        text = (tmp_path / "stacks.txt").read_text()
    assert "Timeout (0:00:00.200000)!" in text and "test_a_stalled_loop_dumps_every_threads_stack" in text
