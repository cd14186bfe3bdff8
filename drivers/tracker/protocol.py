"""NDI Combined API (Polaris, Vega): pure encode/decode of commands and replies, both directions.

Everything here works on bytes and is unit-tested on bytes; the driver (`ndi.py`) and the emulator
(`spinemotion.mock_hw.tracker`) share it, as python-can's back ends share their frame packing.

Facts of the wire format (NDI Combined API guide; cross-checked with PLUS's ndicapi):
- a command is `CMD:params` + 4 upper-case hex CRC + CR; the CRC covers `CMD:params`. `CMD params`
  (space, no CRC) is also accepted by the device, and by the emulator.
- an ASCII reply is its text + 4 hex CRC over that text + CR; errors read `ERRORxx`, warnings
  `WARNINGxx`. CRC-16/ARC (poly 0x8005 reflected, init 0): `INIT:` -> E3A5, `OKAY` -> A896.
- TX (option 0001|0800): 2 hex handle count, then per handle a line: 2 hex handle, then `MISSING`
  or `DISABLED` or q0 qx qy qz (sign + 5 digits, x1e-4), tx ty tz (sign + 6 digits, x0.01 mm),
  error (sign + 5 digits, x1e-4 mm), then 8 hex port status and 8 hex frame number (none after
  DISABLED); a newline ends each handle, 4 hex system status ends the reply.
- BX: `C4 A5` start, uint16 LE body length, uint16 LE CRC of those 4 bytes, body, uint16 LE CRC of
  the body. Body (option 0001): uint8 handle count; per handle uint8 handle, uint8 status (1 valid,
  2 missing, 4 disabled); valid: 8 float32 LE (q0 qx qy qz, tx ty tz mm, error mm); not disabled:
  uint32 port status, uint32 frame number; then uint16 system status.

Units change here, at the parser: poses leave this module in metres with unit quaternions (x, y, z, w).
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, field
from enum import IntEnum

import crcmod.predefined
import numpy as np

from spinemotion.drivers.tracker.base import ToolState
from spinemotion.errors import DeviceOperationError, ProtocolError
from spinemotion.geometry import from_quat

# CRC-16/ARC through crcmod's C extension (the one NDI uses; crcmod is the library made for this).
crc16 = crcmod.predefined.mkCrcFun("crc-16")

CR = b"\r"
BX_START = b"\xc4\xa5"
MM = 1e-3  # metres per millimetre
MAX_TRANSLATION_MM = 10_000.0  # what TX can express (sign + 6 digits x 0.01 mm); BX floats beyond are garbage
MAX_RMS_MM = 100.0             # a marker fit this bad is no pose at all

# Baud rate codes of `COMM` (the first of its five parameter characters).
BAUD_CODES = {9600: "0", 14400: "1", 19200: "2", 38400: "3", 57600: "4", 115200: "5",
              921600: "6", 1228739: "7", 230400: "A"}

# TX/BX reply option: transforms (0001) and also those out of the characterised volume (0800).
REPLY_TRANSFORMS = 0x0001
REPLY_ALL_TRANSFORMS = 0x0800


class PortStatus(IntEnum):
    """Bits of the 8-hex port status of TX/BX."""

    OCCUPIED = 0x0001
    INITIALIZED = 0x0010
    ENABLED = 0x0020
    OUT_OF_VOLUME = 0x0040
    PARTIALLY_OUT_OF_VOLUME = 0x0080
    PROCESSING_EXCEPTION = 0x1000


class HandleStatus(IntEnum):
    """Per-handle status byte of BX."""

    VALID = 0x01
    MISSING = 0x02
    DISABLED = 0x04


ERROR_MEANINGS: dict[int, str] = {
    0x01: "invalid command",
    0x02: "command too long",
    0x03: "command too short",
    0x04: "invalid CRC calculated for command",
    0x05: "time-out on command execution",
    0x06: "unable to set up new communication parameters",
    0x07: "incorrect number of parameters",
    0x08: "invalid port handle selected",
    0x09: "invalid mode selected (tracking priority)",
    0x0A: "invalid LED selected",
    0x0B: "invalid LED state selected",
    0x0C: "command is invalid while in the current operating mode",
    0x0D: "no tool is assigned to the selected port handle",
    0x0E: "selected port handle not initialized",
    0x0F: "selected port handle not enabled",
    0x10: "system not initialized",
    0x11: "unable to stop tracking",
    0x12: "unable to start tracking",
    0x13: "tool or SROM fault: unable to initialize",
    0x14: "invalid position sensor characterization parameters",
    0x15: "unable to initialize the system",
    0x16: "unable to start diagnostic mode",
    0x17: "unable to stop diagnostic mode",
    0x19: "unable to read device's firmware version information",
    0x1A: "internal system error",
    0x1C: "invalid marker activation signature",
    0x1E: "unable to read SROM device",
    0x1F: "unable to write to SROM device",
    0x21: "error performing current test on specified tool",
    0x22: "marker wavelength not supported",
    0x23: "command parameter is out of range",
    0x24: "unable to select volume",
    0x25: "unable to determine the system's supported features list",
    0x28: "too many tools are enabled",
    0x2A: "no memory is available for dynamic allocation",
    0x2B: "the requested port handle has not been allocated",
    0x2C: "the requested port handle is unoccupied",
    0x2D: "no more port handles available",
    0x2E: "incompatible firmware versions",
    0x2F: "invalid port description",
    0x30: "requested port is already assigned a port handle",
    0x32: "invalid operation on the requested port handle",
    0x33: "feature unavailable",
    0x34: "parameter does not exist",
    0x35: "invalid value type",
    0x36: "parameter value is out of range",
    0x37: "parameter index out of range",
    0x38: "invalid parameter size",
    0x39: "permission denied",
    0x3B: "file not found",
    0x3C: "error writing to file",
    0x3D: "error removing file",
    0x40: "invalid or corrupted tool definition",
    0x41: "tool exceeds maximum markers, faces, or groups",
    0x42: "required device not connected",
}


class NdiError(DeviceOperationError):
    """The tracker answered `ERRORxx`; `code` and `meaning` say which."""

    def __init__(self, command: str, code: int) -> None:
        self.command = command
        self.code = code
        self.meaning = ERROR_MEANINGS.get(code, "unknown error code")
        super().__init__(f"NDI tracker answered ERROR{code:02X} to {command!r}: {self.meaning}")


# -- commands ------------------------------------------------------------------------------------


def encode_command(command: str, params: str = "") -> bytes:
    """`encode_command("INIT")` -> b"INIT:E3A5\\r"; always the CRC form."""
    text = f"{command}:{params}".encode("ascii")
    return text + f"{crc16(text):04X}".encode("ascii") + CR


@dataclass(frozen=True)
class Command:
    name: str
    params: str
    had_crc: bool


def decode_command(raw: bytes) -> Command:
    """Parses one command line (CR included or not); ProtocolError names what is wrong.

    A bad CRC raises ProtocolError with `code = 0x04`, so that the device side can answer ERROR04.
    """
    line = raw[:-1] if raw.endswith(CR) else raw
    try:
        text = line.decode("ascii")
    except UnicodeDecodeError as err:
        raise _code_error(f"command {line[:20]!r} is not ASCII", 0x01) from err
    if ":" in text:
        name, _, rest = text.partition(":")
        if len(rest) < 4:
            raise _code_error(f"command {text!r} is too short to carry a CRC", 0x03)
        params, crc_text = rest[:-4], rest[-4:]
        expected = crc16(f"{name}:{params}".encode("ascii"))
        if not _is_hex(crc_text) or int(crc_text, 16) != expected:
            raise _code_error(f"command {text!r}: CRC {crc_text} != {expected:04X}", 0x04)
        return Command(name, params, True)
    name, _, params = text.partition(" ")
    if not name:
        raise _code_error("empty command", 0x03)
    return Command(name, params, False)


def _code_error(message: str, code: int) -> ProtocolError:
    err = ProtocolError(message)
    err.code = code  # type: ignore[attr-defined]
    return err


# -- ASCII replies -------------------------------------------------------------------------------


def encode_reply(text: str) -> bytes:
    raw = text.encode("ascii")
    return raw + f"{crc16(raw):04X}".encode("ascii") + CR


def decode_reply(raw: bytes, command: str = "?") -> str:
    """Text of an ASCII reply after checking its CRC; raises NdiError for `ERRORxx`.

    ProtocolError for a reply without CR, too short, or with a CRC that does not match.
    """
    if not raw.endswith(CR):
        raise ProtocolError(f"reply to {command!r} does not end with CR: {raw[-20:]!r}")
    body = raw[:-1]
    if len(body) < 4:
        raise ProtocolError(f"reply to {command!r} too short for a CRC: {body!r}")
    text_bytes, crc_text = body[:-4], body[-4:]
    if not _is_hex(crc_text.decode("ascii", "replace")):
        raise ProtocolError(f"reply to {command!r} has a non-hex CRC {crc_text!r}")
    crc_value = int(crc_text, 16)
    if crc_value != crc16(text_bytes):
        raise ProtocolError(
            f"reply to {command!r}: bad CRC {crc_text.decode('ascii', 'replace')} "
            f"(computed {crc16(text_bytes):04X}) on {text_bytes[:40]!r}"
        )
    text = text_bytes.decode("ascii", errors="replace")
    if text.startswith("ERROR") and len(text) >= 7 and _is_hex(text[5:7]):
        raise NdiError(command, int(text[5:7], 16))
    return text


def _is_hex(text: str) -> bool:
    return bool(text) and all(c in "0123456789ABCDEFabcdef" for c in text)


def comm_params(baud: int, hardware_handshake: bool = False) -> str:
    """Parameters of `COMM` for `baud` 8N1: e.g. 115200 -> "50000"."""
    try:
        code = BAUD_CODES[baud]
    except KeyError:
        raise ProtocolError(f"baud rate {baud} is not one NDI supports: {sorted(BAUD_CODES)}") from None
    return f"{code}000{int(hardware_handshake)}"


def parse_comm_params(params: str) -> int:
    """Baud rate of a `COMM` parameter string (device side)."""
    for baud, code in BAUD_CODES.items():
        if params[:1] == code:
            return baud
    raise _code_error(f"COMM parameters {params!r}: unknown baud code", 0x06)


# -- port handles --------------------------------------------------------------------------------


def parse_phsr(text: str) -> list[tuple[str, int]]:
    """PHSR reply -> [(handle, 3-hex status)]; every field hex digits only (int() would also take
    signs, spaces and underscores, and turn `+0-01` into a handle "+0" of status -1)."""
    if len(text) < 2 or not _is_hex(text[:2]):
        raise ProtocolError(f"PHSR reply {text[:40]!r} has no handle count")
    count = int(text[:2], 16)
    if len(text) < 2 + 5 * count:
        raise ProtocolError(f"PHSR reply {text!r} shorter than its {count} handles")
    entries = [(text[2 + 5 * i: 4 + 5 * i], text[4 + 5 * i: 7 + 5 * i]) for i in range(count)]
    if not all(_is_hex(handle) and _is_hex(status) for handle, status in entries):
        raise ProtocolError(f"PHSR reply {text!r} is malformed: handles and statuses must be hex")
    return [(handle, int(status, 16)) for handle, status in entries]


def encode_phsr(entries: list[tuple[str, int]]) -> str:
    return f"{len(entries):02X}" + "".join(f"{h}{s:03X}" for h, s in entries)


# -- tool poses ----------------------------------------------------------------------------------


@dataclass
class ToolReading:
    """One handle of a TX/BX reply, in SI: T_O_T (4x4, m) only when a pose was reported."""

    handle: str
    state: ToolState
    T_O_T: np.ndarray | None = None
    rms_error: float = 0.0          # m
    port_status: int = 0
    frame_number: int = 0


@dataclass
class TrackingReply:
    tools: list[ToolReading] = field(default_factory=list)
    system_status: int = 0

    @property
    def frame_number(self) -> int:
        numbers = [t.frame_number for t in self.tools if t.state != ToolState.DISABLED]
        return max(numbers, default=0)


def _state_of(port_status: int, has_pose: bool) -> ToolState:
    if not has_pose:
        return ToolState.MISSING
    if port_status & PortStatus.OUT_OF_VOLUME:
        return ToolState.OUT_OF_VOLUME
    if port_status & PortStatus.PARTIALLY_OUT_OF_VOLUME:
        return ToolState.PARTIALLY_OUT_OF_VOLUME
    return ToolState.OK


def _pose_from_ndi(q_wxyz: np.ndarray, t_mm: np.ndarray) -> np.ndarray:
    """NDI's (q0, qx, qy, qz) and mm -> T in metres; the quaternion is renormalised (4 digits)."""
    norm = float(np.linalg.norm(q_wxyz))
    if not 0.9 < norm < 1.1:
        raise ProtocolError(f"tracker quaternion {q_wxyz.tolist()} is not a unit quaternion")
    if not np.all(np.abs(t_mm) <= MAX_TRANSLATION_MM):  # NaN fails the comparison too
        raise ProtocolError(f"tracker translation {t_mm.tolist()} mm is not finite or beyond "
                            f"{MAX_TRANSLATION_MM:g} mm")
    q = q_wxyz / norm
    return from_quat([q[1], q[2], q[3], q[0]], t_mm * MM)


