"""Fuzzing of every parser that reads outside data: one harness per parser, and `spinemotion bench fuzz`.

A harness takes arbitrary bytes, feeds one parser the way the product does, and accepts exactly two
outcomes: the parser's own error (a `SpinemotionError` with a message that says what is wrong, or
protobuf's DecodeError, which the bus counts as a dropped payload), or a value that passes the
invariants its consumers rely on (finite numbers, rigid transforms, SI magnitudes, known enum
values). Anything else -- another exception, or a value that decodes but is wrong -- is a failure:
`FuzzFailure`, or the stray exception itself.

The same harnesses run under hypothesis in tests/fuzz/ (bounded, deterministic) and under atheris,
coverage-guided, in `spinemotion bench fuzz --seconds N`: each harness in its own subprocess
(libFuzzer owns the process, and exits on a crash), seeded with valid encodings, reporting the cases
run and the crashes found. atheris is a dev-only dependency.
"""

from __future__ import annotations

import atexit
import json
import math
import os
import re
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from functools import cache
from pathlib import Path

from spinemotion.errors import SpinemotionError

MAX_RIG_DISTANCE_M = 10.0   # no coordinate of a rig frame is farther out: a larger value is in mm
MIN_VOXEL_MM, MAX_VOXEL_MM = 0.01, 20.0


class FuzzFailure(AssertionError):
    """A parser accepted an input but returned a value its consumers would take as true and wrong."""


def check(condition: bool, what: str) -> None:
    if not condition:
        raise FuzzFailure(what)


def expect(call: Callable[[], object],
           errors: tuple[type[BaseException], ...] = (SpinemotionError,)) -> object:
    """`call()`'s value, or None when it raised one of the parser's own `errors` with a message."""
    try:
        return call()
    except errors as err:
        check(bool(str(err).strip()), f"{type(err).__name__} without a message")
        return None


def finite(values: object, what: str) -> None:
    import numpy as np

    check(bool(np.all(np.isfinite(np.asarray(values, dtype=float)))), f"{what} is not finite: {values!r}")


def rigid_in_metres(T: object, what: str) -> None:
    import numpy as np

    from spinemotion.geometry import is_rigid

    T = np.asarray(T, dtype=float)
    check(T.shape == (4, 4) and is_rigid(T, tol=1e-3), f"{what} is not a rigid 4x4 transform")
    # per axis, as the devices bound them (NDI TX: sign + 6 digits of 0.01 mm, under 10 m per axis)
    check(float(np.abs(T[:3, 3]).max()) <= MAX_RIG_DISTANCE_M, f"{what} translation is not in metres")


# -- FRI (UDP datagrams from the KUKA controller; commands, on the emulator side) ------------------

def fri_monitoring(data: bytes) -> None:
    import numpy as np

    from spinemotion.drivers.kuka import protocol as fri

    sample = fri.MonitoringSample()
    if expect(lambda: fri.MonitoringDecoder().decode(data, sample, stamp_ns=1)) is None:
        return
    for name in ("q_measured", "tau_measured", "q_commanded", "tau_commanded", "tau_external", "q_ipo"):
        finite(getattr(sample, name), f"FRI {name}")
    for value, enum in ((sample.session_state, fri.SessionState), (sample.quality, fri.Quality),
                        (sample.safety_state, fri.SafetyState), (sample.control_mode, fri.ControlMode),
                        (sample.operation_mode, fri.OperationMode),
                        (sample.client_command_mode, fri.ClientCommandMode),
                        (sample.overlay_type, fri.OverlayType)):
        check(value in enum.__members__.values(), f"FRI {enum.__name__} {value} is not a known value")
    check(np.isfinite(sample.send_period_s) and sample.receive_multiplier >= 1, "FRI connection info")


def fri_command(data: bytes) -> None:
    from spinemotion.drivers.kuka import protocol as fri

    cmd = expect(lambda: fri.CommandDecoder().decode(data))
    if cmd is None:
        return
    for name in ("q", "torque", "wrench"):
        value = getattr(cmd, name)
        if value is not None:
            finite(value, f"FRI command {name}")


