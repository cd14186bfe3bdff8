"""The F/T sensor's CAN frames on bytes: PDO layout, calibration, counters, SDO tare, EMCY, NMT."""

from __future__ import annotations

import numpy as np
import pytest

from spinemotion.drivers.ft import protocol
from spinemotion.errors import ProtocolError
from spinemotion.mock_hw.ft.socketcand import format_frame, parse_send


def test_pdo_layout_on_bytes():
    data = protocol.encode_pdo((1000, -2, 32767), status=0x04, counter=255)
    assert data == bytes.fromhex("e803" "feff" "ff7f" "04" "ff")
    pdo = protocol.decode_pdo(0x181, data, node_id=1)
    assert (pdo.kind, pdo.counts, pdo.status, pdo.counter) == ("force", (1000, -2, 32767), 4, 255)
    assert protocol.decode_pdo(0x281, data, 1).kind == "torque"
    assert protocol.decode_pdo(0x182, data, 1) is None  # another node
    with pytest.raises(ProtocolError, match="7 bytes"):
        protocol.decode_pdo(0x181, data[:7], 1)


def test_counts_clip_to_int16():
    data = protocol.encode_pdo((1e9, -1e9, 0.4), 0, 0)
    assert protocol.decode_pdo(0x181, data, 1).counts == (32767, -32767, 0)


def test_calibration_precision():
    force = np.array([4.2, -0.0005, 12.3456])
    counts = protocol.to_counts(force, 1000.0)
    pdo = protocol.decode_pdo(0x181, protocol.encode_pdo(counts, 0, 1), 1)
    np.testing.assert_allclose(protocol.to_si(pdo.counts, 1000.0), force, atol=0.5 / 1000.0)


def test_counter_gap_wraps():
    assert protocol.counter_gap(10, 11) == 0
    assert protocol.counter_gap(254, 1) == 2
    assert protocol.counter_gap(5, 5) == 255


def test_sdo_tare_and_emcy_and_nmt():
    cob, data = protocol.tare_request(3)
    assert cob == 0x603 and data == bytes([0x2F, 0x00, 0x20, 0x01, 0x01, 0, 0, 0])
    assert protocol.decode_sdo_reply(protocol.tare_reply(3)[1]) == (True, 0)
    assert protocol.decode_sdo_reply(protocol.tare_reply(3, 0x06020000)[1]) == (False, 0x06020000)
    with pytest.raises(ProtocolError):
        protocol.decode_sdo_reply(bytes([0x60, 0x00, 0x10, 0x01, 0, 0, 0, 0]))
    cob, data = protocol.event_timer_requests(3, 4)[1]
    assert cob == 0x603 and data == bytes([0x2B, 0x01, 0x18, 0x05, 0x04, 0x00, 0, 0])
    assert protocol.decode_sdo_download(data) == (0x1801, 5, 4)
    assert protocol.decode_sdo_download(protocol.tare_request(3)[1]) == (0x2000, 1, 1)
    assert protocol.decode_sdo_reply(protocol.sdo_reply(3, 0x1801, 5)[1], 0x1801, 5) == (True, 0)
    with pytest.raises(ProtocolError, match="expected 0x1800/5"):
        protocol.decode_sdo_reply(protocol.sdo_reply(3, 0x1801, 5)[1], 0x1800, 5)
    with pytest.raises(ProtocolError, match="not an expedited download"):
        protocol.decode_sdo_download(bytes([0x40, 0x00, 0x18, 0x05, 0, 0, 0, 0]))  # an upload
    with pytest.raises(ProtocolError, match="does not fit"):
        protocol.sdo_download(3, 0x1800, 5, 70000, 2)
    cob, data = protocol.emcy(3, 0x5000, 0x01)
    assert cob == 0x083 and protocol.decode_emcy(data) == (0x5000, 0x01)
    assert protocol.nmt(protocol.NmtCommand.START, 3) == (0x000, bytes([0x01, 0x03]))
    with pytest.raises(ProtocolError, match="node id"):
        protocol.pdo_ids(128)


def test_socketcand_text_frames():
    frame = (0x181, bytes.fromhex("e803feffff7f04ff"))
    assert format_frame(frame, 12.5) == b"< frame 181 12.500000 E803FEFFFF7F04FF >"
    assert format_frame((-1, (0x40).to_bytes(4, "big")), 1.0) == b"< error 040 1.000000 >"
    assert parse_send("< send 601 8 2f 0 20 1 1 0 0 0 >") == (0x601, bytes([0x2F, 0, 0x20, 1, 1, 0, 0, 0]))
    assert parse_send("< send 000 2 1 1 >") == (0, bytes([1, 1]))
    assert parse_send("< send 601 3 1 2 >") is None
    assert parse_send("< sned 601 1 1 >") is None