def _signed(field_text: str, digits: int, what: str) -> int:
    if len(field_text) != digits + 1 or field_text[0] not in "+-" or not field_text[1:].isdigit():
        raise ProtocolError(f"TX field {what} {field_text!r} is not sign + {digits} digits")
    return int(field_text)


def parse_tx(text: str) -> TrackingReply:
    """TX reply text (CRC already stripped) -> TrackingReply in SI units."""
    lines = text.split("\n")
    if not lines[0] or len(lines[0]) < 2:
        raise ProtocolError(f"TX reply {text[:40]!r} has no handle count")
    if not _is_hex(lines[0][:2]):
        raise ProtocolError(f"TX reply {text[:40]!r}: bad handle count")
    count = int(lines[0][:2], 16)
    records = [lines[0][2:], *lines[1:]]
    if count == 0:
        records = [lines[0][2:]]
    if len(records) != count + 1:
        raise ProtocolError(f"TX reply announces {count} handles but has {len(records) - 1} lines")
    reply = TrackingReply()
    for record in records[:count]:
        reply.tools.append(_parse_tx_handle(record))
    status_text = records[count]
    if len(status_text) != 4 or not _is_hex(status_text):
        raise ProtocolError(f"TX reply system status {status_text!r} is not 4 hex digits")
    reply.system_status = int(status_text, 16)
    return reply