def fri(data: bytes) -> None:
    """Both directions of FRI: the first byte picks which decoder reads the rest."""
    (fri_monitoring if not data or data[0] % 2 == 0 else fri_command)(data[1:])


# -- Sunrise (TCP reply lines of the robot application) --------------------------------------------

def sunrise(data: bytes) -> None:
    from spinemotion.drivers.kuka import sunrise as sr

    line = expect(lambda: sr.parse_line(data))
    if line is None:
        return
    check(line.msg_id >= 0 and bool(line.word) and " " not in line.word, f"Sunrise line {line!r}")
    for key, value in line.args.items():
        check(bool(key) and "=" not in key, f"Sunrise argument key {key!r}")
        vector = expect(lambda k=key, v=value: sr.parse_vector(v, len(v.split(",")), f"Sunrise {k}"))
        if vector is not None:
            finite(vector, f"Sunrise {key}")


# -- NDI tracker (serial/TCP replies: ASCII with CRC, BX binary) -----------------------------------

def _tracking_reply(reply: object) -> None:
    from spinemotion.drivers.tracker.base import ToolState

    check(0 <= reply.system_status <= 0xFFFF, "NDI system status")
    for tool in reply.tools:
        # the handle as sent (NDI sends upper case; a lower-case one then fails the driver's mapping)
        check(re.fullmatch(r"[0-9A-Fa-f]{2}", tool.handle) is not None, f"NDI handle {tool.handle!r}")
        check(tool.state in ToolState.__members__.values(), f"NDI tool state {tool.state}")
        check(0 <= tool.port_status <= 0xFFFFFFFF and 0 <= tool.frame_number <= 0xFFFFFFFF, "NDI counters")
        if tool.T_O_T is not None:
            rigid_in_metres(tool.T_O_T, f"NDI pose of handle {tool.handle}")
            check(math.isfinite(tool.rms_error) and 0 <= tool.rms_error < 1.0, f"NDI error {tool.rms_error}")


def _with_crc(kind: int, raw: bytes) -> bytes:
    """The same reply with its CRCs made right, so that mutations reach the parser behind them."""
    import struct

    from spinemotion.drivers.tracker import protocol as ndi

    if kind == 1:
        body = raw[6:]
        head = ndi.BX_START + struct.pack("<H", len(body))
        return head + struct.pack("<H", ndi.crc16(head)) + body + struct.pack("<H", ndi.crc16(body))
    text = raw[:-1] if raw.endswith(b"\r") else raw
    return text + f"{ndi.crc16(text):04X}".encode() + b"\r"


def tracker(data: bytes) -> None:
    """First byte: kind (0 TX reply, 1 BX reply, 2 PHSR reply, 3 a command), +4 to fix the CRCs."""
    from spinemotion.drivers.tracker import protocol as ndi

    kind, raw = (data[0] % 8, data[1:]) if data else (0, b"")
    if kind >= 4:
        kind -= 4
        raw = raw if kind == 3 else _with_crc(kind, raw)
    if kind == 0:
        text = expect(lambda: ndi.decode_reply(raw, "TX"))
        reply = None if text is None else expect(lambda: ndi.parse_tx(text))
    elif kind == 1:
        length = expect(lambda: ndi.bx_header_length(raw[:6]))
        reply = None if length is None else expect(lambda: ndi.parse_bx(raw[6:6 + length + 2]))
    elif kind == 2:
        text = expect(lambda: ndi.decode_reply(raw, "PHSR"))
        entries = None if text is None else expect(lambda: ndi.parse_phsr(text))
        for handle, status in entries or []:
            check(re.fullmatch(r"[0-9A-Fa-f]{2}", handle) is not None and 0 <= status <= 0xFFF,
                  f"PHSR entry {handle!r} {status}")
        return
    else:
        expect(lambda: ndi.decode_command(raw))
        return
    if reply is not None:
        _tracking_reply(reply)


# -- CAN force/torque sensor (socketcand text, CAN frames) -----------------------------------------

