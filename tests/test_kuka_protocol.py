"""FRI wire format checked against protobuf bytes built by hand (tags, wire types, unpacked doubles),
so the format is the controller's and not merely self-consistent; plus the Sunrise line format."""

from __future__ import annotations

import filecmp
import struct

import numpy as np
import pytest

from spinemotion.drivers.kuka import fri_pb2
from spinemotion.drivers.kuka.generate import generate
from spinemotion.drivers.kuka.protocol import (
    COMMAND_MESSAGE_ID,
    MONITORING_MESSAGE_ID,
    CommandDecoder,
    CommandEncoder,
    MonitoringDecoder,
    MonitoringEncoder,
    MonitoringFields,
    MonitoringSample,
    sequence_gap,
)
from spinemotion.drivers.kuka.sunrise import format_error, format_line, parse_line, parse_vector
from spinemotion.errors import ProtocolError

VARINT, FIXED64, LEN = 0, 1, 2


def varint(value: int) -> bytes:
    out = bytearray()
    while True:
        byte = value & 0x7F
        value >>= 7
        if value:
            out.append(byte | 0x80)
        else:
            out.append(byte)
            return bytes(out)


def tag(field: int, wire_type: int) -> bytes:
    return varint(field << 3 | wire_type)


def f_varint(field: int, value: int) -> bytes:
    return tag(field, VARINT) + varint(value)


def f_double(field: int, value: float) -> bytes:
    return tag(field, FIXED64) + struct.pack("<d", value)


def f_message(field: int, body: bytes) -> bytes:
    return tag(field, LEN) + varint(len(body)) + body


def joint_values(values: np.ndarray) -> bytes:
    """JointValues: every value its own tag-1 fixed64 field (unpacked repeated double)."""
    return b"".join(f_double(1, float(v)) for v in values)


Q = np.array([0.1, -0.2, 0.3, -0.4, 0.5, -0.6, 0.7])


def test_varint_helper_matches_the_protobuf_spec() -> None:
    assert varint(1) == b"\x01"
    assert varint(300) == b"\xac\x02"  # the spec's own example
    assert varint(COMMAND_MESSAGE_ID) == b"\x81\x80\x0d"


def test_command_encoding_matches_hand_built_bytes() -> None:
    header = f_varint(1, COMMAND_MESSAGE_ID) + f_varint(2, 17) + f_varint(3, 4242)
    command_data = f_message(1, joint_values(Q))
    expected = f_message(1, header) + f_message(2, command_data)
    assert expected[:2] == b"\x0a\x09"  # field 1, wire type 2, a 9-byte header
    assert CommandEncoder().encode(17, 4242, Q) == expected


def test_command_with_torque_puts_joint_torque_in_field_3() -> None:
    torque = np.arange(7.0)
    header = f_varint(1, COMMAND_MESSAGE_ID) + f_varint(2, 1) + f_varint(3, 2)
    data = f_message(1, joint_values(Q)) + f_message(3, joint_values(torque))
    assert CommandEncoder().encode(1, 2, Q, torque=torque) == f_message(1, header) + f_message(2, data)


def test_joint_values_are_unpacked_not_packed() -> None:
    body = CommandEncoder().encode(1, 1, Q)
    packed_tag = tag(1, LEN) + varint(8 * 7)  # what a packed encoding would start with
    assert packed_tag + struct.pack("<d", Q[0]) not in body
    assert body.count(tag(1, FIXED64)) == 7


def _monitoring_bytes(seq: int, reflected: int, q_ipo: np.ndarray | None = Q) -> bytes:
    header = f_varint(1, MONITORING_MESSAGE_ID) + f_varint(2, seq) + f_varint(3, reflected)
    robot = f_varint(1, 7) + f_varint(2, 0) + b"".join(f_varint(5, 2) for _ in range(7)) \
        + f_varint(6, 2) + f_varint(7, 2)
    stamp = f_varint(1, 1_700_000_000) + f_varint(2, 123_456_789)
    monitor = (f_message(1, joint_values(Q)) + f_message(2, joint_values(Q * 10))
               + f_message(3, joint_values(Q * 2)) + f_message(4, joint_values(Q * 0))
               + f_message(5, joint_values(Q * 3)) + f_message(15, stamp))
    connection = f_varint(1, 4) + f_varint(2, 3) + f_varint(3, 1) + f_varint(4, 1)
    ipo = (f_message(1, joint_values(q_ipo)) if q_ipo is not None else b"") \
        + f_varint(10, 1) + f_varint(11, 1) + f_double(12, 1.0)
    return (f_message(1, header) + f_message(2, robot) + f_message(3, monitor)
            + f_message(4, connection) + f_message(5, ipo))


def test_monitoring_decoding_of_hand_built_bytes() -> None:
    sample = MonitoringDecoder().decode(_monitoring_bytes(9, 8), MonitoringSample())
    assert (sample.sequence, sample.reflected_sequence) == (9, 8)
    assert (sample.session_state, sample.quality, sample.receive_multiplier) == (4, 3, 1)
    assert sample.send_period_s == pytest.approx(0.001)
    assert sample.control_mode == 2 and sample.drives_active and sample.has_ipo
    assert (sample.client_command_mode, sample.overlay_type, sample.tracking_performance) == (1, 1, 1.0)
    np.testing.assert_array_equal(sample.q_measured, Q)
    np.testing.assert_array_equal(sample.tau_measured, Q * 10)
    np.testing.assert_array_equal(sample.q_commanded, Q * 2)
    np.testing.assert_array_equal(sample.tau_external, Q * 3)
    np.testing.assert_array_equal(sample.q_ipo, Q)
    assert sample.controller_time_ns == 1_700_000_000_123_456_789


