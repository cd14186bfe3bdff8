"""NDI Combined API encode/decode on bytes: CRC-16, commands, replies, TX and BX, unit conversion."""

from __future__ import annotations

import struct

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from spinemotion.drivers.tracker import protocol
from spinemotion.drivers.tracker.base import ToolState
from spinemotion.errors import ProtocolError


def test_crc16_matches_ndi_known_values():
    assert protocol.crc16(b"INIT:") == 0xE3A5
    assert protocol.crc16(b"OKAY") == 0xA896
    assert protocol.crc16(b"RESET") == 0xBE6F


def test_commands_carry_crc_over_name_colon_params():
    assert protocol.encode_command("INIT") == b"INIT:E3A5\r"
    raw = protocol.encode_command("PENA", "01D")
    assert raw.startswith(b"PENA:01D") and raw.endswith(b"\r") and len(raw) == len(b"PENA:01D") + 5
    command = protocol.decode_command(raw)
    assert (command.name, command.params, command.had_crc) == ("PENA", "01D", True)
    assert protocol.decode_command(b"TX 0801\r").had_crc is False


def test_command_with_bad_crc_is_error_04():
    with pytest.raises(ProtocolError) as info:
        protocol.decode_command(b"INIT:0000\r")
    assert info.value.code == 0x04


def test_reply_crc_checked_and_errors_raised_with_meaning():
    assert protocol.decode_reply(b"OKAYA896\r") == "OKAY"
    assert protocol.encode_reply("RESET") == b"RESETBE6F\r"
    with pytest.raises(ProtocolError, match="bad CRC"):
        protocol.decode_reply(b"OKAYA897\r")
    with pytest.raises(ProtocolError, match="CR"):
        protocol.decode_reply(b"OKAYA896")
    with pytest.raises(protocol.NdiError) as info:
        protocol.decode_reply(protocol.encode_reply("ERROR0C"), "TX")
    assert info.value.code == 0x0C
    assert "invalid while in the current operating mode" in str(info.value)


def test_comm_parameters():
    assert protocol.comm_params(115200) == "50000"
    assert protocol.comm_params(921600) == "60000"
    assert protocol.parse_comm_params("50000") == 115200
    with pytest.raises(ProtocolError):
        protocol.comm_params(12345)


def test_tx_reply_parsed_from_fixed_text_in_si_units():
    text = ("02" + "01" + "+10000+00000+00000+00000" + "+012345-006789+150000" + "+00123"
            + "00000031" + "0000002A" + "\n" + "02MISSING" + "00000021" + "0000002A" + "\n" + "0000")
    reply = protocol.parse_tx(text)
    probe, ref = reply.tools
    assert probe.handle == "01" and probe.state == ToolState.OK
    np.testing.assert_allclose(probe.T_O_T[:3, 3], [0.12345, -0.06789, 1.5], atol=1e-12)
    np.testing.assert_allclose(probe.T_O_T[:3, :3], np.eye(3))
    assert probe.rms_error == pytest.approx(0.0123e-3)
    assert probe.port_status == 0x31 and probe.frame_number == 42
    assert ref.state == ToolState.MISSING and ref.T_O_T is None
    assert reply.system_status == 0 and reply.frame_number == 42


def test_tx_flags_out_of_volume_and_disabled():
    text = protocol.encode_tx([
        {"handle": "01", "q_wxyz": [1, 0, 0, 0], "t_mm": [0, 0, 3000], "rms_mm": 0.1,
         "port_status": 0x31 | protocol.PortStatus.OUT_OF_VOLUME, "frame_number": 7},
        {"handle": "03", "disabled": True},
    ], system_status=0x0004)
    reply = protocol.parse_tx(text)
    assert reply.tools[0].state == ToolState.OUT_OF_VOLUME and reply.tools[0].T_O_T is not None
    assert reply.tools[1].state == ToolState.DISABLED
    assert reply.system_status == 4