@cache
def _ft_sensor():
    """One sensor on python-can's in-process virtual bus; frames reach it through its frame handler."""
    import can

    from spinemotion.drivers.ft.can_sensor import CanFtSensor

    sensor = CanFtSensor(lambda: can.Bus(interface="virtual", channel=f"fuzz-ft-{os.getpid()}"))
    atexit.register(sensor.shutdown)
    return sensor


def ft(data: bytes) -> None:
    """The bytes are socketcand's text; python-can's socketcand parser makes the frames."""
    from can.interfaces.socketcand.socketcand import convert_ascii_message_to_can_message

    from spinemotion.drivers.ft.can_sensor import CanBusOff

    sensor = _ft_sensor()
    text = data.decode("ascii", errors="replace")
    for chunk in re.findall(r"<[^<>]*>", text)[:16]:
        try:
            msg = convert_ascii_message_to_can_message(chunk)
        except (ValueError, IndexError):  # python-can's socketcand bus raises these as CanError
            continue
        if msg is None:
            continue
        expect(lambda m=msg: sensor._handle(m), (CanBusOff,))
    while sensor._samples:
        sample = sensor._samples.popleft()
        finite(sample.force, "F/T force")
        finite(sample.torque, "F/T torque")
        check(isinstance(sample.stamp_ns, int) and sample.stamp_ns > 0, f"F/T stamp {sample.stamp_ns}")


def ft_frames(data: bytes) -> None:
    """Raw CAN frames: 2 bytes id, then data, through the pure decoders."""
    from spinemotion.drivers.ft import protocol as ftp

    if len(data) < 2:
        return
    arbitration_id, payload = int.from_bytes(data[:2], "big") & 0x7FF, data[2:]
    pdo = expect(lambda: ftp.decode_pdo(arbitration_id, payload, 1))
    if pdo is not None:
        check(all(-32768 <= c <= 32767 for c in pdo.counts) and 0 <= pdo.counter <= 255, "F/T PDO")
    expect(lambda: ftp.decode_sdo_reply(payload))
    expect(lambda: ftp.decode_emcy(payload))


# -- OpenIGTLink IMAGE (TCP from a PLUS server or 3D Slicer) ---------------------------------------

def igtl(data: bytes) -> None:
    """58 bytes of header and the body; the header's CRC is recomputed, so the body parser is reached."""
    import struct

    from pyigtl.messages import CRC64

    from spinemotion.drivers.us import igtl as us_igtl
    from spinemotion.drivers.us.base import to_gray8

    header, body = data[:58].ljust(58, b"\0"), data[58:]
    header = header[:42] + struct.pack(">QQ", len(body), CRC64(body))
    frame = expect(lambda: us_igtl.frame_from_message(header, body, 1))
    if frame is None:
        return
    check(frame.image.ndim in (2, 3) and frame.image.size > 0, f"IGTL image of shape {frame.image.shape}")
    if frame.spacing is not None:
        check(all(math.isfinite(s) and 0 < s < 0.01 for s in frame.spacing), f"IGTL spacing {frame.spacing}")
    image = expect(lambda: to_gray8(frame.image))
    if image is not None:
        check(image.dtype.name == "uint8" and image.ndim == 2, "IGTL grey image")


# -- bus payloads (Zenoh samples: protobuf with the schema name in the encoding) -------------------

def bus(data: bytes) -> None:
    """First byte picks the message type; the Subscriber's decode step: DecodeError is a counted drop."""
    from google.protobuf.message import DecodeError

    from spinemotion.bus import schema_of
    from spinemotion.msgs import MESSAGE_TYPES

    types = sorted(MESSAGE_TYPES)
    if not data:
        return
    msg = MESSAGE_TYPES[types[data[0] % len(types)]]()
    expect(lambda: msg.ParseFromString(data[1:]), (DecodeError,))
    schema_of(data[1:40].decode("utf-8", errors="replace"))


# -- files: rig config, calibration, volumes, meshes -----------------------------------------------

@cache
def _scratch() -> Path:
    return Path(tempfile.mkdtemp(prefix="spinemotion-fuzz-"))


