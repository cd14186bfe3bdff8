"""The CAN force/torque sensor's wire format (CANopen style): pure encode/decode of CAN frames.

The sensor is a CANopen slave with node id `n` (1..127). It boots pre-operational, streams once it
gets NMT *start*, and sends one sample every millisecond as two transmit PDOs:

| COB-ID       | bytes 0-1 | bytes 2-3 | bytes 4-5 | byte 6 | byte 7  |
| ------------ | --------- | --------- | --------- | ------ | ------- |
| 0x180 + n    | Fx        | Fy        | Fz        | status | counter |
| 0x280 + n    | Tx        | Ty        | Tz        | status | counter |

Channels are int16 little-endian counts in the sensor frame S; newtons = counts / counts_per_newton,
newton-metres = counts / counts_per_newton_metre (the sensor's calibration, from config). `counter`
(0..255, wrapping) numbers the sample: both PDOs of one sample carry the same value, and a gap in it
is a lost sample. Status bits: 0x01 overload (a channel saturated), 0x02 gauge fault, 0x04 tared
(bias active), 0x08 temperature out of range; overload or gauge fault make the sample invalid.

Other frames: NMT 0x000 [command, n] (0x01 start, 0x02 stop, 0x80 pre-operational, 0x81 reset);
boot-up 0x700 + n [0x00]; EMCY 0x080 + n [error code LE u16, error register, 5 vendor bytes]; tare
is an SDO expedited download of 1 to object 0x2000 sub 1: request 0x600 + n
[0x2F, 0x00, 0x20, 0x01, 0x01, 0, 0, 0], reply 0x580 + n [0x60, 0x00, 0x20, 0x01, 0, 0, 0, 0] or an
abort [0x80, index LE, sub, abort code LE u32]. The sample period is the transmit PDOs' event timer
(CANopen object 0x1800 sub 5 for the force PDO, 0x1801 sub 5 for the torque PDO; u16 milliseconds,
1 after boot): an SDO expedited download of 2 bytes [0x2B, index LE, 5, ms LE u16, 0, 0] sets it, and
the sensor samples both PDOs together at the period last written to either.
"""

from __future__ import annotations

import struct
from dataclasses import dataclass
from enum import IntEnum, IntFlag

import numpy as np

from spinemotion.errors import ProtocolError

PDO_FORCE = 0x180
PDO_TORQUE = 0x280
SDO_REQUEST = 0x600
SDO_REPLY = 0x580
EMCY = 0x080
BOOTUP = 0x700
NMT = 0x000

TARE_INDEX = 0x2000
TARE_SUBINDEX = 0x01
EVENT_TIMER_INDICES = (0x1800, 0x1801)    # TPDO1 (force) and TPDO2 (torque) communication parameters
EVENT_TIMER_SUBINDEX = 0x05
SDO_ABORT_NO_OBJECT = 0x06020000          # object does not exist in the object dictionary
SDO_ABORT_VALUE_RANGE = 0x06090030        # value range of parameter exceeded

INT16_MAX = 32767

# Linux CAN error frame classes (linux/can/error.h), as python-can reports them in arbitration_id.
CAN_ERR_CRTL = 0x00000004
CAN_ERR_BUSOFF = 0x00000040

_PDO = struct.Struct("<hhhBB")


class NmtCommand(IntEnum):
    START = 0x01
    STOP = 0x02
    PRE_OPERATIONAL = 0x80
    RESET_NODE = 0x81


class Status(IntFlag):
    OK = 0x00
    OVERLOAD = 0x01
    GAUGE_FAULT = 0x02
    TARED = 0x04
    TEMPERATURE = 0x08


INVALID = Status.OVERLOAD | Status.GAUGE_FAULT


@dataclass(frozen=True)
class Pdo:
    kind: str              # "force" or "torque"
    counts: tuple[int, int, int]
    status: int
    counter: int


def pdo_ids(node_id: int) -> tuple[int, int]:
    _check_node(node_id)
    return PDO_FORCE + node_id, PDO_TORQUE + node_id


def encode_pdo(counts: np.ndarray | tuple[int, int, int], status: int, counter: int) -> bytes:
    """8 data bytes of one PDO; counts are clipped to int16 (the device side sets OVERLOAD)."""
    # plain floats: numpy's clip/rint/astype on three values took 12 us, per frame, at 2 kHz
    c = [round(min(max(float(v), -INT16_MAX), INT16_MAX)) for v in counts[:3]]
    return _PDO.pack(c[0], c[1], c[2], status & 0xFF, counter & 0xFF)


def decode_pdo(arbitration_id: int, data: bytes, node_id: int) -> Pdo | None:
    """The PDO a frame carries, None for a frame of another kind or node; ProtocolError if malformed."""
    force_id, torque_id = pdo_ids(node_id)
    if arbitration_id not in (force_id, torque_id):
        return None
    kind = "force" if arbitration_id == force_id else "torque"
    if len(data) != _PDO.size:
        raise ProtocolError(f"F/T {kind} PDO {arbitration_id:#05x} has {len(data)} bytes, expected 8")
    x, y, z, status, counter = _PDO.unpack(bytes(data))
    return Pdo(kind, (x, y, z), status, counter)