@pytest.mark.parametrize("bad", ["", "0201+10000", "01" + "01" + "+1x000" * 4 + "+0" * 30 + "\n0000",
                                 "0101MISSING0000002100000001\nZZZZ"])
def test_malformed_tx_replies_are_protocol_errors(bad):
    with pytest.raises(ProtocolError):
        protocol.parse_tx(bad)


def test_bx_reply_from_fixed_bytes():
    body = bytes([2, 0x01, 0x01]) + struct.pack("<8f", 1, 0, 0, 0, 10.5, -20.25, 1400.0, 0.2)
    body += struct.pack("<II", 0x31, 99) + bytes([0x02, 0x02]) + struct.pack("<II", 0x21, 99)
    body += struct.pack("<H", 0)
    head = b"\xc4\xa5" + struct.pack("<H", len(body))
    raw = head + struct.pack("<H", protocol.crc16(head)) + body + struct.pack("<H", protocol.crc16(body))
    length = protocol.bx_header_length(raw[:6])
    reply = protocol.parse_bx(raw[6:6 + length + 2])
    np.testing.assert_allclose(reply.tools[0].T_O_T[:3, 3], [0.0105, -0.02025, 1.4], rtol=1e-6)
    assert reply.tools[0].rms_error == pytest.approx(0.2e-3, rel=1e-6)
    assert reply.tools[1].state == ToolState.MISSING and reply.tools[1].frame_number == 99
    assert raw == protocol.encode_bx([
        {"handle": "01", "q_wxyz": [1, 0, 0, 0], "t_mm": [10.5, -20.25, 1400.0], "rms_mm": 0.2,
         "port_status": 0x31, "frame_number": 99},
        {"handle": "02", "missing": True, "port_status": 0x21, "frame_number": 99}])


def test_bx_crc_errors_rejected():
    raw = protocol.encode_bx([{"handle": "01", "missing": True, "port_status": 0x21, "frame_number": 1}])
    with pytest.raises(ProtocolError, match="header CRC"):
        protocol.bx_header_length(raw[:4] + b"\x00\x00")
    with pytest.raises(ProtocolError, match="start"):
        protocol.bx_header_length(b"OKAYA8")
    with pytest.raises(ProtocolError, match="body CRC"):
        protocol.parse_bx(raw[6:-2] + bytes([raw[-2] ^ 1, raw[-1]]))


def test_phsr_round_trip():
    entries = [("01", 0x031), ("0A", 0x011)]
    assert protocol.parse_phsr(protocol.encode_phsr(entries)) == entries
    assert protocol.parse_phsr("00") == []


_quaternions = st.lists(st.floats(-1, 1), min_size=4, max_size=4).filter(lambda q: np.linalg.norm(q) > 0.2)
_positions = st.lists(st.floats(-2000, 2000), min_size=3, max_size=3)


@settings(max_examples=60, deadline=None)
@given(_quaternions, _positions)
def test_tx_and_bx_round_trip_within_wire_resolution(q, t_mm):
    q = np.array(q) / np.linalg.norm(q)
    tool = {"handle": "01", "q_wxyz": q, "t_mm": np.array(t_mm), "rms_mm": 0.15, "port_status": 0x31,
            "frame_number": 5}
    R = Rotation.from_quat([q[1], q[2], q[3], q[0]]).as_matrix()
    from_tx = protocol.parse_tx(protocol.encode_tx([tool])).tools[0].T_O_T
    np.testing.assert_allclose(from_tx[:3, 3], np.array(t_mm) * 1e-3, atol=0.006e-3)
    np.testing.assert_allclose(from_tx[:3, :3], R, atol=5e-4)
    bx = protocol.encode_bx([tool])
    from_bx = protocol.parse_bx(bx[6:]).tools[0].T_O_T
    np.testing.assert_allclose(from_bx[:3, 3], np.array(t_mm) * 1e-3, atol=2e-7)
    np.testing.assert_allclose(from_bx[:3, :3], R, atol=1e-5)
