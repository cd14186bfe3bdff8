"""An NDI Polaris/Vega emulator: the Combined API's device side, command bytes in, reply bytes out.

It answers the commands the driver uses (INIT, APIREV, COMM, PHSR, PHRQ, PVWR, PHF, PINIT, PENA,
PHINF, TSTART, TSTOP, TX, BX, BEEP), checks every command's CRC (ERROR04 when it is wrong), keeps the
device's state machine (ERROR10 before INIT, ERROR0C for TX/BX before TSTART) and reports the
markers' poses from the world with noise, occlusion (MISSING) and the measurement volume. Faults are
injected by parameter (`TrackerFaults`) or on demand (`corrupt_next`, `stall`, `occlude`,
`fail_next`). The transports (`servers.py`) feed it from a pty or a TCP socket.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

from spinemotion.drivers.tracker import protocol
from spinemotion.drivers.tracker.protocol import PortStatus
from spinemotion.errors import ProtocolError
from spinemotion.geometry import quat_xyzw

log = logging.getLogger(__name__)

API_REVISION = "G.001.006"
_NEEDS_NO_INIT = {"INIT", "APIREV", "COMM", "BEEP", "RESET", "VER"}


@dataclass
class TrackerFaults:
    """Fault parameters; zero means off."""

    noise_m: float = 0.0             # RMS translation noise per axis
    noise_rad: float = 0.0           # RMS rotation noise per axis
    occlusion_rate_hz: float = 0.0   # random occlusions per second and marker
    occlusion_s: float = 0.3         # length of each random occlusion
    corrupt_every: int = 0           # every n-th reply carries a wrong CRC
    stall_every_s: float = 0.0       # every so often the tracker stops answering ...
    stall_s: float = 0.0             # ... for this long (commands in between get no reply)


@dataclass
class Marker:
    """A tool the emulated camera can see; `pose()` gives T_O_M in metres, None when not in view.

    `preloaded` markers sit on port handles at power-up (wired tools, or a Vega with the definition
    stored); others appear when the driver loads a tool definition containing `part_number`."""

    name: str
    handle: str
    part_number: str
    pose: Callable[[], np.ndarray | None]
    preloaded: bool = True


@dataclass
class _Handle:
    marker: Marker | None
    rom: bytearray = field(default_factory=bytearray)
    initialized: bool = False
    enabled: bool = False

    @property
    def port_status(self) -> int:
        return (PortStatus.OCCUPIED | PortStatus.INITIALIZED * self.initialized
                | PortStatus.ENABLED * self.enabled)


@dataclass
class MeasurementVolume:
    """A pyramid along the camera's z axis, roughly a Polaris Vega's: depth range and half-angles."""

    z_min: float = 0.95
    z_max: float = 2.40
    half_angle_x: float = 0.55
    half_angle_y: float = 0.45
    margin: float = 0.05             # within this of the boundary: partially out of volume

    def status(self, t: np.ndarray) -> int:
        x, y, z = t
        if z <= 0:
            return PortStatus.OUT_OF_VOLUME
        slack = min(z - self.z_min, self.z_max - z,
                    z * np.tan(self.half_angle_x) - abs(x), z * np.tan(self.half_angle_y) - abs(y))
        if slack < 0:
            return PortStatus.OUT_OF_VOLUME
        return PortStatus.PARTIALLY_OUT_OF_VOLUME if slack < self.margin else 0


@dataclass
class EmulatorCounters:
    commands: int = 0
    bad_crc_commands: int = 0
    frames_served: int = 0
    corrupted_replies: int = 0
    stalled_commands: int = 0
    injected_errors: int = 0

    def as_dict(self) -> dict[str, int]:
        return dict(self.__dict__)


class NdiEmulator:
    """The device logic, shared by the pty and the TCP transport (one host at a time)."""

    def __init__(self, markers: list[Marker], faults: TrackerFaults | None = None,
                 camera_rate_hz: float = 60.0, seed: int = 0,
                 volume: MeasurementVolume | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.markers = markers
        self.faults = faults or TrackerFaults()
        self.camera_rate_hz = camera_rate_hz
        self.volume = volume or MeasurementVolume()
        self.counters = EmulatorCounters()
        self.baud = 9600
        self._clock = clock
        self._rng = np.random.default_rng(seed)
        self._lock = threading.Lock()
        self._t0 = clock()
        self._replies = 0
        self._corrupt_pending = 0
        self._fail_pending: list[int] = []
        self._stall_until = 0.0
        self._next_stall = self._t0 + self.faults.stall_every_s if self.faults.stall_every_s else None
        self._occluded_until: dict[str, float] = {}
        self._power_up()

    def _power_up(self) -> None:
        self.initialized = False
        self.tracking = False
        self._last_frame: tuple[int, int, list[dict]] | None = None
        self.handles: dict[str, _Handle] = {m.handle: _Handle(m) for m in self.markers if m.preloaded}

    # -- fault injection on demand --------------------------------------------------------------

    def corrupt_next(self, n: int = 1) -> None:
        """The next `n` replies carry a wrong CRC."""
        with self._lock:
            self._corrupt_pending += n

    def stall(self, seconds: float) -> None:
        """Answer nothing for `seconds` (the commands sent meanwhile are lost)."""
        with self._lock:
            self._stall_until = self._clock() + seconds

    def occlude(self, name: str, seconds: float) -> None:
        """Marker `name` is hidden from the cameras (reported MISSING) for `seconds`."""
        with self._lock:
            self._occluded_until[name] = self._clock() + seconds

    def fail_next(self, code: int, n: int = 1) -> None:
        """The next `n` commands are answered `ERRORxx` with this code."""
        with self._lock:
            self._fail_pending += [code] * n

    # -- one command -------------------------------------------------------------------------------

    def handle_line(self, line: bytes) -> bytes | None:
        """The reply bytes to one command line, or None while the tracker is stalled."""
        with self._lock:
            now = self._clock()
            self.counters.commands += 1
            if self._stalled(now):
                self.counters.stalled_commands += 1
                return None
            reply = self._reply(line)
            return self._maybe_corrupt(reply)

    def _stalled(self, now: float) -> bool:
        if self._next_stall is not None and now >= self._next_stall:
            self._stall_until = now + self.faults.stall_s
            self._next_stall = now + self.faults.stall_every_s
        return now < self._stall_until

    def _reply(self, line: bytes) -> bytes:
        try:
            command = protocol.decode_command(line)
        except ProtocolError as err:
            self.counters.bad_crc_commands += getattr(err, "code", 0) == 0x04
            return _error(getattr(err, "code", 0x01))
        if self._fail_pending:
            self.counters.injected_errors += 1
            return _error(self._fail_pending.pop(0))
        handler = getattr(self, f"_cmd_{command.name.lower()}", None)
        if handler is None:
            return _error(0x01)
        if not self.initialized and command.name not in _NEEDS_NO_INIT:
            return _error(0x10)
        try:
            result = handler(command.params)
        except _DeviceError as err:
            return _error(err.code)
        return result if isinstance(result, bytes) else protocol.encode_reply(result)

    def _maybe_corrupt(self, reply: bytes) -> bytes:
        self._replies += 1
        every = self.faults.corrupt_every
        if self._corrupt_pending > 0 or (every and self._replies % every == 0):
            self._corrupt_pending = max(0, self._corrupt_pending - 1)
            self.counters.corrupted_replies += 1
            return _corrupt(reply)
        return reply

    # -- commands ----------------------------------------------------------------------------------

    def _cmd_init(self, params: str) -> str:
        self._power_up()
        self.initialized = True
        return "OKAY"

    def _cmd_apirev(self, params: str) -> str:
        return API_REVISION

    def _cmd_beep(self, params: str) -> str:
        return "1"

    def _cmd_comm(self, params: str) -> str:
        try:
            self.baud = protocol.parse_comm_params(params)
        except ProtocolError as err:
            raise _DeviceError(0x06) from err
        return "OKAY"  # a pty has no line rate: the new baud rate is only recorded

    def _cmd_phsr(self, params: str) -> str:
        option = params[:2] or "00"
        wanted = {
            "00": lambda h: True,
            "01": lambda h: h.marker is None and not h.rom,
            "02": lambda h: not h.initialized,
            "03": lambda h: h.initialized and not h.enabled,
            "04": lambda h: h.enabled,
        }.get(option)
        if wanted is None:
            raise _DeviceError(0x23)
        chosen = [(k, h.port_status) for k, h in sorted(self.handles.items()) if wanted(h)]
        return protocol.encode_phsr(chosen)

    def _cmd_phrq(self, params: str) -> str:
        for n in range(0x0A, 0x100):
            handle = f"{n:02X}"
            if handle not in self.handles:
                self.handles[handle] = _Handle(None)
                return handle
        raise _DeviceError(0x2D)

    def _cmd_pvwr(self, params: str) -> str:
        handle, address_text, data_text = params[:2], params[2:6], params[6:]
        entry = self._handle(handle)
        try:
            address, data = int(address_text, 16), bytes.fromhex(data_text)
        except ValueError as err:
            raise _DeviceError(0x07) from err
        if len(data) != 64:
            raise _DeviceError(0x07)
        entry.rom[address:address + 64] = data
        return "OKAY"

    def _cmd_phf(self, params: str) -> str:
        self._handle(params[:2])
        del self.handles[params[:2]]
        return "OKAY"

    def _cmd_pinit(self, params: str) -> str:
        entry = self._handle(params[:2])
        if entry.marker is None:
            entry.marker = next((m for m in self.markers if m.part_number.encode() in entry.rom), None)
            if entry.marker is None:
                raise _DeviceError(0x40)
        entry.initialized = True
        return "OKAY"

    def _cmd_pena(self, params: str) -> str:
        entry = self._handle(params[:2])
        if not entry.initialized:
            raise _DeviceError(0x0E)
        if params[2:3] not in ("S", "D", "B"):
            raise _DeviceError(0x09)
        entry.enabled = True
        return "OKAY"

    def _cmd_phinf(self, params: str) -> str:
        entry = self._handle(params[:2])
        if entry.marker is None:
            return "UNOCCUPIED"
        basic = f"{'PASSIVE':<8}{'NDI-EMU':<12}{'001'}{'00000001'}{entry.port_status & 0xFF:02X}"
        return basic + f"{entry.marker.part_number:<20}"[:20]

    def _cmd_tstart(self, params: str) -> str:
        if not any(h.enabled for h in self.handles.values()):
            raise _DeviceError(0x12)
        self.tracking = True
        return "OKAY"

    def _cmd_tstop(self, params: str) -> str:
        self.tracking = False
        return "OKAY"

    def _cmd_tx(self, params: str) -> str:
        return protocol.encode_tx(*self._frame(params))

    def _cmd_bx(self, params: str) -> bytes:
        return protocol.encode_bx(*self._frame(params))

    def _handle(self, handle: str) -> _Handle:
        entry = self.handles.get(handle.upper())
        if entry is None:
            raise _DeviceError(0x08)
        return entry

    # -- tracking ----------------------------------------------------------------------------------

    def _frame(self, params: str) -> tuple[list[dict], int]:
        if not self.tracking:
            raise _DeviceError(0x0C)
        try:
            option = int(params[:4] or "0001", 16)
        except ValueError as err:
            raise _DeviceError(0x07) from err
        now = self._clock()
        frame_number = int((now - self._t0) * self.camera_rate_hz)
        if self._last_frame is not None and self._last_frame[:2] == (frame_number, option):
            return self._last_frame[2], 0  # asked again within one camera frame: the same frame
        tools = [self._tool(handle, entry, now, frame_number, option)
                 for handle, entry in sorted(self.handles.items()) if entry.marker is not None]
        self._last_frame = (frame_number, option, tools)
        self.counters.frames_served += 1
        return tools, 0

    def _tool(self, handle: str, entry: _Handle, now: float, frame_number: int, option: int) -> dict:
        if not entry.enabled:
            return {"handle": handle, "disabled": True}
        marker = entry.marker
        status = entry.port_status
        tool = {"handle": handle, "port_status": status, "frame_number": frame_number}
        T = None if self._occluded(marker.name, now) else marker.pose()
        if T is None:
            return {**tool, "missing": True}
        T = self._noisy(T)
        volume = self.volume.status(T[:3, 3])
        tool["port_status"] = status | volume
        if volume & PortStatus.OUT_OF_VOLUME and not option & protocol.REPLY_ALL_TRANSFORMS:
            return {**tool, "missing": True}
        q = quat_xyzw(T[:3, :3].tolist(), canonical=False)  # x y z w, as scipy's from_matrix
        rms_mm = abs(self._rng.normal(0.0, 0.1)) + self.faults.noise_m * 1e3
        return {**tool, "q_wxyz": [q[3], q[0], q[1], q[2]], "t_mm": T[:3, 3] * 1e3, "rms_mm": rms_mm}

    def _occluded(self, name: str, now: float) -> bool:
        rate = self.faults.occlusion_rate_hz
        if rate > 0 and self._rng.random() < rate / self.camera_rate_hz:
            until = now + self.faults.occlusion_s
            self._occluded_until[name] = max(self._occluded_until.get(name, 0.0), until)
        return now < self._occluded_until.get(name, 0.0)

    def _noisy(self, T: np.ndarray) -> np.ndarray:
        f = self.faults
        if f.noise_m <= 0 and f.noise_rad <= 0:
            return T
        out = T.copy()
        out[:3, :3] = Rotation.from_rotvec(self._rng.normal(0.0, f.noise_rad, 3)).as_matrix() @ T[:3, :3]
        out[:3, 3] += self._rng.normal(0.0, f.noise_m, 3)
        return out


class _DeviceError(Exception):
    def __init__(self, code: int) -> None:
        super().__init__(f"ERROR{code:02X}")
        self.code = code


def _error(code: int) -> bytes:
    return protocol.encode_reply(f"ERROR{code:02X}")


def _corrupt(reply: bytes) -> bytes:
    """The same reply with its CRC changed (ASCII: the 4 hex digits; BX: the body CRC)."""
    if reply.startswith(protocol.BX_START):
        return reply[:-2] + bytes([reply[-2] ^ 0x5A, reply[-1]])
    crc = int(reply[-5:-1], 16) ^ 0x1234
    return reply[:-5] + f"{crc:04X}".encode() + protocol.CR
