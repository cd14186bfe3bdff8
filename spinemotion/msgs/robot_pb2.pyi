from spinemotion.msgs import common_pb2 as _common_pb2
from google.protobuf.internal import containers as _containers
from google.protobuf.internal import enum_type_wrapper as _enum_type_wrapper
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class FriSessionState(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    FRI_IDLE: _ClassVar[FriSessionState]
    FRI_MONITORING_WAIT: _ClassVar[FriSessionState]
    FRI_MONITORING_READY: _ClassVar[FriSessionState]
    FRI_COMMANDING_WAIT: _ClassVar[FriSessionState]
    FRI_COMMANDING_ACTIVE: _ClassVar[FriSessionState]

class FriQuality(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    FRI_POOR: _ClassVar[FriQuality]
    FRI_FAIR: _ClassVar[FriQuality]
    FRI_GOOD: _ClassVar[FriQuality]
    FRI_EXCELLENT: _ClassVar[FriQuality]
FRI_IDLE: FriSessionState
FRI_MONITORING_WAIT: FriSessionState
FRI_MONITORING_READY: FriSessionState
FRI_COMMANDING_WAIT: FriSessionState
FRI_COMMANDING_ACTIVE: FriSessionState
FRI_POOR: FriQuality
FRI_FAIR: FriQuality
FRI_GOOD: FriQuality
FRI_EXCELLENT: FriQuality

class RobotState(_message.Message):
    __slots__ = ("stamp_ns", "controller_stamp_ns", "sequence", "joint_position", "commanded_joint_position", "joint_torque", "external_torque", "T_R_F", "probe_force", "session_state", "quality", "controller", "late_replies", "lost_packets")
    STAMP_NS_FIELD_NUMBER: _ClassVar[int]
    CONTROLLER_STAMP_NS_FIELD_NUMBER: _ClassVar[int]
    SEQUENCE_FIELD_NUMBER: _ClassVar[int]
    JOINT_POSITION_FIELD_NUMBER: _ClassVar[int]
    COMMANDED_JOINT_POSITION_FIELD_NUMBER: _ClassVar[int]
    JOINT_TORQUE_FIELD_NUMBER: _ClassVar[int]
    EXTERNAL_TORQUE_FIELD_NUMBER: _ClassVar[int]
    T_R_F_FIELD_NUMBER: _ClassVar[int]
    PROBE_FORCE_FIELD_NUMBER: _ClassVar[int]
    SESSION_STATE_FIELD_NUMBER: _ClassVar[int]
    QUALITY_FIELD_NUMBER: _ClassVar[int]
    CONTROLLER_FIELD_NUMBER: _ClassVar[int]
    LATE_REPLIES_FIELD_NUMBER: _ClassVar[int]
    LOST_PACKETS_FIELD_NUMBER: _ClassVar[int]
    stamp_ns: int
    controller_stamp_ns: int
    sequence: int
    joint_position: _containers.RepeatedScalarFieldContainer[float]
    commanded_joint_position: _containers.RepeatedScalarFieldContainer[float]
    joint_torque: _containers.RepeatedScalarFieldContainer[float]
    external_torque: _containers.RepeatedScalarFieldContainer[float]
    T_R_F: _common_pb2.Pose
    probe_force: _common_pb2.Vector3
    session_state: FriSessionState
    quality: FriQuality
    controller: str
    late_replies: int
    lost_packets: int
    def __init__(self, stamp_ns: _Optional[int] = ..., controller_stamp_ns: _Optional[int] = ..., sequence: _Optional[int] = ..., joint_position: _Optional[_Iterable[float]] = ..., commanded_joint_position: _Optional[_Iterable[float]] = ..., joint_torque: _Optional[_Iterable[float]] = ..., external_torque: _Optional[_Iterable[float]] = ..., T_R_F: _Optional[_Union[_common_pb2.Pose, _Mapping]] = ..., probe_force: _Optional[_Union[_common_pb2.Vector3, _Mapping]] = ..., session_state: _Optional[_Union[FriSessionState, str]] = ..., quality: _Optional[_Union[FriQuality, str]] = ..., controller: _Optional[str] = ..., late_replies: _Optional[int] = ..., lost_packets: _Optional[int] = ...) -> None: ...

class JointTarget(_message.Message):
    __slots__ = ("position",)
    POSITION_FIELD_NUMBER: _ClassVar[int]
    position: _containers.RepeatedScalarFieldContainer[float]
    def __init__(self, position: _Optional[_Iterable[float]] = ...) -> None: ...

class MoveToRequest(_message.Message):
    __slots__ = ("stamp_ns", "joints", "flange", "velocity_scale", "wait")
    STAMP_NS_FIELD_NUMBER: _ClassVar[int]
    JOINTS_FIELD_NUMBER: _ClassVar[int]
    FLANGE_FIELD_NUMBER: _ClassVar[int]
    VELOCITY_SCALE_FIELD_NUMBER: _ClassVar[int]
    WAIT_FIELD_NUMBER: _ClassVar[int]
    stamp_ns: int
    joints: JointTarget
    flange: _common_pb2.Pose
    velocity_scale: float
    wait: bool
    def __init__(self, stamp_ns: _Optional[int] = ..., joints: _Optional[_Union[JointTarget, _Mapping]] = ..., flange: _Optional[_Union[_common_pb2.Pose, _Mapping]] = ..., velocity_scale: _Optional[float] = ..., wait: _Optional[bool] = ...) -> None: ...

class SweepRequest(_message.Message):
    __slots__ = ("stamp_ns", "start", "end", "speed", "contact_force", "wait")
    STAMP_NS_FIELD_NUMBER: _ClassVar[int]
    START_FIELD_NUMBER: _ClassVar[int]
    END_FIELD_NUMBER: _ClassVar[int]
    SPEED_FIELD_NUMBER: _ClassVar[int]
    CONTACT_FORCE_FIELD_NUMBER: _ClassVar[int]
    WAIT_FIELD_NUMBER: _ClassVar[int]
    stamp_ns: int
    start: _common_pb2.Pose
    end: _common_pb2.Pose
    speed: float
    contact_force: float
    wait: bool
    def __init__(self, stamp_ns: _Optional[int] = ..., start: _Optional[_Union[_common_pb2.Pose, _Mapping]] = ..., end: _Optional[_Union[_common_pb2.Pose, _Mapping]] = ..., speed: _Optional[float] = ..., contact_force: _Optional[float] = ..., wait: _Optional[bool] = ...) -> None: ...

class SimpleRequest(_message.Message):
    __slots__ = ("stamp_ns", "reason")
    STAMP_NS_FIELD_NUMBER: _ClassVar[int]
    REASON_FIELD_NUMBER: _ClassVar[int]
    stamp_ns: int
    reason: str
    def __init__(self, stamp_ns: _Optional[int] = ..., reason: _Optional[str] = ...) -> None: ...

class CommandReply(_message.Message):
    __slots__ = ("stamp_ns", "accepted", "reason", "command_id", "done")
    STAMP_NS_FIELD_NUMBER: _ClassVar[int]
    ACCEPTED_FIELD_NUMBER: _ClassVar[int]
    REASON_FIELD_NUMBER: _ClassVar[int]
    COMMAND_ID_FIELD_NUMBER: _ClassVar[int]
    DONE_FIELD_NUMBER: _ClassVar[int]
    stamp_ns: int
    accepted: bool
    reason: str
    command_id: int
    done: bool
    def __init__(self, stamp_ns: _Optional[int] = ..., accepted: _Optional[bool] = ..., reason: _Optional[str] = ..., command_id: _Optional[int] = ..., done: _Optional[bool] = ...) -> None: ...
