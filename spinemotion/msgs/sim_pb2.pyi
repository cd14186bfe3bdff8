from spinemotion.msgs import common_pb2 as _common_pb2
from google.protobuf.internal import containers as _containers
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class SimProbeState(_message.Message):
    __slots__ = ("stamp_ns", "T_R_F", "contact_force", "in_contact", "joint_position")
    STAMP_NS_FIELD_NUMBER: _ClassVar[int]
    T_R_F_FIELD_NUMBER: _ClassVar[int]
    CONTACT_FORCE_FIELD_NUMBER: _ClassVar[int]
    IN_CONTACT_FIELD_NUMBER: _ClassVar[int]
    JOINT_POSITION_FIELD_NUMBER: _ClassVar[int]
    stamp_ns: int
    T_R_F: _common_pb2.Pose
    contact_force: _common_pb2.Vector3
    in_contact: bool
    joint_position: _containers.RepeatedScalarFieldContainer[float]
    def __init__(self, stamp_ns: _Optional[int] = ..., T_R_F: _Optional[_Union[_common_pb2.Pose, _Mapping]] = ..., contact_force: _Optional[_Union[_common_pb2.Vector3, _Mapping]] = ..., in_contact: _Optional[bool] = ..., joint_position: _Optional[_Iterable[float]] = ...) -> None: ...

class SimPhantomState(_message.Message):
    __slots__ = ("stamp_ns", "anatomy", "seed", "direction", "fraction", "time_s")
    STAMP_NS_FIELD_NUMBER: _ClassVar[int]
    ANATOMY_FIELD_NUMBER: _ClassVar[int]
    SEED_FIELD_NUMBER: _ClassVar[int]
    DIRECTION_FIELD_NUMBER: _ClassVar[int]
    FRACTION_FIELD_NUMBER: _ClassVar[int]
    TIME_S_FIELD_NUMBER: _ClassVar[int]
    stamp_ns: int
    anatomy: str
    seed: int
    direction: str
    fraction: float
    time_s: float
    def __init__(self, stamp_ns: _Optional[int] = ..., anatomy: _Optional[str] = ..., seed: _Optional[int] = ..., direction: _Optional[str] = ..., fraction: _Optional[float] = ..., time_s: _Optional[float] = ...) -> None: ...

class SimBendRequest(_message.Message):
    __slots__ = ("stamp_ns", "direction", "fraction", "duration_s", "oscillate", "period_s")
    STAMP_NS_FIELD_NUMBER: _ClassVar[int]
    DIRECTION_FIELD_NUMBER: _ClassVar[int]
    FRACTION_FIELD_NUMBER: _ClassVar[int]
    DURATION_S_FIELD_NUMBER: _ClassVar[int]
    OSCILLATE_FIELD_NUMBER: _ClassVar[int]
    PERIOD_S_FIELD_NUMBER: _ClassVar[int]
    stamp_ns: int
    direction: str
    fraction: float
    duration_s: float
    oscillate: bool
    period_s: float
    def __init__(self, stamp_ns: _Optional[int] = ..., direction: _Optional[str] = ..., fraction: _Optional[float] = ..., duration_s: _Optional[float] = ..., oscillate: _Optional[bool] = ..., period_s: _Optional[float] = ...) -> None: ...