def _write(name: str, data: bytes) -> Path:
    path = _scratch() / name
    path.write_bytes(data)
    return path


def _walk_floats(value: object, where: str) -> None:
    if isinstance(value, float):
        check(math.isfinite(value), f"config {where} = {value}")
    elif isinstance(value, dict):
        for key, item in value.items():
            _walk_floats(item, f"{where}.{key}")
    elif isinstance(value, list | tuple):
        for i, item in enumerate(value):
            _walk_floats(item, f"{where}[{i}]")


def config(data: bytes) -> None:
    from spinemotion.config import load_config
    from spinemotion.keys import check_chunk

    cfg = expect(lambda: load_config(_write("rig.yaml", data)))
    if cfg is None:
        return
    check_chunk(cfg.rig, "rig")
    dumped = cfg.model_dump(mode="python", exclude={"zenoh": {"overrides"}, "nodes": True})
    _walk_floats(dumped, "config")


def calibration(data: bytes) -> None:
    from spinemotion.fusion.calibration import load_transform
    from spinemotion.perception.pipeline import load_transform as perception_load_transform

    path = _write("calibration.json", data)
    T = expect(lambda: load_transform(path))
    if T is not None:
        rigid_in_metres(T, "calibration T")
    T = expect(lambda: perception_load_transform(path, "T_F_U"))
    if T is not None:
        rigid_in_metres(T, "calibration T (perception)")


VOLUME_SUFFIXES = (".nii", ".nii.gz", ".nrrd")


def volume(data: bytes) -> None:
    """First byte picks the format (NIfTI, gzipped NIfTI, NRRD)."""
    import numpy as np

    from spinemotion.fusion.cbct_model import read_volume

    suffix = VOLUME_SUFFIXES[data[0] % len(VOLUME_SUFFIXES)] if data else ".nii"
    read = expect(lambda: read_volume(_write(f"volume{suffix}", data[1:])))
    if read is None:
        return
    voxels, affine = read
    check(voxels.ndim == 3 and voxels.size > 0, f"volume of shape {voxels.shape}")
    finite(affine, "volume affine")
    spacing_mm = np.linalg.norm(affine[:3, :3], axis=0)
    check(bool(np.all((spacing_mm >= MIN_VOXEL_MM) & (spacing_mm <= MAX_VOXEL_MM))),
          f"voxel spacing {spacing_mm} is not in mm")
    check(abs(float(np.linalg.det(affine[:3, :3]))) > 0, "volume affine is singular")
    if np.issubdtype(voxels.dtype, np.floating):
        finite(voxels, "volume voxels")


MESH_SUFFIXES = (".ply", ".stl", ".obj")


def mesh(data: bytes) -> None:
    """First byte picks the format; both mesh readers (phantom anatomy, fusion model) read the file."""
    import numpy as np

    from spinemotion.fusion.spine_model import read_mesh_mm
    from spinemotion.mock_hw.phantom.anatomy import _read_mesh_mm  # the anatomy folders' reader (dev tool)

    suffix = MESH_SUFFIXES[data[0] % len(MESH_SUFFIXES)] if data else ".ply"
    path = _write(f"L1{suffix}", data[1:])
    for reader in (_read_mesh_mm, read_mesh_mm):
        loaded = expect(lambda r=reader: r(path))
        if loaded is None:
            continue
        finite(loaded.vertices, "mesh vertices")
        extent = float(np.max(loaded.extents))
        check(0.005 <= extent <= 0.5, f"mesh extent {extent} m is not a vertebra")
        check(len(loaded.faces) >= 4, "mesh without faces")


@dataclass(frozen=True)
class Harness:
    name: str
    target: Callable[[bytes], None]
    what: str
    instrument: tuple[str, ...] = ("spinemotion",)   # packages atheris instruments for coverage


