"""Foxglove renderings of the project's own messages, for recordings and the Foxglove bridge.

The bus carries the project's messages (with stamps, spacing and counters that Foxglove's schemas
have no field for); Foxglove's panels need its own schemas. `companion(stream, payload)` turns a
payload of a stream that has a natural Foxglove view into that view, or returns None:
`us/frame` and `us/bone_mask` → RawImage (mono8), `fusion/vertebrae` → FrameTransforms (C → Lk),
`robot/state` → FrameTransforms (R → F).
"""

from __future__ import annotations

from collections.abc import Callable

from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from google.protobuf.message import Message
from google.protobuf.timestamp_pb2 import Timestamp

from spinemotion.msgs import BoneMask, Pose, RobotState, UsFrame, VertebraPoses

COMPANION_PREFIX = "foxglove"


def timestamp(stamp_ns: int) -> Timestamp:
    return Timestamp(seconds=stamp_ns // 1_000_000_000, nanos=stamp_ns % 1_000_000_000)


def _transform(stamp_ns: int, parent: str, child: str, pose: Pose) -> FrameTransform:
    tf = FrameTransform(timestamp=timestamp(stamp_ns), parent_frame_id=parent, child_frame_id=child)
    tf.translation.x, tf.translation.y, tf.translation.z = (
        pose.position.x, pose.position.y, pose.position.z)
    o = pose.orientation
    tf.rotation.x, tf.rotation.y, tf.rotation.z, tf.rotation.w = o.x, o.y, o.z, o.w
    return tf


def us_image(frame: UsFrame) -> RawImage:
    return RawImage(timestamp=timestamp(frame.stamp_ns), frame_id="U", width=frame.width,
                    height=frame.height, encoding="mono8", step=frame.width, data=frame.data)


_MASK_GREYS = bytes(min(255, 40 * v) for v in range(256))


def mask_image(mask: BoneMask) -> RawImage:
    """Labels scaled for the eye: vertebra k shows as 40·k grey, unassigned bone as white."""
    return RawImage(timestamp=timestamp(mask.stamp_ns), frame_id="U", width=mask.width,
                    height=mask.height, encoding="mono8", step=mask.width,
                    data=mask.labels.translate(_MASK_GREYS))


def vertebra_transforms(poses: VertebraPoses) -> FrameTransforms:
    return FrameTransforms(transforms=[
        _transform(poses.stamp_ns, poses.frame_id or "C", v.level, v.T_C_L) for v in poses.vertebrae
    ])


def flange_transform(state: RobotState) -> FrameTransforms:
    return FrameTransforms(transforms=[_transform(state.stamp_ns, "R", "F", state.T_R_F)])


_VIEWS: dict[str, tuple[type[Message], Callable[[Message], Message]]] = {
    "us/frame": (UsFrame, us_image),
    "us/bone_mask": (BoneMask, mask_image),
    "fusion/vertebrae": (VertebraPoses, vertebra_transforms),
    "robot/state": (RobotState, flange_transform),
}


def companion(stream: str, payload: bytes) -> Message | None:
    """The Foxglove view of one payload of `stream` (`<node>/<stream>`), or None if it has none."""
    view = _VIEWS.get(stream)
    if view is None:
        return None
    msg_type, convert = view
    return convert(msg_type.FromString(payload))
