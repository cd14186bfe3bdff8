"""The Sunrise channel client against the emulated robot application: verbs, error replies, timeouts,
reconnects; and the emulated arm's PTP and impedance settings behind them."""

from __future__ import annotations

import socket
import threading
import time
from collections.abc import Iterator

import numpy as np
import pytest

from spinemotion.drivers.kuka.protocol import (
    CommandEncoder,
    MonitoringDecoder,
    MonitoringSample,
    SessionState,
)
from spinemotion.drivers.kuka.sunrise import SunriseChannel
from spinemotion.errors import (
    CommandRejected,
    DeviceOperationError,
    DeviceTimeoutError,
    DeviceUnavailableError,
)
from spinemotion.mock_hw.kuka.contact import AppliedForce
from spinemotion.mock_hw.kuka.controller import HOME_Q, FriControllerEmulator
from spinemotion.mock_hw.kuka.sunrise_server import SunriseServer


@pytest.fixture
def robot() -> Iterator[tuple[FriControllerEmulator, SunriseServer]]:
    # 2.5 ms ticks: cheap, and the 5 ms send periods below are two of them
    with FriControllerEmulator(tick_s=0.0025) as emulator, SunriseServer(emulator) as server:
        yield emulator, server


@pytest.fixture
def channel(robot: tuple[FriControllerEmulator, SunriseServer]) -> Iterator[SunriseChannel]:
    with SunriseChannel(*robot[1].address, timeout_s=1.0) as channel:
        yield channel


def test_hello_and_status(channel: SunriseChannel) -> None:
    assert channel.hello()["robot"] == "LBR_iiwa_14_R820"
    status = channel.status()
    assert (status.fri, status.safety, status.motion) == ("IDLE", "NORMAL_OPERATION", "idle")
    np.testing.assert_allclose(status.q, HOME_Q)


def test_ptp_moves_the_arm_and_rejects_targets_outside_the_limits(
        robot: tuple[FriControllerEmulator, SunriseServer], channel: SunriseChannel) -> None:
    target = HOME_Q + np.radians([5.0, -3.0, 0.0, 4.0, 0.0, 0.0, 10.0])
    channel.ptp(target, rel_speed=0.5, timeout_s=10.0)
    np.testing.assert_allclose(channel.status().q, target, atol=2e-3)
    bad = target.copy()
    bad[1] = np.radians(125.0)
    with pytest.raises(CommandRejected, match=r"A2 at 125\.00 deg is outside"):
        channel.ptp(bad)


def test_impedance_settings_are_checked(robot: tuple[FriControllerEmulator, SunriseServer],
                                        channel: SunriseChannel) -> None:
    channel.set_joint_impedance(np.full(7, 800.0), np.full(7, 0.7))
    np.testing.assert_allclose(robot[0].arm.params.joint_stiffness, 800.0)
    with pytest.raises(CommandRejected, match="stiffness must be within"):
        channel.set_joint_impedance(np.full(7, 9000.0), np.full(7, 0.7))
    channel.set_cartesian_impedance(np.array([1500.0, 1500.0, 800.0, 150.0, 150.0, 150.0]), 0.7)
    with pytest.raises(CommandRejected, match="damping ratio"):
        channel.set_cartesian_impedance(np.full(6, 100.0), 1.5)


def test_force_reads_the_controllers_estimate(robot: tuple[FriControllerEmulator, SunriseServer],
                                              channel: SunriseChannel) -> None:
    emulator = robot[0]
    emulator.arm.params.torque_noise_nm = 0.0
    emulator.arm.contact = AppliedForce(np.array([1.0, 0.0, 8.0]))
    deadline = time.monotonic() + 2.0
    wrench = channel.external_wrench()
    while abs(wrench[2] - 8.0) > 0.05 and time.monotonic() < deadline:  # acts from the next tick on
        time.sleep(0.01)
        wrench = channel.external_wrench()
    np.testing.assert_allclose(wrench[:3], [1.0, 0.0, 8.0], atol=0.05)