HARNESSES: dict[str, Harness] = {h.name: h for h in (
    Harness("fri", fri, "FRI monitoring and command datagrams (drivers/kuka/protocol.py)"),
    Harness("sunrise", sunrise, "Sunrise reply lines (drivers/kuka/sunrise.py)"),
    Harness("tracker", tracker, "NDI TX/BX/PHSR replies and commands (drivers/tracker/protocol.py)"),
    Harness("ft", ft, "socketcand text into the CAN F/T sensor (drivers/ft/can_sensor.py)"),
    Harness("ft_frames", ft_frames, "CAN frames through drivers/ft/protocol.py"),
    Harness("igtl", igtl, "OpenIGTLink IMAGE messages (drivers/us/igtl.py, pyigtl)",
            ("spinemotion", "pyigtl")),
    Harness("bus", bus, "bus payloads, the Subscriber's decode step (spinemotion/bus.py)"),
    Harness("config", config, "rig configs (spinemotion/config.py load_config)", ("spinemotion", "yaml")),
    Harness("calibration", calibration, "calibration files (fusion/calibration.py, perception/pipeline.py)"),
    Harness("volume", volume, "CBCT volumes, NIfTI and NRRD (fusion/cbct_model.py read_volume)",
            ("spinemotion", "nrrd")),
    Harness("mesh", mesh, "vertebra meshes, PLY/STL/OBJ (mock_hw/phantom/anatomy.py, fusion/spine_model.py)"),
)}


# -- seeds: valid encodings the fuzzers mutate -----------------------------------------------------

def seeds(name: str) -> list[bytes]:
    """Valid inputs of one harness (built with the project's encoders and the libraries' writers)."""
    return _SEEDS[name]()


def _fri_seeds() -> list[bytes]:
    import numpy as np

    from spinemotion.drivers.kuka import protocol as fri

    rng = np.random.default_rng(0)
    out = []
    for state in fri.SessionState:
        q = rng.uniform(-2, 2, 7)
        fields = fri.MonitoringFields(
            sequence=int(state) + 1, reflected_sequence=int(state), session_state=int(state), quality=3,
            send_period_ms=1, receive_multiplier=1, safety_state=0, operation_mode=2, control_mode=0,
            drive_state=2, client_command_mode=1, overlay_type=1, tracking_performance=1.0,
            q_measured=q, tau_measured=rng.normal(0, 5, 7), q_commanded=q, tau_commanded=np.zeros(7),
            tau_external=rng.normal(0, 1, 7), q_ipo=q if state >= 3 else None,
            stamp_ns=1_700_000_000_000_000_000)
        out.append(b"\0" + fri.MonitoringEncoder().encode(fields))
    encoder = fri.CommandEncoder()
    out.append(b"\1" + encoder.encode(1, 1, rng.uniform(-2, 2, 7)))
    out.append(b"\1" + encoder.encode(2, 2, rng.uniform(-2, 2, 7), torque=np.zeros(7), wrench=np.ones(6)))
    return out


def _sunrise_seeds() -> list[bytes]:
    from spinemotion.drivers.kuka import sunrise as sr

    q = [0.0, 0.5, 0.0, -1.2, 0.0, 0.8, 0.0]
    return [
        sr.format_line(1, "done", {"protocol": 1, "app": "SpinemotionFriApp"}),
        sr.format_line(2, "done", {"fri": "COMMANDING_ACTIVE", "quality": "GOOD", "control": "position",
                                   "safety": "NORMAL", "motion": "idle", "q": q, "error": ""}),
        sr.format_line(3, "done", {"force": [1.0, -2.0, 5.5], "torque": [0.1, 0.0, -0.2]}),
        sr.format_error(4, "ptp refused: joint 4 limit"),
        sr.format_line(5, "fri_start", {"period_ms": 1, "client": "127.0.0.1:30200", "timeout_s": 10.0}),
    ]


