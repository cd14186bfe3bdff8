from spinemotion.msgs import common_pb2 as _common_pb2
from google.protobuf.internal import containers as _containers
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Iterable as _Iterable, Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class BendState(_message.Message):
    __slots__ = ("stamp_ns", "direction", "s", "s_rate", "variance", "displacement", "frame_counter")
    STAMP_NS_FIELD_NUMBER: _ClassVar[int]
    DIRECTION_FIELD_NUMBER: _ClassVar[int]
    S_FIELD_NUMBER: _ClassVar[int]
    S_RATE_FIELD_NUMBER: _ClassVar[int]
    VARIANCE_FIELD_NUMBER: _ClassVar[int]
    DISPLACEMENT_FIELD_NUMBER: _ClassVar[int]
    FRAME_COUNTER_FIELD_NUMBER: _ClassVar[int]
    stamp_ns: int
    direction: str
    s: float
    s_rate: float
    variance: float
    displacement: float
    frame_counter: int
    def __init__(self, stamp_ns: _Optional[int] = ..., direction: _Optional[str] = ..., s: _Optional[float] = ..., s_rate: _Optional[float] = ..., variance: _Optional[float] = ..., displacement: _Optional[float] = ..., frame_counter: _Optional[int] = ...) -> None: ...

class VertebraPose(_message.Message):
    __slots__ = ("level", "T_C_L")
    LEVEL_FIELD_NUMBER: _ClassVar[int]
    T_C_L_FIELD_NUMBER: _ClassVar[int]
    level: str
    T_C_L: _common_pb2.Pose
    def __init__(self, level: _Optional[str] = ..., T_C_L: _Optional[_Union[_common_pb2.Pose, _Mapping]] = ...) -> None: ...

class VertebraPoses(_message.Message):
    __slots__ = ("stamp_ns", "published_ns", "frame_id", "vertebrae", "s", "direction", "received_ns")
    STAMP_NS_FIELD_NUMBER: _ClassVar[int]
    PUBLISHED_NS_FIELD_NUMBER: _ClassVar[int]
    FRAME_ID_FIELD_NUMBER: _ClassVar[int]
    VERTEBRAE_FIELD_NUMBER: _ClassVar[int]
    S_FIELD_NUMBER: _ClassVar[int]
    DIRECTION_FIELD_NUMBER: _ClassVar[int]
    RECEIVED_NS_FIELD_NUMBER: _ClassVar[int]
    stamp_ns: int
    published_ns: int
    frame_id: str
    vertebrae: _containers.RepeatedCompositeFieldContainer[VertebraPose]
    s: float
    direction: str
    received_ns: int
    def __init__(self, stamp_ns: _Optional[int] = ..., published_ns: _Optional[int] = ..., frame_id: _Optional[str] = ..., vertebrae: _Optional[_Iterable[_Union[VertebraPose, _Mapping]]] = ..., s: _Optional[float] = ..., direction: _Optional[str] = ..., received_ns: _Optional[int] = ...) -> None: ...

class ScanState(_message.Message):
    __slots__ = ("stamp_ns", "step", "status", "progress", "overall_progress", "direction", "warnings", "trip_reason", "message")
    STAMP_NS_FIELD_NUMBER: _ClassVar[int]
    STEP_FIELD_NUMBER: _ClassVar[int]
    STATUS_FIELD_NUMBER: _ClassVar[int]
    PROGRESS_FIELD_NUMBER: _ClassVar[int]
    OVERALL_PROGRESS_FIELD_NUMBER: _ClassVar[int]
    DIRECTION_FIELD_NUMBER: _ClassVar[int]
    WARNINGS_FIELD_NUMBER: _ClassVar[int]
    TRIP_REASON_FIELD_NUMBER: _ClassVar[int]
    MESSAGE_FIELD_NUMBER: _ClassVar[int]
    stamp_ns: int
    step: str
    status: str
    progress: float
    overall_progress: float
    direction: str
    warnings: _containers.RepeatedScalarFieldContainer[str]
    trip_reason: str
    message: str
    def __init__(self, stamp_ns: _Optional[int] = ..., step: _Optional[str] = ..., status: _Optional[str] = ..., progress: _Optional[float] = ..., overall_progress: _Optional[float] = ..., direction: _Optional[str] = ..., warnings: _Optional[_Iterable[str]] = ..., trip_reason: _Optional[str] = ..., message: _Optional[str] = ...) -> None: ...

class TrackingModelRequest(_message.Message):
    __slots__ = ("stamp_ns", "model_dir", "registration")
    STAMP_NS_FIELD_NUMBER: _ClassVar[int]
    MODEL_DIR_FIELD_NUMBER: _ClassVar[int]
    REGISTRATION_FIELD_NUMBER: _ClassVar[int]
    stamp_ns: int
    model_dir: str
    registration: str
    def __init__(self, stamp_ns: _Optional[int] = ..., model_dir: _Optional[str] = ..., registration: _Optional[str] = ...) -> None: ...