def test_fri_start_without_a_client_fails_with_a_reason(channel: SunriseChannel) -> None:
    with pytest.raises(CommandRejected, match=r"quality not GOOD within 0\.3 s"):
        channel.fri_start("127.0.0.1", 9, 0.005, timeout_s=0.3)
    assert channel.status().fri == "IDLE"
    with pytest.raises(CommandRejected, match="loopback"):
        channel.fri_start("10.0.0.5", 30200, 0.005, timeout_s=0.3)
    with pytest.raises(CommandRejected, match="whole milliseconds"):
        channel.fri_start("127.0.0.1", 30200, 0.0015)


def test_scripted_error_reply_names_the_reason(robot: tuple[FriControllerEmulator, SunriseServer],
                                               channel: SunriseChannel) -> None:
    robot[1].faults.errors["hold"] = "drives not enabled"
    with pytest.raises(CommandRejected, match="hold rejected: drives not enabled"):
        channel.hold()


def test_a_timeout_does_not_mix_up_later_replies(robot: tuple[FriControllerEmulator, SunriseServer],
                                                 channel: SunriseChannel) -> None:
    robot[1].faults.reply_delay_s = 0.4
    with pytest.raises(DeviceTimeoutError, match="did not answer 'status' in time"):
        channel.request("status", timeout_s=0.1)
    robot[1].faults.reply_delay_s = 0.0
    assert channel.hello()["protocol"] == "1"  # the late status reply is skipped by its id


def test_lost_connection_is_reopened_for_idempotent_requests(
        robot: tuple[FriControllerEmulator, SunriseServer], channel: SunriseChannel) -> None:
    robot[1].faults.disconnect_on["status"] = 1
    assert channel.status().fri == "IDLE"
    assert channel.reconnects == 1
    robot[1].faults.disconnect_on["ptp"] = 1
    with pytest.raises(DeviceOperationError, match="outcome is unknown"):
        channel.ptp(HOME_Q)


def test_unreachable_application_is_a_clear_error() -> None:
    with SunriseServer(FriControllerEmulator()) as server:
        port = server.address[1]
    server.controller.close()
    with pytest.raises(DeviceUnavailableError, match=f"127.0.0.1:{port} not reachable"):
        SunriseChannel("127.0.0.1", port, connect_timeout_s=0.5).connect()


def test_fri_start_fails_at_once_when_the_controller_aborts_the_overlay(
        robot: tuple[FriControllerEmulator, SunriseServer], channel: SunriseChannel) -> None:
    """A client that answers while monitoring and goes silent once the overlay starts: the quality drops,
    the controller aborts the overlay, and fri_start says so well before its timeout, session closed."""
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.settimeout(0.05)
    done = threading.Event()

    def answer_until_commanding() -> None:
        decoder, encoder, sample = MonitoringDecoder(7), CommandEncoder(7), MonitoringSample.for_joints(7)
        while not done.is_set():
            try:
                data, addr = sock.recvfrom(2048)
            except TimeoutError:
                continue
            decoder.decode(data, sample)
            if sample.session_state in (SessionState.MONITORING_WAIT, SessionState.MONITORING_READY):
                sock.sendto(encoder.encode(sample.sequence, sample.sequence, sample.q_ipo, None, None), addr)

    thread = threading.Thread(target=answer_until_commanding, daemon=True)
    thread.start()
    try:
        started = time.monotonic()
        aborted = r"overlay aborted before COMMANDING_ACTIVE .*quality dropped"
        with pytest.raises(CommandRejected, match=aborted):
            channel.fri_start("127.0.0.1", sock.getsockname()[1], 0.005, timeout_s=5.0)
        assert time.monotonic() - started < 3.0
        assert channel.status().fri == "IDLE"
    finally:
        done.set()
        thread.join()
        sock.close()
