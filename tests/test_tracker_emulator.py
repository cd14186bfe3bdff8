"""The NDI driver against the emulator over a real pty (and TCP, Vega-style): start-up, a 50 Hz TX/BX
stream with CRC checks, and every injected fault giving the documented behaviour."""

from __future__ import annotations

import time

import numpy as np
import pytest
import serial

from spinemotion.drivers.tracker import protocol
from spinemotion.drivers.tracker.base import ToolState
from spinemotion.drivers.tracker.ndi import NdiTracker, ToolSpec
from spinemotion.errors import DeviceInitError, DeviceTimeoutError, DeviceUnavailableError, ProtocolError
from spinemotion.geometry import from_rotvec, make_T
from spinemotion.mock_hw.tracker.emulator import Marker, NdiEmulator, TrackerFaults
from spinemotion.mock_hw.tracker.servers import PtyServer, TcpServer

T_PROBE = from_rotvec([0.1, -0.2, 0.3], [0.1, 0.02, 1.5])
T_REF = make_T(t=[-0.1, 0.05, 1.4])
TOOLS = [ToolSpec("probe"), ToolSpec("reference")]


def markers(probe_pose=lambda: T_PROBE):
    return [Marker("probe", "01", "SM-PROBE", probe_pose), Marker("reference", "02", "SM-REF", lambda: T_REF)]


@pytest.fixture
def emulator():
    return NdiEmulator(markers())


@pytest.fixture
def pty(emulator, tmp_path):
    with PtyServer(emulator, link=tmp_path / "ndi-tracker") as server:
        yield server


def stream(tracker: NdiTracker, seconds: float, rate_hz: float = 50.0) -> list:
    frames, period = [], 1.0 / rate_hz
    next_due = time.monotonic()
    deadline = next_due + seconds
    while time.monotonic() < deadline:
        frames.append(tracker.read_frame())
        next_due += period
        time.sleep(max(0.0, next_due - time.monotonic()))
    return frames


def test_start_up_sequence_over_pty(emulator, pty):
    with NdiTracker(pty.url, TOOLS, baud=115200, timeout_s=0.3) as tracker:
        assert tracker.handles == {"probe": "01", "reference": "02"}
        assert tracker.api_revision.startswith("G.")
        assert emulator.baud == 115200  # COMM reached the device
        assert emulator.initialized and emulator.tracking
        assert all(h.initialized and h.enabled for h in emulator.handles.values())
    assert not emulator.tracking  # TSTOP at shutdown


@pytest.mark.parametrize("reply_format", ["tx", "bx"])
def test_50hz_stream_over_pty(emulator, pty, reply_format):
    with NdiTracker(pty.url, TOOLS, reply_format=reply_format, timeout_s=0.3) as tracker:
        frames = stream(tracker, 0.4)
    assert 15 <= len(frames) <= 21
    numbers = [f.frame_number for f in frames]
    assert numbers == sorted(numbers) and numbers[-1] > numbers[0]
    atol = 1e-5 if reply_format == "tx" else 1e-6
    for frame in frames:
        probe, ref = frame.tool("probe"), frame.tool("reference")
        assert probe.state == ref.state == ToolState.OK
        np.testing.assert_allclose(probe.T_O_T[:3, 3], T_PROBE[:3, 3], atol=atol)
        np.testing.assert_allclose(probe.T_O_T[:3, :3], T_PROBE[:3, :3], atol=2e-4)
        np.testing.assert_allclose(ref.T_O_T, T_REF, atol=atol)
    assert abs(frames[1].stamp_ns - frames[0].stamp_ns - 20e6) < 15e6
    assert tracker.counters.crc_errors == 0


@pytest.mark.parametrize("reply_format", ["tx", "bx"])
def test_bad_crc_reply_rejected_then_stream_continues(emulator, pty, reply_format):
    with NdiTracker(pty.url, TOOLS, reply_format=reply_format, timeout_s=0.3) as tracker:
        tracker.read_frame()
        emulator.corrupt_next()
        with pytest.raises(ProtocolError, match="CRC"):
            tracker.read_frame()
        assert tracker.counters.crc_errors == 1
        assert tracker.read_frame().tool("probe").state == ToolState.OK
        assert tracker.counters.reconnects == 0


def test_device_checks_command_crc(emulator, pty):
    with serial.serial_for_url(pty.url, baudrate=9600, timeout=0.5) as port:
        port.write(b"INIT:0000\r")
        with pytest.raises(protocol.NdiError) as info:
            protocol.decode_reply(port.read_until(b"\r"))
        assert info.value.code == 0x04
        port.write(protocol.encode_command("INIT"))
        assert protocol.decode_reply(port.read_until(b"\r")) == "OKAY"
        port.write(protocol.encode_command("TX", "0801"))
        with pytest.raises(protocol.NdiError, match="0C"):
            protocol.decode_reply(port.read_until(b"\r"))
    assert emulator.counters.bad_crc_commands == 1