def test_emulator_monitoring_encoder_writes_the_same_bytes() -> None:
    fields = MonitoringFields(
        sequence=9, reflected_sequence=8, session_state=4, quality=3, send_period_ms=1, receive_multiplier=1,
        safety_state=0, operation_mode=2, control_mode=2, drive_state=2, client_command_mode=1,
        overlay_type=1, tracking_performance=1.0, q_measured=Q, tau_measured=Q * 10, q_commanded=Q * 2,
        tau_commanded=Q * 0, tau_external=Q * 3, q_ipo=Q, stamp_ns=1_700_000_000_123_456_789,
    )
    assert MonitoringEncoder().encode(fields) == _monitoring_bytes(9, 8)


def test_emulator_command_decoder_reads_hand_built_bytes() -> None:
    header = f_varint(1, COMMAND_MESSAGE_ID) + f_varint(2, 5) + f_varint(3, 6)
    cmd = CommandDecoder().decode(f_message(1, header) + f_message(2, f_message(1, joint_values(Q))))
    assert (cmd.sequence, cmd.reflected_sequence) == (5, 6)
    np.testing.assert_array_equal(cmd.q, Q)
    assert cmd.torque is None and cmd.wrench is None


def test_messages_fit_one_datagram() -> None:
    assert len(_monitoring_bytes(2**32 - 1, 2**32 - 1)) < 1500
    assert len(CommandEncoder().encode(2**32 - 1, 2**32 - 1, Q, torque=Q, wrench=np.zeros(6))) < 1500


@pytest.mark.parametrize(
    ("data", "match"),
    [
        (b"\xff\xff\xff", "does not parse"),
        (b"", "lacks required fields: header"),
        (f_message(1, f_varint(1, COMMAND_MESSAGE_ID) + f_varint(2, 1) + f_varint(3, 1)),
         "identifier 0x34001"),
        (b"\x00" * 1600, "exceeds 1500"),
    ],
)
def test_bad_monitoring_bytes_raise_protocol_errors(data: bytes, match: str) -> None:
    with pytest.raises(ProtocolError, match=match):
        MonitoringDecoder().decode(data, MonitoringSample())


def test_wrong_joint_count_names_the_field() -> None:
    header = f_varint(1, MONITORING_MESSAGE_ID) + f_varint(2, 1) + f_varint(3, 0)
    monitor = f_message(1, joint_values(Q[:6]))
    data = f_message(1, header) + f_message(3, monitor) + f_message(4, f_varint(1, 1) + f_varint(2, 0))
    with pytest.raises(ProtocolError, match="measuredJointPosition: 6 values, expected 7"):
        MonitoringDecoder().decode(data, MonitoringSample())


def test_command_decoder_rejects_non_finite_and_short_commands() -> None:
    header = f_message(1, f_varint(1, COMMAND_MESSAGE_ID) + f_varint(2, 1) + f_varint(3, 1))
    bad = Q.copy()
    bad[2] = np.nan
    with pytest.raises(ProtocolError, match="non-finite"):
        CommandDecoder().decode(header + f_message(2, f_message(1, joint_values(bad))))
    with pytest.raises(ProtocolError, match="3 values, expected 7"):
        CommandDecoder().decode(header + f_message(2, f_message(1, joint_values(Q[:3]))))


def test_sequence_gap_wraps_around_uint32() -> None:
    assert sequence_gap(10, 11) == 1
    assert sequence_gap(2**32 - 1, 0) == 1
    assert sequence_gap(5, 5) == 0
    assert sequence_gap(6, 5) >= 1 << 31  # older: a reordered message


def test_committed_generated_code_is_fresh(tmp_path) -> None:
    fresh = generate(tmp_path)
    stale = "fri_pb2.py is stale: run python -m spinemotion.drivers.kuka.generate"
    assert filecmp.cmp(fresh, fri_pb2.__file__, shallow=False), stale


def test_sunrise_lines_round_trip() -> None:
    raw = format_line(7, "ptp", {"q": Q, "speed": 0.25, "note": "a b/c"})
    assert raw.endswith(b"\n") and b" " not in raw.split(b"note=")[1].strip()
    line = parse_line(raw)
    assert (line.msg_id, line.word, line.args["note"]) == (7, "ptp", "a b/c")
    np.testing.assert_array_equal(parse_vector(line.args["q"], 7, "q"), Q)
    error = parse_line(format_error(8, "quality not GOOD within 10 s"))
    assert (error.word, error.text) == ("error", "quality not GOOD within 10 s")


@pytest.mark.parametrize("raw", [b"ptp q=1\n", b"7\n", b"7 ptp q\n", b"\xff\xfe\n"])
def test_bad_sunrise_lines_raise_protocol_errors(raw: bytes) -> None:
    with pytest.raises(ProtocolError):
        parse_line(raw)


def test_sunrise_vector_checks_length_and_numbers() -> None:
    with pytest.raises(ProtocolError, match="expected 7"):
        parse_vector("1,2,3", 7, "q")
    with pytest.raises(ProtocolError, match="not a list of numbers"):
        parse_vector("1,x", 2, "q")
    assert fri_pb2.FRICommandMessage.DESCRIPTOR.fields_by_name["commandData"].number == 2
