from spinemotion.msgs import common_pb2 as _common_pb2
from google.protobuf.internal import containers as _containers
from google.protobuf.internal import enum_type_wrapper as _enum_type_wrapper
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class ToolStatus(int, metaclass=_enum_type_wrapper.EnumTypeWrapper):
    __slots__ = ()
    TOOL_OK: _ClassVar[ToolStatus]
    TOOL_MISSING: _ClassVar[ToolStatus]
    TOOL_DISABLED: _ClassVar[ToolStatus]
    TOOL_OUT_OF_VOLUME: _ClassVar[ToolStatus]
    TOOL_PARTIALLY_OUT_OF_VOLUME: _ClassVar[ToolStatus]
TOOL_OK: ToolStatus
TOOL_MISSING: ToolStatus
TOOL_DISABLED: ToolStatus
TOOL_OUT_OF_VOLUME: ToolStatus
TOOL_PARTIALLY_OUT_OF_VOLUME: ToolStatus

class Wrench(_message.Message):
    __slots__ = ("stamp_ns", "device_counter", "frame_id", "force", "torque", "status", "valid")
    STAMP_NS_FIELD_NUMBER: _ClassVar[int]
    DEVICE_COUNTER_FIELD_NUMBER: _ClassVar[int]
    FRAME_ID_FIELD_NUMBER: _ClassVar[int]
    FORCE_FIELD_NUMBER: _ClassVar[int]
    TORQUE_FIELD_NUMBER: _ClassVar[int]
    STATUS_FIELD_NUMBER: _ClassVar[int]
    VALID_FIELD_NUMBER: _ClassVar[int]
    stamp_ns: int
    device_counter: int
    frame_id: str
    force: _common_pb2.Vector3
    torque: _common_pb2.Vector3
    status: int
    valid: bool
    def __init__(self, stamp_ns: _Optional[int] = ..., device_counter: _Optional[int] = ..., frame_id: _Optional[str] = ..., force: _Optional[_Union[_common_pb2.Vector3, _Mapping]] = ..., torque: _Optional[_Union[_common_pb2.Vector3, _Mapping]] = ..., status: _Optional[int] = ..., valid: _Optional[bool] = ...) -> None: ...

class ToolPose(_message.Message):
    __slots__ = ("name", "handle", "T_O_T", "status", "rms_error", "port_status")
    NAME_FIELD_NUMBER: _ClassVar[int]
    HANDLE_FIELD_NUMBER: _ClassVar[int]
    T_O_T_FIELD_NUMBER: _ClassVar[int]
    STATUS_FIELD_NUMBER: _ClassVar[int]
    RMS_ERROR_FIELD_NUMBER: _ClassVar[int]
    PORT_STATUS_FIELD_NUMBER: _ClassVar[int]
    name: str
    handle: str
    T_O_T: _common_pb2.Pose
    status: ToolStatus
    rms_error: float
    port_status: int
    def __init__(self, name: _Optional[str] = ..., handle: _Optional[str] = ..., T_O_T: _Optional[_Union[_common_pb2.Pose, _Mapping]] = ..., status: _Optional[_Union[ToolStatus, str]] = ..., rms_error: _Optional[float] = ..., port_status: _Optional[int] = ...) -> None: ...

class TrackerTools(_message.Message):
    __slots__ = ("stamp_ns", "frame_number", "tools", "system_status")
    STAMP_NS_FIELD_NUMBER: _ClassVar[int]
    FRAME_NUMBER_FIELD_NUMBER: _ClassVar[int]
    TOOLS_FIELD_NUMBER: _ClassVar[int]
    SYSTEM_STATUS_FIELD_NUMBER: _ClassVar[int]
    stamp_ns: int
    frame_number: int
    tools: _containers.RepeatedCompositeFieldContainer[ToolPose]
    system_status: int
    def __init__(self, stamp_ns: _Optional[int] = ..., frame_number: _Optional[int] = ..., tools: _Optional[_Iterable[_Union[ToolPose, _Mapping]]] = ..., system_status: _Optional[int] = ...) -> None: ...

class UsFrame(_message.Message):
    __slots__ = ("stamp_ns", "frame_counter", "device_stamp_ns", "width", "height", "spacing_x", "spacing_y", "data", "dropped", "source", "published_ns")
    STAMP_NS_FIELD_NUMBER: _ClassVar[int]
    FRAME_COUNTER_FIELD_NUMBER: _ClassVar[int]
    DEVICE_STAMP_NS_FIELD_NUMBER: _ClassVar[int]
    WIDTH_FIELD_NUMBER: _ClassVar[int]
    HEIGHT_FIELD_NUMBER: _ClassVar[int]
    SPACING_X_FIELD_NUMBER: _ClassVar[int]
    SPACING_Y_FIELD_NUMBER: _ClassVar[int]
    DATA_FIELD_NUMBER: _ClassVar[int]
    DROPPED_FIELD_NUMBER: _ClassVar[int]
    SOURCE_FIELD_NUMBER: _ClassVar[int]
    PUBLISHED_NS_FIELD_NUMBER: _ClassVar[int]
    stamp_ns: int
    frame_counter: int
    device_stamp_ns: int
    width: int
    height: int
    spacing_x: float
    spacing_y: float
    data: bytes
    dropped: int
    source: str
    published_ns: int
    def __init__(self, stamp_ns: _Optional[int] = ..., frame_counter: _Optional[int] = ..., device_stamp_ns: _Optional[int] = ..., width: _Optional[int] = ..., height: _Optional[int] = ..., spacing_x: _Optional[float] = ..., spacing_y: _Optional[float] = ..., data: _Optional[bytes] = ..., dropped: _Optional[int] = ..., source: _Optional[str] = ..., published_ns: _Optional[int] = ...) -> None: ...

class BoneMask(_message.Message):
    __slots__ = ("stamp_ns", "frame_counter", "width", "height", "spacing_x", "spacing_y", "labels", "method", "latency_s")
    STAMP_NS_FIELD_NUMBER: _ClassVar[int]
    FRAME_COUNTER_FIELD_NUMBER: _ClassVar[int]
    WIDTH_FIELD_NUMBER: _ClassVar[int]
    HEIGHT_FIELD_NUMBER: _ClassVar[int]
    SPACING_X_FIELD_NUMBER: _ClassVar[int]
    SPACING_Y_FIELD_NUMBER: _ClassVar[int]
    LABELS_FIELD_NUMBER: _ClassVar[int]
    METHOD_FIELD_NUMBER: _ClassVar[int]
    LATENCY_S_FIELD_NUMBER: _ClassVar[int]
    stamp_ns: int
    frame_counter: int
    width: int
    height: int
    spacing_x: float
    spacing_y: float
    labels: bytes
    method: str
    latency_s: float
    def __init__(self, stamp_ns: _Optional[int] = ..., frame_counter: _Optional[int] = ..., width: _Optional[int] = ..., height: _Optional[int] = ..., spacing_x: _Optional[float] = ..., spacing_y: _Optional[float] = ..., labels: _Optional[bytes] = ..., method: _Optional[str] = ..., latency_s: _Optional[float] = ...) -> None: ...