def _tracker_seeds() -> list[bytes]:
    from spinemotion.drivers.tracker import protocol as ndi

    tools = [
        {"handle": "01", "q_wxyz": [0.5, 0.5, -0.5, 0.5], "t_mm": [-120.5, 33.2, -1500.0], "rms_mm": 0.12,
         "port_status": 0x31, "frame_number": 4242},
        {"handle": "02", "missing": True, "port_status": 0x31, "frame_number": 4242},
        {"handle": "03", "disabled": True},
    ]
    return [
        b"\0" + ndi.encode_reply(ndi.encode_tx(tools, 0)),
        b"\0" + ndi.encode_reply(ndi.encode_tx(tools[:1], 0x0010)),
        b"\0" + ndi.encode_reply("ERROR0D"),
        b"\1" + ndi.encode_bx(tools, 0),
        b"\1" + ndi.encode_bx(tools[:2], 0x0001),
        b"\2" + ndi.encode_reply(ndi.encode_phsr([("01", 0x031), ("02", 0x001), ("0A", 0x000)])),
        b"\3" + ndi.encode_command("TX", "0801"),
        b"\3" + b"COMM 50000\r",
        b"\4" + ndi.encode_tx(tools, 0).encode(),        # +4: the harness adds the CRCs
        b"\5" + ndi.encode_bx(tools, 0),
        b"\6" + ndi.encode_phsr([("01", 0x031), ("02", 0x001)]).encode(),
    ]


def _ft_seeds() -> list[bytes]:
    from spinemotion.drivers.ft import protocol as ftp

    stamp = "1700000000.000100"
    frames = []
    for counter in (7, 8):
        f = ftp.encode_pdo((1000, -2000, 5000), 0x04, counter).hex().upper()
        t = ftp.encode_pdo((100, 0, -50), 0x04, counter).hex().upper()
        frames.append(f"< frame 181 {stamp} {f} >< frame 281 {stamp} {t} >")
    _, sdo = ftp.tare_reply(1)
    _, emcy = ftp.emcy(1, 0x5000, 0x01)
    frames += [f"< frame 581 {stamp} {sdo.hex().upper()} >", f"< frame 081 {stamp} {emcy.hex().upper()} >",
               f"< error 004 {stamp} >", f"< error 040 {stamp} >"]
    return [text.encode() for text in frames]


def _ft_frames_seeds() -> list[bytes]:
    from spinemotion.drivers.ft import protocol as ftp

    return [
        (0x181).to_bytes(2, "big") + ftp.encode_pdo((1000, -2000, 5000), 0x04, 7),
        (0x281).to_bytes(2, "big") + ftp.encode_pdo((100, 0, -50), 0x01, 7),
        (0x581).to_bytes(2, "big") + ftp.tare_reply(1, abort_code=0x06090011)[1],
        (0x081).to_bytes(2, "big") + ftp.emcy(1, 0x5000, 0x01)[1],
    ]


def _igtl_seeds() -> list[bytes]:
    import numpy as np
    from pyigtl.messages import ImageMessage

    rng = np.random.default_rng(0)
    out = []
    for dtype, shape, version in ((np.uint8, (1, 24, 32), 2), (np.uint16, (1, 16, 20), 1),
                                  (np.float32, (1, 8, 12), 2), (np.uint8, (1, 10, 12, 3), 1)):
        image = (rng.uniform(0, 200, shape)).astype(dtype)
        message = ImageMessage(image, ijk_to_world_matrix=np.diag([0.15, 0.25, 1.0, 1.0]),
                               timestamp=1_700_000_000.25, device_name="Image_Reference")
        message.header_version = version
        if version > 1:
            message.metadata = {"FrameNumber": "17"}
        out.append(message.pack())
    return out


def _fill(msg: object, depth: int = 0) -> object:
    """Every field of a protobuf message set (nested ones to depth 3), so the seeds carry each tag."""
    from google.protobuf.descriptor import FieldDescriptor as F

    for f in msg.DESCRIPTOR.fields:
        if f.type == F.TYPE_MESSAGE:
            if depth < 3 and not f.message_type.GetOptions().map_entry:
                _fill(getattr(msg, f.name).add() if f.is_repeated else getattr(msg, f.name), depth + 1)
            continue
        value = {F.TYPE_STRING: "L1", F.TYPE_BYTES: b"\x01\x02", F.TYPE_BOOL: True,
                 F.TYPE_DOUBLE: 0.25, F.TYPE_FLOAT: 0.5}.get(f.type, 1)
        if f.enum_type is not None:
            value = f.enum_type.values[-1].number
        if f.is_repeated:
            getattr(msg, f.name).extend([value, value])
        else:
            setattr(msg, f.name, value)
    return msg


