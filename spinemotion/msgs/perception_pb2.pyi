from spinemotion.msgs import common_pb2 as _common_pb2
from google.protobuf import descriptor as _descriptor
from google.protobuf import message as _message
from collections.abc import Mapping as _Mapping
from typing import ClassVar as _ClassVar, Optional as _Optional, Union as _Union

DESCRIPTOR: _descriptor.FileDescriptor

class RegionMotion(_message.Message):
    __slots__ = ("stamp_ns", "frame_counter", "level", "step", "total", "pixels", "valid", "method", "latency_s", "received_ns", "published_ns")
    STAMP_NS_FIELD_NUMBER: _ClassVar[int]
    FRAME_COUNTER_FIELD_NUMBER: _ClassVar[int]
    LEVEL_FIELD_NUMBER: _ClassVar[int]
    STEP_FIELD_NUMBER: _ClassVar[int]
    TOTAL_FIELD_NUMBER: _ClassVar[int]
    PIXELS_FIELD_NUMBER: _ClassVar[int]
    VALID_FIELD_NUMBER: _ClassVar[int]
    METHOD_FIELD_NUMBER: _ClassVar[int]
    LATENCY_S_FIELD_NUMBER: _ClassVar[int]
    RECEIVED_NS_FIELD_NUMBER: _ClassVar[int]
    PUBLISHED_NS_FIELD_NUMBER: _ClassVar[int]
    stamp_ns: int
    frame_counter: int
    level: str
    step: _common_pb2.Vector3
    total: _common_pb2.Vector3
    pixels: int
    valid: bool
    method: str
    latency_s: float
    received_ns: int
    published_ns: int
    def __init__(self, stamp_ns: _Optional[int] = ..., frame_counter: _Optional[int] = ..., level: _Optional[str] = ..., step: _Optional[_Union[_common_pb2.Vector3, _Mapping]] = ..., total: _Optional[_Union[_common_pb2.Vector3, _Mapping]] = ..., pixels: _Optional[int] = ..., valid: _Optional[bool] = ..., method: _Optional[str] = ..., latency_s: _Optional[float] = ..., received_ns: _Optional[int] = ..., published_ns: _Optional[int] = ...) -> None: ...