def _parse_tx_handle(record: str) -> ToolReading:
    handle, rest = record[:2], record[2:]
    if not _is_hex(handle):
        raise ProtocolError(f"TX handle {handle!r} is not hex")
    if rest.startswith("DISABLED"):
        return ToolReading(handle, ToolState.DISABLED)
    if rest.startswith("UNOCCUPIED"):
        return ToolReading(handle, ToolState.DISABLED)
    if rest.startswith("MISSING"):
        status_text, frame_text = rest[7:15], rest[15:23]
        pose = None
    else:
        if len(rest) < 51 + 16:
            raise ProtocolError(f"TX record for handle {handle} too short: {record!r}")
        q = np.array([_signed(rest[6 * i: 6 * i + 6], 5, "q") for i in range(4)]) * 1e-4
        t_mm = np.array([_signed(rest[24 + 7 * i: 31 + 7 * i], 6, "t") for i in range(3)]) * 0.01
        rms_mm = _signed(rest[45:51], 5, "error") * 1e-4
        if rms_mm < 0:
            raise ProtocolError(f"TX record for handle {handle}: negative RMS error {rms_mm} mm")
        status_text, frame_text = rest[51:59], rest[59:67]
        pose = (q, t_mm, rms_mm)
    if not (_is_hex(status_text) and len(status_text) == 8 and _is_hex(frame_text) and len(frame_text) == 8):
        raise ProtocolError(f"TX record for handle {handle}: bad port status/frame {record!r}")
    port_status, frame = int(status_text, 16), int(frame_text, 16)
    if pose is None:
        return ToolReading(handle, ToolState.MISSING, None, 0.0, port_status, frame)
    q, t_mm, rms_mm = pose
    return ToolReading(handle, _state_of(port_status, True), _pose_from_ndi(q, t_mm), rms_mm * MM,
                       port_status, frame)