def test_occlusion_reported_missing_without_pose(emulator, pty):
    with NdiTracker(pty.url, TOOLS, timeout_s=0.3) as tracker:
        emulator.occlude("probe", 0.2)
        frame = tracker.read_frame()
        assert frame.tool("probe").state == ToolState.MISSING and frame.tool("probe").T_O_T is None
        assert frame.tool("reference").state == ToolState.OK
        time.sleep(0.25)
        assert tracker.read_frame().tool("probe").state == ToolState.OK
        assert tracker.counters.missing == 1


def test_random_occlusions_and_noise_by_parameter(pty):
    emulator = NdiEmulator(markers(), TrackerFaults(noise_m=0.15e-3, occlusion_rate_hz=20, occlusion_s=0.05))
    with PtyServer(emulator) as server, NdiTracker(server.url, TOOLS, timeout_s=0.3) as tracker:
        frames = stream(tracker, 0.6, rate_hz=100)
    states = [f.tool("probe").state for f in frames]
    assert ToolState.MISSING in states and ToolState.OK in states
    errors = [f.tool("reference").T_O_T[:3, 3] - T_REF[:3, 3] for f in frames
              if f.tool("reference").state == ToolState.OK and f.is_new]
    spread = np.std(np.array(errors), axis=0)
    assert np.all((spread > 0.05e-3) & (spread < 0.4e-3))


def test_out_of_volume_flagged_with_pose(pty):
    emulator = NdiEmulator(markers(lambda: make_T(t=[0.0, 0.0, 3.0])))
    with PtyServer(emulator) as server, NdiTracker(server.url, TOOLS, timeout_s=0.3) as tracker:
        probe = tracker.read_frame().tool("probe")
    assert probe.state == ToolState.OUT_OF_VOLUME
    assert probe.port_status & protocol.PortStatus.OUT_OF_VOLUME and probe.T_O_T is not None


def test_stall_times_out_then_tracker_restarts(emulator, pty):
    with NdiTracker(pty.url, TOOLS, timeout_s=0.1, max_failures=3) as tracker:
        tracker.read_frame()
        emulator.stall(0.5)
        for _ in range(3):
            with pytest.raises(DeviceTimeoutError):
                tracker.read_frame()
        time.sleep(0.3)
        frame = tracker.read_frame()  # restarts (full start-up) before reading
        assert frame.tool("probe").state == ToolState.OK
        assert tracker.counters.timeouts == 3 and tracker.counters.reconnects == 1


def test_error_reply_raises_with_code_meaning(emulator, pty):
    with NdiTracker(pty.url, TOOLS, timeout_s=0.3) as tracker:
        emulator.fail_next(0x1A)
        with pytest.raises(protocol.NdiError, match="internal system error") as info:
            tracker.read_frame()
        assert info.value.code == 0x1A
        assert tracker.counters.device_errors == 1
        assert tracker.read_frame().tool("probe").state == ToolState.OK


def test_tool_definition_loaded_with_pvwr(tmp_path):
    rom = tmp_path / "probe.rom"
    rom.write_bytes(b"NDI\0" * 10 + b"SM-PROBE" + b"\0" * 100)
    emulator = NdiEmulator([Marker("probe", "01", "SM-PROBE", lambda: T_PROBE, preloaded=False),
                            Marker("reference", "02", "SM-REF", lambda: T_REF)])
    with PtyServer(emulator) as server:
        tools = [ToolSpec("probe", rom_file=rom), ToolSpec("reference", port_handle="02")]
        with NdiTracker(server.url, tools, timeout_s=0.3) as tracker:
            handle = tracker.handles["probe"]
            assert handle not in ("01", "02") and emulator.handles[handle].marker.name == "probe"
            np.testing.assert_allclose(tracker.read_frame().tool("probe").T_O_T, T_PROBE, atol=1e-5)


def test_unknown_handle_and_missing_device_fail_clearly(emulator, pty, tmp_path):
    with pytest.raises(DeviceInitError, match="handle 07"):
        NdiTracker(pty.url, [ToolSpec("probe", port_handle="07")], timeout_s=0.3)
    with pytest.raises(DeviceUnavailableError, match="cannot open"):
        NdiTracker(str(tmp_path / "no-such-tty"), TOOLS, timeout_s=0.1)


def test_vega_over_tcp_and_reconnect_after_disconnect(emulator):
    with TcpServer(emulator) as server, \
            NdiTracker(server.url, TOOLS, timeout_s=0.2, max_failures=1) as tracker:
        assert len(stream(tracker, 0.2)) >= 8
        server.disconnect()
        with pytest.raises((DeviceUnavailableError, DeviceTimeoutError)):
            tracker.read_frame()
        assert tracker.read_frame().tool("reference").state == ToolState.OK
        assert tracker.counters.reconnects == 1


def test_device_gone_is_unavailable_and_shutdown_still_clean(emulator, tmp_path):
    """The emulator (the USB adapter, on a rig) goes away first: a pty then fails tcflush with
    termios.error, which is no OSError; it must read as an unavailable device, never crash shutdown."""
    with PtyServer(emulator, link=tmp_path / "ndi-gone") as server:
        tracker = NdiTracker(server.url, TOOLS, baud=115200, timeout_s=0.3)
    with pytest.raises(DeviceUnavailableError, match="write failed"):
        tracker.read_frame()
    tracker.shutdown()  # no exception
