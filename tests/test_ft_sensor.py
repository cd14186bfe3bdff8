"""The CAN F/T driver against the emulator: python-can `virtual` inside this process, and
python-can's `socketcand` interface against the emulator's socketcand server on loopback TCP.
Each injected fault must give the documented behaviour, never a crash or a silent wrong value."""

from __future__ import annotations

import contextlib
import itertools
import time
import uuid

import can
import numpy as np
import pytest

from spinemotion.drivers.ft import protocol
from spinemotion.drivers.ft.can_sensor import CanBusOff, CanFtSensor
from spinemotion.drivers.ft.opener import can_bus_factory
from spinemotion.drivers.ft.protocol import Status
from spinemotion.errors import ConfigError, DeviceOperationError, DeviceTimeoutError, DeviceUnavailableError
from spinemotion.geometry import from_rotvec, make_T
from spinemotion.mock_hw.ft.emulator import FtFaults, FtSensorModel, PythonCanTransport, wrench_in_sensor
from spinemotion.mock_hw.ft.socketcand import SocketcandServer

FORCE = np.array([0.4, -1.25, 6.5])
TORQUE = np.array([0.012, -0.034, 0.0021])
CPN, CPNM = 1000.0, 20000.0


def model(faults: FtFaults | None = None, wrench=lambda: (FORCE, TORQUE)) -> FtSensorModel:
    return FtSensorModel(wrench, node_id=5, counts_per_newton=CPN, counts_per_newton_metre=CPNM,
                         faults=faults)


def read_n(sensor: CanFtSensor, n: int, timeout_s: float = 0.2) -> list:
    return [sensor.read(timeout_s) for _ in range(n)]


@pytest.fixture
def server():
    emulated = model()
    with SocketcandServer(emulated, port=0) as srv:
        yield srv


@pytest.fixture
def sensor(server):
    with CanFtSensor(can_bus_factory("socketcand", "can0", "127.0.0.1", server.port), node_id=5,
                     counts_per_newton=CPN, counts_per_newton_metre=CPNM) as ft:
        yield ft


def test_virtual_bus_decodes_within_calibration_precision():
    channel = f"ft-{uuid.uuid4().hex[:8]}"
    emulated = model()
    transport = PythonCanTransport(emulated, can.Bus(interface="virtual", channel=channel))
    with transport, CanFtSensor(lambda: can.Bus(interface="virtual", channel=channel), node_id=5,
                                counts_per_newton=CPN, counts_per_newton_metre=CPNM) as ft:
        samples = read_n(ft, 50)
    for sample in samples:
        np.testing.assert_allclose(sample.force, FORCE, atol=0.5 / CPN)
        np.testing.assert_allclose(sample.torque, TORQUE, atol=0.5 / CPNM)
        assert sample.valid and sample.status == 0
    assert [s.sequence for s in samples] == list(range(samples[0].sequence, samples[0].sequence + 50))


def test_socketcand_stream_at_1khz(sensor):
    sensor.read(0.5)
    start = time.monotonic()
    samples = read_n(sensor, 300)
    rate = len(samples) / (time.monotonic() - start)
    assert 600 < rate < 1400
    np.testing.assert_allclose(samples[-1].force, FORCE, atol=0.5 / CPN)
    stamps = np.array([s.stamp_ns for s in samples])
    assert np.all(np.diff(stamps) >= 0) and abs(stamps[-1] - time.time_ns()) < 200e6
    assert sensor.counters.missing == 0


def test_configured_rate_sets_the_event_timer_and_the_stream_follows(server):
    with CanFtSensor(can_bus_factory("socketcand", "can0", "127.0.0.1", server.port), node_id=5,
                     counts_per_newton=CPN, counts_per_newton_metre=CPNM, rate_hz=250) as ft:
        ft.read(0.5)
        start = time.monotonic()
        samples = read_n(ft, 100)
        rate = len(samples) / (time.monotonic() - start)
        assert server.model.rate_hz == 250.0
        assert 180 < rate < 320, rate
        counters = [s.counter for s in samples]
        assert all((b - a) % 256 == 1 for a, b in itertools.pairwise(counters))
        assert ft.counters.missing == 0  # the by-time gap check uses the same 4 ms period
        ft.tare()  # other SDOs still answer once the period is set
    server.model.on_frame(*protocol.nmt(protocol.NmtCommand.RESET_NODE, 5))
    assert server.model.rate_hz == 1000.0  # a reset restores the boot period, as a device does


def test_unsupported_rates_and_a_sensor_without_the_event_timer_are_refused():
    with pytest.raises(ConfigError, match="whole number of"):
        CanFtSensor(lambda: can.Bus(interface="virtual", channel="unused"), rate_hz=300)
    emulated = model()
    cob, data = protocol.sdo_download(5, 0x1800, 5, 0, 2)
    assert emulated.on_frame(cob, data) == [protocol.sdo_reply(5, 0x1800, 5, protocol.SDO_ABORT_VALUE_RANGE)]

    class NoEventTimer(FtSensorModel):
        def _sdo(self, data: bytes):
            index, sub, _ = protocol.decode_sdo_download(data)
            if index in protocol.EVENT_TIMER_INDICES:
                return protocol.sdo_reply(self.node_id, index, sub, protocol.SDO_ABORT_NO_OBJECT)
            return super()._sdo(data)

    channel = f"ft-{uuid.uuid4().hex[:8]}"
    older = NoEventTimer(lambda: (FORCE, TORQUE), node_id=5)
    with PythonCanTransport(older, can.Bus(interface="virtual", channel=channel)):
        with pytest.raises(DeviceOperationError, match=r"0x1800/5.*0x06020000"):
            CanFtSensor(lambda: can.Bus(interface="virtual", channel=channel), node_id=5, rate_hz=500)
        assert older.rate_hz == 1000.0 and not older.operational  # never started at a wrong rate


