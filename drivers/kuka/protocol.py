"""FRI wire format: pure encode/decode of the controller's monitoring and the client's command messages.

Both sides live here (the client decodes monitoring and encodes commands; the emulator in
`spinemotion.mock_hw.kuka` does the opposite) so that one tested codec defines the format. The codecs
hold one preallocated protobuf message each and fill caller-owned numpy arrays in place, because the
1 kHz loop must not build new objects per cycle. Field tags follow DESIGN.md ("Protocol facts"); the
generated `fri_pb2` keeps joint values unpacked (proto2 default), as the controller's nanopb expects.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field
from enum import IntEnum

import numpy as np
from google.protobuf.message import DecodeError, EncodeError
from google.protobuf.unknown_fields import UnknownFieldSet

from spinemotion.drivers.kuka import fri_pb2
from spinemotion.errors import ProtocolError

MONITORING_MESSAGE_ID = 0x245142
COMMAND_MESSAGE_ID = 0x34001
MAX_MESSAGE_BYTES = 1500  # both directions must fit one Ethernet frame
DEFAULT_PORT = 30200
N_JOINTS = 7
UINT32 = 1 << 32


class SessionState(IntEnum):
    IDLE = 0
    MONITORING_WAIT = 1
    MONITORING_READY = 2
    COMMANDING_WAIT = 3
    COMMANDING_ACTIVE = 4


class Quality(IntEnum):
    POOR = 0
    FAIR = 1
    GOOD = 2
    EXCELLENT = 3


class SafetyState(IntEnum):
    NORMAL_OPERATION = 0
    SAFETY_STOP_LEVEL_0 = 1
    SAFETY_STOP_LEVEL_1 = 2
    SAFETY_STOP_LEVEL_2 = 3


class DriveState(IntEnum):
    OFF = 0
    TRANSITIONING = 1
    ACTIVE = 2


class OperationMode(IntEnum):
    TEST_MODE_1 = 0
    TEST_MODE_2 = 1
    AUTOMATIC_MODE = 2


class ControlMode(IntEnum):
    POSITION = 0
    CART_IMP = 1
    JOINT_IMP = 2
    NO_CONTROL = 3


class ClientCommandMode(IntEnum):
    NO = 0
    JOINT_POSITION = 1
    WRENCH = 2
    TORQUE = 3


class OverlayType(IntEnum):
    NO_OVERLAY = 0
    JOINT = 1
    CARTESIAN = 2


def _zeros(n: int) -> np.ndarray:
    return np.zeros(n)


@dataclass(slots=True)
class MonitoringSample:
    """One decoded monitoring message, reused every cycle (arrays are overwritten in place)."""

    n_joints: int = N_JOINTS
    stamp_ns: int = 0                 # host realtime clock at decode
    controller_time_ns: int = 0       # the controller's own timestamp
    sequence: int = 0
    reflected_sequence: int = 0
    session_state: int = SessionState.IDLE
    quality: int = Quality.POOR
    send_period_s: float = 0.0
    receive_multiplier: int = 1
    safety_state: int = SafetyState.NORMAL_OPERATION
    operation_mode: int = OperationMode.AUTOMATIC_MODE
    control_mode: int = ControlMode.POSITION
    drives_active: bool = False
    client_command_mode: int = ClientCommandMode.NO
    overlay_type: int = OverlayType.NO_OVERLAY
    tracking_performance: float = 0.0
    has_ipo: bool = False
    q_measured: np.ndarray = field(default_factory=lambda: _zeros(N_JOINTS))
    tau_measured: np.ndarray = field(default_factory=lambda: _zeros(N_JOINTS))
    q_commanded: np.ndarray = field(default_factory=lambda: _zeros(N_JOINTS))
    tau_commanded: np.ndarray = field(default_factory=lambda: _zeros(N_JOINTS))
    tau_external: np.ndarray = field(default_factory=lambda: _zeros(N_JOINTS))
    q_ipo: np.ndarray = field(default_factory=lambda: _zeros(N_JOINTS))

    @classmethod
    def for_joints(cls, n_joints: int) -> MonitoringSample:
        sample = cls(n_joints=n_joints)
        for name in ("q_measured", "tau_measured", "q_commanded", "tau_commanded", "tau_external", "q_ipo"):
            setattr(sample, name, _zeros(n_joints))
        return sample

    def copy(self) -> MonitoringSample:
        out = MonitoringSample.for_joints(self.n_joints)
        for name in self.__slots__:  # type: ignore[attr-defined]
            value = getattr(self, name)
            setattr(out, name, value.copy() if isinstance(value, np.ndarray) else value)
        return out


@dataclass(slots=True)
class CommandSample:
    """One decoded command message (the emulator's view of what the client asked for)."""

    sequence: int = 0
    reflected_sequence: int = 0
    q: np.ndarray | None = None
    torque: np.ndarray | None = None
    wrench: np.ndarray | None = None


def _fill(target: np.ndarray, values: object, what: str) -> None:
    values = list(values)  # type: ignore[call-overload]  # via a list: twice as fast as numpy's sequence path
    if len(values) != target.shape[0]:
        raise ProtocolError(f"FRI {what}: {len(values)} values, expected {target.shape[0]}")
    if not math.isfinite(sum(values)):  # a NaN or inf anywhere makes the sum one; cheap at 1 kHz
        raise ProtocolError(f"FRI {what}: non-finite value")
    target[:] = values


def _enum_fields(*messages: str) -> tuple[tuple[str, dict[int, str]], ...]:
    return tuple((name, {f.number: f.name for f in getattr(fri_pb2, cls).DESCRIPTOR.fields if f.enum_type})
                 for name, cls in (m.split(":") for m in messages))


_ENUM_FIELDS = _enum_fields("robotInfo:RobotInfo", "connectionInfo:ConnectionInfo", "ipoData:MessageIpoData")


def _check_enums(msg: fri_pb2.FRIMonitoringMessage) -> None:
    """proto2 parks an enum value it does not know among the unknown fields and reads the field's
    default instead (safetyState 9 would read NORMAL_OPERATION): such a message is refused."""
    for name, enum_tags in _ENUM_FIELDS:
        for unknown in UnknownFieldSet(getattr(msg, name)):
            if unknown.field_number in enum_tags:
                raise ProtocolError(
                    f"FRI {name}.{enum_tags[unknown.field_number]}: unknown value {unknown.data}")


def _stamp_to_ns(sec: int, nanosec: int) -> int:
    return sec * 1_000_000_000 + nanosec


class MonitoringDecoder:
    """Client side: bytes of an FRIMonitoringMessage → a reused MonitoringSample.

    Each datagram is parsed into a fresh protobuf message, never into a reused one: under the upb
    backend, Clear() + ParseFromString on the same message keeps every parse's sub-messages in that
    message's arena until the message dies (about 0.9 kB per datagram here, the robot node's
    11 MB/min in the soak). A fresh message frees its arena when dropped, and parses no slower.
    """

    def __init__(self, n_joints: int = N_JOINTS) -> None:
        self.n_joints = n_joints

    def decode(self, data: bytes, out: MonitoringSample, stamp_ns: int | None = None) -> MonitoringSample:
        """Parses `data` into `out`; raises ProtocolError naming the field that is wrong."""
        if len(data) > MAX_MESSAGE_BYTES:
            raise ProtocolError(f"FRI monitoring message of {len(data)} bytes exceeds {MAX_MESSAGE_BYTES}")
        msg = fri_pb2.FRIMonitoringMessage()  # fresh per datagram (class docstring)
        try:
            msg.ParseFromString(data)
        except DecodeError as err:
            raise ProtocolError(f"FRI monitoring message does not parse ({len(data)} bytes): {err}") from err
        if not msg.IsInitialized():
            missing = ", ".join(msg.FindInitializationErrors())
            raise ProtocolError(f"FRI monitoring message lacks required fields: {missing}")
        _check_enums(msg)
        header = msg.header
        if header.messageIdentifier != MONITORING_MESSAGE_ID:
            raise ProtocolError(
                f"FRI message identifier 0x{header.messageIdentifier:x}, expected monitoring "
                f"0x{MONITORING_MESSAGE_ID:x}"
            )
        out.stamp_ns = time.time_ns() if stamp_ns is None else stamp_ns
        out.sequence = header.sequenceCounter
        out.reflected_sequence = header.reflectedSequenceCounter
        info = msg.connectionInfo
        out.session_state = info.sessionState
        out.quality = info.quality
        out.send_period_s = info.sendPeriod * 1e-3
        out.receive_multiplier = info.receiveMultiplier or 1
        robot = msg.robotInfo
        if robot.HasField("numberOfJoints") and robot.numberOfJoints != self.n_joints:
            raise ProtocolError(
                f"FRI robotInfo.numberOfJoints {robot.numberOfJoints}, expected {self.n_joints}")
        out.safety_state = robot.safetyState
        out.operation_mode = robot.operationMode
        out.control_mode = robot.controlMode
        drives = robot.driveState
        out.drives_active = len(drives) > 0 and all(d == DriveState.ACTIVE for d in drives)
        data_ = msg.monitorData
        _fill(out.q_measured, data_.measuredJointPosition.value, "measuredJointPosition")
        _fill(out.tau_measured, data_.measuredTorque.value, "measuredTorque")
        if data_.HasField("commandedJointPosition"):
            _fill(out.q_commanded, data_.commandedJointPosition.value, "commandedJointPosition")
        if data_.HasField("commandedTorque"):
            _fill(out.tau_commanded, data_.commandedTorque.value, "commandedTorque")
        if data_.HasField("externalTorque"):
            _fill(out.tau_external, data_.externalTorque.value, "externalTorque")
        if data_.HasField("timestamp"):
            out.controller_time_ns = _stamp_to_ns(data_.timestamp.sec, data_.timestamp.nanosec)
        ipo = msg.ipoData
        out.has_ipo = ipo.HasField("jointPosition")
        if out.has_ipo:
            _fill(out.q_ipo, ipo.jointPosition.value, "ipoData.jointPosition")
        out.client_command_mode = ipo.clientCommandMode
        out.overlay_type = ipo.overlayType
        out.tracking_performance = ipo.trackingPerformance
        return out


class CommandEncoder:
    """Client side: joint command → bytes of an FRICommandMessage (one reused protobuf message)."""

    def __init__(self, n_joints: int = N_JOINTS) -> None:
        self.n_joints = n_joints
        self._msg = fri_pb2.FRICommandMessage()
        self._msg.header.messageIdentifier = COMMAND_MESSAGE_ID

    def encode(
        self,
        sequence: int,
        reflected_sequence: int,
        q: np.ndarray,
        torque: np.ndarray | None = None,
        wrench: np.ndarray | None = None,
    ) -> bytes:
        """Every command carries a joint position (DESIGN.md); torque/wrench only in those modes."""
        msg = self._msg
        msg.header.sequenceCounter = sequence % UINT32
        msg.header.reflectedSequenceCounter = reflected_sequence % UINT32
        data = msg.commandData
        data.jointPosition.value[:] = q.tolist()
        if torque is not None:
            data.jointTorque.value[:] = torque.tolist()
        else:
            data.ClearField("jointTorque")
        if wrench is not None:
            data.cartesianWrenchFeedForward.element[:] = wrench.tolist()
        else:
            data.ClearField("cartesianWrenchFeedForward")
        return msg.SerializeToString()


class CommandDecoder:
    """Controller side (emulator): bytes of an FRICommandMessage → CommandSample."""

    def __init__(self, n_joints: int = N_JOINTS) -> None:
        self.n_joints = n_joints

    def decode(self, data: bytes) -> CommandSample:
        if len(data) > MAX_MESSAGE_BYTES:
            raise ProtocolError(f"FRI command message of {len(data)} bytes exceeds {MAX_MESSAGE_BYTES}")
        msg = fri_pb2.FRICommandMessage()  # fresh per datagram, as MonitoringDecoder says why
        try:
            msg.ParseFromString(data)
        except DecodeError as err:
            raise ProtocolError(f"FRI command message does not parse ({len(data)} bytes): {err}") from err
        if not msg.IsInitialized():
            missing = ", ".join(msg.FindInitializationErrors())
            raise ProtocolError(f"FRI command message lacks required fields: {missing}")
        if msg.header.messageIdentifier != COMMAND_MESSAGE_ID:
            raise ProtocolError(
                f"FRI message identifier 0x{msg.header.messageIdentifier:x}, expected command "
                f"0x{COMMAND_MESSAGE_ID:x}"
            )
        out = CommandSample(msg.header.sequenceCounter, msg.header.reflectedSequenceCounter)
        data_ = msg.commandData
        if data_.HasField("jointPosition"):
            out.q = self._array(data_.jointPosition.value, "commandData.jointPosition")
        if data_.HasField("jointTorque"):
            out.torque = self._array(data_.jointTorque.value, "commandData.jointTorque")
        if data_.HasField("cartesianWrenchFeedForward"):
            wrench = np.array(data_.cartesianWrenchFeedForward.element, dtype=float)
            if wrench.shape != (6,):
                raise ProtocolError(f"FRI cartesianWrenchFeedForward: {wrench.size} values, expected 6")
            if not np.all(np.isfinite(wrench)):
                raise ProtocolError("FRI cartesianWrenchFeedForward: non-finite value")
            out.wrench = wrench
        return out

    def _array(self, values: object, what: str) -> np.ndarray:
        arr = np.array(values, dtype=float)
        if arr.shape != (self.n_joints,):
            raise ProtocolError(f"FRI {what}: {arr.size} values, expected {self.n_joints}")
        if not np.all(np.isfinite(arr)):
            raise ProtocolError(f"FRI {what}: non-finite value")
        return arr


@dataclass(slots=True)
class MonitoringFields:
    """What the controller puts into one monitoring message (emulator side)."""

    sequence: int
    reflected_sequence: int
    session_state: int
    quality: int
    send_period_ms: int
    receive_multiplier: int
    safety_state: int
    operation_mode: int
    control_mode: int
    drive_state: int
    client_command_mode: int
    overlay_type: int
    tracking_performance: float
    q_measured: np.ndarray
    tau_measured: np.ndarray
    q_commanded: np.ndarray
    tau_commanded: np.ndarray
    tau_external: np.ndarray
    q_ipo: np.ndarray | None
    stamp_ns: int


class MonitoringEncoder:
    """Controller side (emulator): MonitoringFields → bytes of an FRIMonitoringMessage."""

    def __init__(self, n_joints: int = N_JOINTS) -> None:
        self.n_joints = n_joints
        self._msg = fri_pb2.FRIMonitoringMessage()
        self._msg.header.messageIdentifier = MONITORING_MESSAGE_ID
        self._msg.robotInfo.numberOfJoints = n_joints

    def encode(self, f: MonitoringFields) -> bytes:
        msg = self._msg
        msg.header.sequenceCounter = f.sequence % UINT32
        msg.header.reflectedSequenceCounter = f.reflected_sequence % UINT32
        info = msg.connectionInfo
        info.sessionState = f.session_state
        info.quality = f.quality
        info.sendPeriod = f.send_period_ms
        info.receiveMultiplier = f.receive_multiplier
        robot = msg.robotInfo
        robot.safetyState = f.safety_state
        robot.operationMode = f.operation_mode
        robot.controlMode = f.control_mode
        robot.driveState[:] = [f.drive_state] * self.n_joints
        data = msg.monitorData
        data.measuredJointPosition.value[:] = f.q_measured.tolist()
        data.measuredTorque.value[:] = f.tau_measured.tolist()
        data.commandedJointPosition.value[:] = f.q_commanded.tolist()
        data.commandedTorque.value[:] = f.tau_commanded.tolist()
        data.externalTorque.value[:] = f.tau_external.tolist()
        data.timestamp.sec = f.stamp_ns // 1_000_000_000
        data.timestamp.nanosec = f.stamp_ns % 1_000_000_000
        ipo = msg.ipoData
        if f.q_ipo is not None:
            ipo.jointPosition.value[:] = f.q_ipo.tolist()
        else:
            ipo.ClearField("jointPosition")
        ipo.clientCommandMode = f.client_command_mode
        ipo.overlayType = f.overlay_type
        ipo.trackingPerformance = f.tracking_performance
        try:
            out = msg.SerializeToString()
        except EncodeError as err:  # a required field unset: a bug in the caller, named here
            raise ProtocolError(f"FRI monitoring message incomplete: {err}") from err
        if len(out) > MAX_MESSAGE_BYTES:
            raise ProtocolError(f"FRI monitoring message of {len(out)} bytes exceeds {MAX_MESSAGE_BYTES}")
        return out


def sequence_gap(previous: int, current: int) -> int:
    """Messages between two sequence counters, across the uint32 wrap (1 when consecutive)."""
    return (current - previous) % UINT32