def _bus_seeds() -> list[bytes]:
    from spinemotion.msgs import MESSAGE_TYPES

    return [bytes([i]) + _fill(MESSAGE_TYPES[name]()).SerializeToString()
            for i, name in enumerate(sorted(MESSAGE_TYPES))]


def _config_seeds() -> list[bytes]:
    from spinemotion.config import RigConfig, dump_config

    folder = Path(__file__).resolve().parents[1] / "configs"
    files = [p.read_bytes() for p in sorted(folder.glob("*.yaml"))] if folder.is_dir() else []
    return [*files, dump_config(RigConfig()).encode(), b"rig: bench\nsafety:\n  max_contact_force: 12.0\n"]


def _calibration_seeds() -> list[bytes]:
    T = [[0.0, -1.0, 0.0, 0.012], [1.0, 0.0, 0.0, -0.004], [0.0, 0.0, 1.0, 0.21], [0.0, 0.0, 0.0, 1.0]]
    return [json.dumps({"kind": "probe_point", "T": T, "residuals": {"rms_m": 0.0004}}).encode(),
            json.dumps({"T": [[1, 0, 0, 1.5], [0, 1, 0, 0], [0, 0, 1, 0.8], [0, 0, 0, 1]]}).encode()]


def _volume_seeds() -> list[bytes]:
    import gzip

    import nibabel as nib
    import nrrd
    import numpy as np

    rng = np.random.default_rng(0)
    data = rng.integers(-1000, 1500, (6, 5, 4)).astype(np.int16)
    affine = np.diag([0.5, 0.5, 0.6, 1.0])
    affine[:3, 3] = [-10.0, 20.0, 5.0]
    image = nib.Nifti1Image(data, affine)
    image.header.set_xyzt_units("mm")
    nii = image.to_bytes()
    path = _scratch() / "seed.nrrd"
    nrrd.write(str(path), data.astype(np.float32), {
        "space": "left-posterior-superior", "space directions": affine[:3, :3].tolist(),
        "space origin": affine[:3, 3].tolist(), "kinds": ["domain"] * 3, "space units": ["mm"] * 3})
    return [b"\0" + nii, b"\1" + gzip.compress(nii, mtime=0), b"\2" + path.read_bytes()]


def _mesh_seeds() -> list[bytes]:
    import trimesh

    sphere = trimesh.creation.icosphere(subdivisions=1, radius=20.0)
    sphere.apply_translation([0.0, 0.0, 100.0])
    return [b"\0" + sphere.export(file_type="ply"), b"\0" + sphere.export(file_type="ply", encoding="ascii"),
            b"\1" + sphere.export(file_type="stl"), b"\1" + sphere.export(file_type="stl_ascii").encode(),
            b"\2" + sphere.export(file_type="obj").encode()]


_SEEDS: dict[str, Callable[[], list[bytes]]] = {
    "fri": _fri_seeds, "sunrise": _sunrise_seeds, "tracker": _tracker_seeds, "ft": _ft_seeds,
    "ft_frames": _ft_frames_seeds, "igtl": _igtl_seeds, "bus": _bus_seeds, "config": _config_seeds,
    "calibration": _calibration_seeds, "volume": _volume_seeds, "mesh": _mesh_seeds,
}


# -- running atheris ------------------------------------------------------------------------------

_RUNS = re.compile(r"stat::number_of_executed_units:\s*(\d+)")
_DONE = re.compile(r"Done (\d+) runs in")