def encode_tx(tools: list[dict], system_status: int = 0) -> str:
    """Device side: TX reply text from dicts with handle, and either `missing`/`disabled` or
    q_wxyz, t_mm, rms_mm; plus port_status and frame_number."""
    records = []
    for tool in tools:
        head = tool["handle"]
        if tool.get("disabled"):
            records.append(f"{head}DISABLED")
            continue
        tail = f"{tool['port_status']:08X}{tool['frame_number']:08X}"
        if tool.get("missing"):
            records.append(f"{head}MISSING{tail}")
            continue
        q = "".join(_fmt_signed(v * 1e4, 5) for v in tool["q_wxyz"])
        t = "".join(_fmt_signed(v * 100.0, 6) for v in tool["t_mm"])
        err = _fmt_signed(tool["rms_mm"] * 1e4, 5)
        records.append(f"{head}{q}{t}{err}{tail}")
    if not records:
        return f"00{system_status:04X}"
    return f"{len(tools):02X}" + "\n".join(records) + "\n" + f"{system_status:04X}"


def _fmt_signed(value: float, digits: int) -> str:
    limit = 10**digits - 1
    n = round(value)
    n = max(-limit, min(limit, n))
    return f"{'+' if n >= 0 else '-'}{abs(n):0{digits}d}"


