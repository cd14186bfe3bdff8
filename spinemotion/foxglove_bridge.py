"""`spinemotion node foxglove`: the rig's streams live in Foxglove, over a WebSocket on loopback.

Every bus stream is forwarded as it is (protobuf, with its schema) on a channel named by its key,
and streams with a Foxglove view (`spinemotion.foxglove_view`) also appear in Foxglove's own
schemas: the B-mode frame and mask as images, vertebra and flange poses as transforms, and — when
the vertebra meshes are known — a 3D scene of the meshes at their live poses. Open Foxglove, add a
"Foxglove WebSocket" connection to ws://127.0.0.1:8766 (see README).
"""

from __future__ import annotations

import logging
import threading
import time
from pathlib import Path

import foxglove
import numpy as np
from foxglove_schemas_protobuf.Color_pb2 import Color
from foxglove_schemas_protobuf.SceneEntity_pb2 import SceneEntity
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from foxglove_schemas_protobuf.TriangleListPrimitive_pb2 import TriangleListPrimitive
from google.protobuf.message import DecodeError, Message

from spinemotion.bus import Bus, RawSample
from spinemotion.config import RigConfig
from spinemotion.errors import BusError
from spinemotion.foxglove_view import COMPANION_PREFIX, companion, timestamp
from spinemotion.msgs import MESSAGE_TYPES, VertebraPoses, descriptor_set

log = logging.getLogger(__name__)

DEFAULT_PORT = 8766  # 8765 is the NDI Vega's port in the mock rig
SCENE_PERIOD_S = 1.0


def load_meshes(folder: Path) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Vertebra meshes `<level>.ply|stl|obj` in their local frames, in mm (as fusion writes them)."""
    import trimesh

    meshes = {}
    for path in sorted(Path(folder).glob("*")):
        if path.suffix.lower() in (".ply", ".stl", ".obj"):
            mesh = trimesh.load(path, force="mesh")
            meshes[path.stem] = (np.asarray(mesh.vertices) / 1000.0, np.asarray(mesh.faces))
    return meshes


def scene_update(poses: VertebraPoses, meshes: dict[str, tuple[np.ndarray, np.ndarray]]) -> SceneUpdate:
    """One entity per vertebra, its triangles expressed in the vertebra's frame `Lk`."""
    update = SceneUpdate()
    for vertebra in poses.vertebrae:
        if vertebra.level not in meshes:
            continue
        vertices, faces = meshes[vertebra.level]
        entity = SceneEntity(timestamp=timestamp(poses.stamp_ns), frame_id=vertebra.level,
                             id=f"vertebra/{vertebra.level}", frame_locked=True)
        triangles = TriangleListPrimitive(color=Color(r=0.9, g=0.88, b=0.8, a=1.0))
        triangles.pose.orientation.w = 1.0
        for x, y, z in vertices[faces.reshape(-1)]:
            point = triangles.points.add()
            point.x, point.y, point.z = float(x), float(y), float(z)
        entity.triangles.append(triangles)
        update.entities.append(entity)
    return update


class FoxgloveBridge:
    """Forwards a rig's bus to a Foxglove WebSocket server until `close()`."""

    def __init__(self, bus: Bus, host: str = "127.0.0.1", port: int = DEFAULT_PORT,
                 mesh_dir: Path | None = None) -> None:
        self.bus = bus
        self.server = foxglove.start_server(name=f"spinemotion {bus.keys.rig}", host=host, port=port)
        self.meshes = load_meshes(mesh_dir) if mesh_dir else {}
        self.forwarded = 0
        self.errors = 0
        self._channels: dict[str, foxglove.Channel] = {}
        self._lock = threading.Lock()
        self._last_scene = -SCENE_PERIOD_S
        self._sub = bus.subscribe_raw(bus.keys.all(), self._on_sample)

    @property
    def port(self) -> int:
        return self.server.port

    def _channel(self, topic: str, schema_name: str) -> foxglove.Channel:
        with self._lock:
            channel = self._channels.get(topic)
            if channel is None:
                schema = foxglove.Schema(name=schema_name, encoding="protobuf",
                                         data=descriptor_set(schema_name))
                channel = foxglove.Channel(topic, schema=schema, message_encoding="protobuf")
                self._channels[topic] = channel
            return channel

    def _log(self, topic: str, msg: Message, stamp_ns: int) -> None:
        self._channel(topic, msg.DESCRIPTOR.full_name).log(msg.SerializeToString(), log_time=stamp_ns)

    def _on_sample(self, sample: RawSample) -> None:
        if sample.schema not in MESSAGE_TYPES:
            return
        self._channel(sample.key, sample.schema).log(sample.payload, log_time=sample.received_ns)
        self.forwarded += 1
        try:
            parsed = self.bus.keys.parse(sample.key)
            stream = f"{parsed.node}/{parsed.stream}"
            view = companion(stream, sample.payload)
            if view is not None:
                self._log(f"/{COMPANION_PREFIX}/{stream}", view, sample.received_ns)
            if stream == "fusion/vertebrae" and self.meshes and self._scene_due():
                poses = VertebraPoses.FromString(sample.payload)
                self._log(f"/{COMPANION_PREFIX}/scene", scene_update(poses, self.meshes), sample.received_ns)
        except (BusError, DecodeError) as err:
            self.errors += 1
            log.debug("no Foxglove view of %s: %s", sample.key, err)

    def _scene_due(self) -> bool:
        """Meshes go out once a second: the entities are frame-locked, so between updates the
        vertebra transforms (the companion view at frame rate) move them, and a client that has
        just joined gets the meshes within a second."""
        now = time.monotonic()
        if now - self._last_scene < SCENE_PERIOD_S:
            return False
        self._last_scene = now
        return True

    def close(self) -> None:
        self._sub.undeclare()  # type: ignore[attr-defined]
        self.server.stop()


def run_node(config: RigConfig, name: str, stop: threading.Event) -> None:
    """Node args: `port` (default 8766), `host` (default 127.0.0.1), `mesh_dir` (vertebra meshes)."""
    from spinemotion.node import NodeRuntime

    args = config.node(name).args if any(n.name == name for n in config.nodes) else {}
    with NodeRuntime(config, name) as runtime:
        mesh_dir = Path(args["mesh_dir"]) if args.get("mesh_dir") else None
        host, port = args.get("host", "127.0.0.1"), int(args.get("port", DEFAULT_PORT))
        bridge = FoxgloveBridge(runtime.bus, host, port, mesh_dir)
        runtime.status = "ok"
        runtime.message = f"ws://127.0.0.1:{bridge.port}"
        log.info("%s: Foxglove WebSocket on ws://%s:%d", name, host, bridge.port)
        try:
            stop.wait()
        finally:
            bridge.close()