def run_atheris(name: str, seconds: float, out_dir: Path, timeout_per_case_s: int = 10) -> dict:
    """One harness under atheris in a subprocess for `seconds`: cases run, crashes, their files."""
    corpus = out_dir / "corpus" / name
    corpus.mkdir(parents=True, exist_ok=True)
    for i, seed in enumerate(seeds(name)):
        (corpus / f"seed-{i:03d}").write_bytes(seed)
    artifacts = out_dir / "crashes" / name
    artifacts.mkdir(parents=True, exist_ok=True)
    cmd = [sys.executable, "-m", "spinemotion.fuzzing", name, str(corpus),
           f"-max_total_time={max(1, round(seconds))}", f"-timeout={timeout_per_case_s}",
           f"-artifact_prefix={artifacts}/", "-print_final_stats=1", "-rss_limit_mb=4096"]
    start = time.monotonic()
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=seconds + 120, check=False)
    log_text = proc.stderr + proc.stdout
    (out_dir / f"{name}.log").write_text(log_text)
    found = _RUNS.findall(log_text) or _DONE.findall(log_text)
    crashes = sorted(str(p) for p in artifacts.iterdir() if p.name.startswith(("crash-", "timeout-", "oom-")))
    return {
        "parser": name,
        "what": HARNESSES[name].what,
        "cases": int(found[-1]) if found else 0,
        "crashes": len(crashes),
        "crash_files": crashes,
        "exit_code": proc.returncode,
        "seconds": round(time.monotonic() - start, 1),
    }


def _child(name: str, argv: list[str]) -> None:
    """The atheris process of one harness (libFuzzer parses argv and exits at the end)."""
    import importlib
    import logging

    import atheris

    logging.disable(logging.CRITICAL)  # drivers log each dropped input; millions would fill the log
    harness = HARNESSES[name]
    with atheris.instrument_imports(include=list(harness.instrument)):
        for module in _modules_of(name):
            importlib.import_module(module)
    target = harness.target

    def one_input(data: bytes) -> None:
        target(data)

    atheris.Setup([sys.argv[0], *argv], one_input)
    atheris.Fuzz()


def _modules_of(name: str) -> list[str]:
    """The modules a harness exercises, imported under instrumentation before the first case."""
    return {
        "fri": ["spinemotion.drivers.kuka.protocol"],
        "sunrise": ["spinemotion.drivers.kuka.sunrise"],
        "tracker": ["spinemotion.drivers.tracker.protocol"],
        "ft": ["spinemotion.drivers.ft.can_sensor", "spinemotion.drivers.ft.protocol"],
        "ft_frames": ["spinemotion.drivers.ft.protocol"],
        "igtl": ["pyigtl.messages", "spinemotion.drivers.us.igtl", "spinemotion.drivers.us.base"],
        "bus": ["spinemotion.bus", "spinemotion.msgs"],
        "config": ["yaml", "spinemotion.config", "spinemotion.keys"],
        "calibration": ["spinemotion.fusion.calibration", "spinemotion.perception.pipeline"],
        "volume": ["nrrd", "spinemotion.fusion.cbct_model"],
        "mesh": ["spinemotion.mock_hw.phantom.anatomy", "spinemotion.fusion.spine_model"],
    }[name]


def register(groups) -> None:
    import typer

    @groups.bench.command("fuzz")
    def bench_fuzz(
        seconds: float = typer.Option(30.0, "--seconds", help="atheris time per parser"),
        only: str = typer.Option("", "--only", help="comma-separated parsers (default: all)"),
        out_dir: Path = typer.Option(Path("runs/fuzz"), "--out", help="corpus, crashes and logs"),
        json_out: Path | None = typer.Option(None, "--json"),
    ) -> None:
        """Coverage-guided fuzzing (atheris) of every parser of outside data: cases run and crashes."""
        from spinemotion.benchio import emit

        names = [n.strip() for n in only.split(",") if n.strip()] or list(HARNESSES)
        unknown = [n for n in names if n not in HARNESSES]
        if unknown:
            raise typer.BadParameter(f"unknown parser(s) {unknown}; expected some of {list(HARNESSES)}")
        results = [run_atheris(n, seconds, out_dir) for n in names]
        emit({
            "bench": "fuzz",
            "engine": "atheris (libFuzzer)",
            "seconds_per_parser": seconds,
            "parsers": results,
            "total_cases": sum(r["cases"] for r in results),
            "total_crashes": sum(r["crashes"] for r in results),
        }, json_out)


if __name__ == "__main__":
    _child(sys.argv[1], sys.argv[2:])
