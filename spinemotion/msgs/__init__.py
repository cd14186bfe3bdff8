"""Protobuf messages of every stream (generated code committed; `make proto` regenerates it).

`MESSAGE_TYPES` maps a full protobuf name ("spinemotion.msgs.RobotState", "foxglove.RawImage") to
its class, so that a recorder or monitor can decode any payload whose schema name it is told.
"""

from __future__ import annotations

from google.protobuf import descriptor_pb2
from google.protobuf.descriptor import FileDescriptor
from google.protobuf.message import Message

from spinemotion.msgs.common_pb2 import Pose, Quaternion, Vector3
from spinemotion.msgs.devices_pb2 import BoneMask, ToolPose, ToolStatus, TrackerTools, UsFrame, Wrench
from spinemotion.msgs.fusion_pb2 import (
    BendState,
    ScanState,
    TrackingModelRequest,
    VertebraPose,
    VertebraPoses,
)
from spinemotion.msgs.node_pb2 import NodeHealth
from spinemotion.msgs.perception_pb2 import RegionMotion
from spinemotion.msgs.robot_pb2 import (
    CommandReply,
    FriQuality,
    FriSessionState,
    JointTarget,
    MoveToRequest,
    RobotState,
    SimpleRequest,
    SweepRequest,
)
from spinemotion.msgs.sim_pb2 import SimBendRequest, SimPhantomState, SimProbeState

__all__ = [
    "MESSAGE_TYPES",
    "BendState",
    "BoneMask",
    "CommandReply",
    "FriQuality",
    "FriSessionState",
    "JointTarget",
    "MoveToRequest",
    "NodeHealth",
    "Pose",
    "Quaternion",
    "RegionMotion",
    "RobotState",
    "ScanState",
    "SimBendRequest",
    "SimPhantomState",
    "SimProbeState",
    "SimpleRequest",
    "SweepRequest",
    "ToolPose",
    "ToolStatus",
    "TrackerTools",
    "TrackingModelRequest",
    "UsFrame",
    "Vector3",
    "VertebraPose",
    "VertebraPoses",
    "Wrench",
    "descriptor_set",
    "message_type",
]


def _foxglove_types() -> dict[str, type[Message]]:
    from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
    from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud
    from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
    from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate

    return {cls.DESCRIPTOR.full_name: cls for cls in (RawImage, FrameTransforms, PointCloud, SceneUpdate)}


_OWN = (
    RobotState, MoveToRequest, SweepRequest, SimpleRequest, CommandReply, JointTarget,
    Wrench, TrackerTools, UsFrame, BoneMask, BendState, VertebraPoses, ScanState, NodeHealth,
    SimProbeState, SimPhantomState, SimBendRequest, RegionMotion, TrackingModelRequest,
)
MESSAGE_TYPES: dict[str, type[Message]] = {cls.DESCRIPTOR.full_name: cls for cls in _OWN}
MESSAGE_TYPES.update(_foxglove_types())


def message_type(full_name: str) -> type[Message]:
    """The message class of a full protobuf name; KeyError names the unknown schema."""
    try:
        return MESSAGE_TYPES[full_name]
    except KeyError:
        raise KeyError(f"unknown message schema {full_name!r}") from None


def descriptor_set(full_name: str) -> bytes:
    """The FileDescriptorSet of a message and every file it imports (MCAP's and Foxglove's schema data)."""
    fds = descriptor_pb2.FileDescriptorSet()
    seen: set[str] = set()

    def add(fd: FileDescriptor) -> None:
        if fd.name not in seen:
            seen.add(fd.name)
            for dep in fd.dependencies:
                add(dep)
            fd.CopyToProto(fds.file.add())

    add(message_type(full_name).DESCRIPTOR.file)
    return fds.SerializeToString()