def to_si(counts: tuple[int, int, int], counts_per_unit: float) -> np.ndarray:
    return np.asarray(counts, dtype=float) / counts_per_unit


def to_counts(values: np.ndarray, counts_per_unit: float) -> np.ndarray:
    return np.asarray(values, dtype=float) * counts_per_unit


def counter_gap(previous: int, current: int) -> int:
    """Samples lost between two counters (mod 256)."""
    return (current - previous - 1) % 256


def nmt(command: NmtCommand, node_id: int) -> tuple[int, bytes]:
    _check_node(node_id)
    return NMT, bytes([command, node_id])


def sdo_download(node_id: int, index: int, sub: int, value: int, size: int) -> tuple[int, bytes]:
    """An expedited SDO download request writing `value` (`size` bytes, 1..4, little-endian)."""
    _check_node(node_id)
    if not 1 <= size <= 4 or not 0 <= value < 1 << (8 * size):
        raise ProtocolError(f"SDO download of {value} does not fit {size} bytes")
    command = 0x23 | (4 - size) << 2  # expedited, size indicated: 0x2F one byte .. 0x23 four
    return SDO_REQUEST + node_id, bytes([command, index & 0xFF, index >> 8, sub]) + value.to_bytes(
        4, "little")


def decode_sdo_download(data: bytes) -> tuple[int, int, int]:
    """Device side: (index, sub, value) of an expedited SDO download; ProtocolError otherwise."""
    if len(data) != 8:
        raise ProtocolError(f"SDO request has {len(data)} bytes, expected 8")
    command = data[0]
    if command & 0xF3 != 0x23:
        raise ProtocolError(f"SDO command byte {command:#04x} is not an expedited download")
    size = 4 - (command >> 2 & 0x3)
    return data[1] | data[2] << 8, data[3], int.from_bytes(bytes(data[4:4 + size]), "little")


def sdo_reply(node_id: int, index: int, sub: int, abort_code: int = 0) -> tuple[int, bytes]:
    """Device side: the SDO answer to a download of object index/sub (an abort when `abort_code`)."""
    head = bytes([index & 0xFF, index >> 8, sub])
    if abort_code:
        return SDO_REPLY + node_id, bytes([0x80]) + head + struct.pack("<I", abort_code)
    return SDO_REPLY + node_id, bytes([0x60]) + head + bytes(4)


def decode_sdo_reply(data: bytes, index: int = TARE_INDEX, sub: int = TARE_SUBINDEX) -> tuple[bool, int]:
    """(ok, abort code) of an SDO download reply for object index/sub; ProtocolError otherwise."""
    if len(data) != 8:
        raise ProtocolError(f"SDO reply has {len(data)} bytes, expected 8")
    got_index, got_sub = data[1] | data[2] << 8, data[3]
    if (got_index, got_sub) != (index, sub):
        raise ProtocolError(f"SDO reply for object {got_index:#06x}/{got_sub}, expected {index:#06x}/{sub}")
    if data[0] == 0x60:
        return True, 0
    if data[0] == 0x80:
        return False, struct.unpack("<I", bytes(data[4:8]))[0]
    raise ProtocolError(f"SDO reply command byte {data[0]:#04x} is neither 0x60 nor 0x80")


def tare_request(node_id: int) -> tuple[int, bytes]:
    return sdo_download(node_id, TARE_INDEX, TARE_SUBINDEX, 1, 1)


def tare_reply(node_id: int, abort_code: int = 0) -> tuple[int, bytes]:
    """Device side: the SDO answer to a tare request (abort when `abort_code`)."""
    return sdo_reply(node_id, TARE_INDEX, TARE_SUBINDEX, abort_code)


def event_timer_requests(node_id: int, period_ms: int) -> list[tuple[int, bytes]]:
    """The SDO downloads that set both transmit PDOs' event timer (the sample period) to `period_ms`."""
    return [sdo_download(node_id, index, EVENT_TIMER_SUBINDEX, period_ms, 2) for index in EVENT_TIMER_INDICES]


def emcy(node_id: int, error_code: int, error_register: int) -> tuple[int, bytes]:
    return EMCY + node_id, struct.pack("<HB", error_code, error_register) + bytes(5)


def decode_emcy(data: bytes) -> tuple[int, int]:
    if len(data) != 8:
        raise ProtocolError(f"EMCY has {len(data)} bytes, expected 8")
    code, register = struct.unpack("<HB", bytes(data[:3]))
    return code, register


def _check_node(node_id: int) -> None:
    if not 1 <= node_id <= 127:
        raise ProtocolError(f"CANopen node id {node_id} is outside 1..127")