def test_tare_zeroes_the_present_load(sensor):
    sensor.read(0.5)
    sensor.tare()
    sample = read_n(sensor, 20)[-1]
    np.testing.assert_allclose(sample.force, 0.0, atol=1.0 / CPN)
    assert sample.status & Status.TARED and sample.valid


def test_lost_samples_counted_exactly(server, sensor):
    before = read_n(sensor, 10)
    server.model.drop_next(17)
    samples = before[-1:] + read_n(sensor, 40)
    assert sensor.counters.missing == 17
    jumps = np.diff([s.sequence for s in samples])
    assert sorted(jumps)[-1] == 18 and np.all(jumps >= 1)


def test_random_frame_loss_counted(server, sensor):
    read_n(sensor, 5)
    server.model.faults.drop_rate = 0.05
    read_n(sensor, 300)
    server.model.faults.drop_rate = 0.0
    lost = server.model.counters.dropped_frames
    assert 0 < sensor.counters.missing <= lost  # one lost frame loses one sample at most


def test_gauge_fault_flags_samples_invalid(server, sensor):
    read_n(sensor, 5)
    server.model.fault_for(0.05)
    samples = read_n(sensor, 150)
    bad = [s for s in samples if not s.valid]
    assert 20 <= len(bad) <= 80
    assert all(s.status & Status.GAUGE_FAULT for s in bad)
    assert all(s.status & Status.GAUGE_FAULT == 0 for s in samples if s.valid)
    assert sensor.counters.invalid == len(bad) and sensor.counters.emergencies >= 1
    assert sensor.last_emergency is not None


def test_overload_flags_samples_invalid():
    channel = f"ft-{uuid.uuid4().hex[:8]}"
    with PythonCanTransport(model(wrench=lambda: (np.array([0.0, 0.0, 40.0]), TORQUE)),
                            can.Bus(interface="virtual", channel=channel)), \
            CanFtSensor(lambda: can.Bus(interface="virtual", channel=channel), node_id=5) as ft:
        sample = ft.read(0.5)
    assert not sample.valid and sample.status & Status.OVERLOAD


def test_bus_off_raises_then_reopens(server, sensor):
    read_n(sensor, 5)
    server.model.bus_off_for(0.2)
    with pytest.raises(CanBusOff):
        read_n(sensor, 2000)  # the buffered samples, then the error frame
    samples, deadline = [], time.monotonic() + 3.0
    while len(samples) < 20 and time.monotonic() < deadline:
        with contextlib.suppress(DeviceTimeoutError):
            samples.append(sensor.read(0.1))
    assert len(samples) == 20 and sensor.counters.bus_off == 1 and sensor.counters.reconnects >= 1


def test_disconnect_times_out_then_reconnects(server, sensor):
    read_n(sensor, 5)
    server.disconnect_all()
    timeouts, deadline = 0, time.monotonic() + 3.0
    while timeouts < 3 and time.monotonic() < deadline:  # samples already buffered come first
        try:
            sensor.read(0.05)
        except DeviceTimeoutError:
            timeouts += 1
    assert timeouts == 3
    assert sensor.read(0.5).valid  # reopens the bus first
    assert sensor.counters.reconnects == 1 and sensor.counters.timeouts == 3


def test_noise_and_drift_by_parameter(server, sensor):
    server.model.faults.noise_N = 0.02
    server.model.faults.drift_N_per_s = 1.0
    samples = read_n(sensor, 500)  # 0.5 s: the drift adds 0.4 N between the first and last 100
    first, later = np.mean([s.force for s in samples[:100]], axis=0), samples[-100:]
    spread = np.std([s.force for s in later], axis=0)
    assert np.all((spread > 0.01) & (spread < 0.04))
    assert np.all(np.mean([s.force for s in later], axis=0) - first > 0.2)


def test_opener_refuses_multicast_and_reports_absent_daemon():
    with pytest.raises(ConfigError, match="udp_multicast"):
        can_bus_factory("udp_multicast", "x")
    from spinemotion.bus import free_port

    start = time.monotonic()
    with pytest.raises(DeviceUnavailableError, match="socketcand"):
        CanFtSensor(can_bus_factory("socketcand", "can0", "127.0.0.1", free_port()))
    assert time.monotonic() - start < 2.0


def test_wrench_in_sensor_frame():
    T_R_F = from_rotvec([np.pi, 0, 0], [0.6, 0.0, 0.3])  # flange z pointing down
    force_S, torque_S = wrench_in_sensor(T_R_F, np.array([0.0, 0.0, 5.0]), make_T(t=[0, 0, 0.01]),
                                         np.array([0.01, 0.0, 0.15]))
    np.testing.assert_allclose(force_S, [0.0, 0.0, -5.0], atol=1e-12)
    np.testing.assert_allclose(torque_S, np.cross([0.01, 0.0, 0.14], [0.0, 0.0, -5.0]), atol=1e-12)