# -- BX (binary) ---------------------------------------------------------------------------------

_BX_POSE = struct.Struct("<8f")
_BX_TAIL = struct.Struct("<II")


def bx_header_length(header: bytes) -> int:
    """Body length of a BX reply from its 6-byte header; ProtocolError on bad start or CRC."""
    if len(header) != 6:
        raise ProtocolError(f"BX header is {len(header)} bytes, expected 6")
    if header[:2] != BX_START:
        raise ProtocolError(f"BX reply starts with {header[:2].hex()}, expected c4a5")
    length, crc = struct.unpack("<HH", header[2:])
    if crc != crc16(header[:4]):
        raise ProtocolError(f"BX header CRC {crc:04X} != {crc16(header[:4]):04X}")
    return length


def parse_bx(body_and_crc: bytes) -> TrackingReply:
    """BX body followed by its 2-byte CRC (as read after the header) -> TrackingReply in SI."""
    body, crc_bytes = body_and_crc[:-2], body_and_crc[-2:]
    if len(crc_bytes) != 2 or struct.unpack("<H", crc_bytes)[0] != crc16(body):
        raise ProtocolError("BX body CRC does not match")
    try:
        return _parse_bx_body(body)
    except (struct.error, IndexError) as err:
        raise ProtocolError(f"BX body of {len(body)} bytes is truncated: {err}") from err


def _parse_bx_body(body: bytes) -> TrackingReply:
    count, offset = body[0], 1
    reply = TrackingReply()
    for _ in range(count):
        handle, status = f"{body[offset]:02X}", body[offset + 1]
        offset += 2
        if status == HandleStatus.DISABLED:
            reply.tools.append(ToolReading(handle, ToolState.DISABLED))
            continue
        pose = None
        if status == HandleStatus.VALID:
            pose = _BX_POSE.unpack_from(body, offset)
            offset += _BX_POSE.size
        elif status != HandleStatus.MISSING:
            raise ProtocolError(f"BX handle {handle} has unknown status {status:#04x}")
        port_status, frame = _BX_TAIL.unpack_from(body, offset)
        offset += _BX_TAIL.size
        if pose is None:
            reply.tools.append(ToolReading(handle, ToolState.MISSING, None, 0.0, port_status, frame))
            continue
        T = _pose_from_ndi(np.array(pose[:4]), np.array(pose[4:7]))
        if not 0.0 <= pose[7] <= MAX_RMS_MM:
            raise ProtocolError(f"BX handle {handle}: RMS error {pose[7]} mm is not within 0..{MAX_RMS_MM:g}")
        reply.tools.append(ToolReading(handle, _state_of(port_status, True), T, pose[7] * MM,
                                       port_status, frame))
    (reply.system_status,) = struct.unpack_from("<H", body, offset)
    if offset + 2 != len(body):
        raise ProtocolError(f"BX body has {len(body) - offset - 2} unexpected trailing bytes")
    return reply


def encode_bx(tools: list[dict], system_status: int = 0) -> bytes:
    """Device side: a whole BX reply (header, body, CRCs) from the same dicts as encode_tx."""
    body = bytearray([len(tools)])
    for tool in tools:
        handle = int(tool["handle"], 16)
        if tool.get("disabled"):
            body += bytes([handle, HandleStatus.DISABLED])
            continue
        if tool.get("missing"):
            body += bytes([handle, HandleStatus.MISSING])
        else:
            body += bytes([handle, HandleStatus.VALID])
            body += _BX_POSE.pack(*tool["q_wxyz"], *tool["t_mm"], tool["rms_mm"])
        body += _BX_TAIL.pack(tool["port_status"], tool["frame_number"])
    body += struct.pack("<H", system_status)
    head = BX_START + struct.pack("<H", len(body))
    return head + struct.pack("<H", crc16(head)) + bytes(body) + struct.pack("<H", crc16(bytes(body)))
