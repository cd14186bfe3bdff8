"""A WebSocket client of the Foxglove bridge receives the live frame and a 3D scene update."""

from __future__ import annotations

import json
import struct
import threading
import time

import numpy as np
import trimesh
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from websockets.sync.client import connect

from spinemotion.bus import Bus, free_port
from spinemotion.foxglove_bridge import FoxgloveBridge
from spinemotion.msgs import Pose, UsFrame, VertebraPose, VertebraPoses


def test_websocket_client_gets_a_frame_and_a_scene_update(rig_config, tmp_path):
    trimesh.creation.box(extents=(30.0, 40.0, 20.0)).export(tmp_path / "L1.ply")  # mm, as fusion writes
    port = free_port()
    with Bus.from_config(rig_config, "foxglove") as bridge_bus, Bus.from_config(rig_config, "src") as src:
        bridge = FoxgloveBridge(bridge_bus, port=port, mesh_dir=tmp_path)
        frames = src.publisher("frame", UsFrame, node="us")
        poses = src.publisher("vertebrae", VertebraPoses, node="fusion")
        time.sleep(0.5)
        stop = threading.Event()

        def publish() -> None:
            pixels = np.arange(64 * 48, dtype=np.uint8).tobytes()
            while not stop.is_set():
                frames.put(UsFrame(stamp_ns=time.time_ns(), width=64, height=48, data=pixels))
                poses.put(VertebraPoses(stamp_ns=time.time_ns(), frame_id="C", vertebrae=[
                    VertebraPose(level="L1", T_C_L=Pose())]))
                time.sleep(0.05)

        publisher = threading.Thread(target=publish, daemon=True)
        publisher.start()
        try:
            got = _receive(port, {"/foxglove/us/frame", "/foxglove/scene"}, timeout_s=20)
        finally:
            stop.set()
            publisher.join()
            bridge.close()
    image = RawImage.FromString(got["/foxglove/us/frame"])
    assert (image.width, image.height, image.encoding) == (64, 48, "mono8")
    assert image.data == np.arange(64 * 48, dtype=np.uint8).tobytes()
    scene = SceneUpdate.FromString(got["/foxglove/scene"])
    assert [e.id for e in scene.entities] == ["vertebra/L1"]
    points = np.array([(p.x, p.y, p.z) for p in scene.entities[0].triangles[0].points])
    assert len(points) == 12 * 3  # a box: 12 triangles
    assert np.allclose(np.abs(points).max(axis=0), [0.015, 0.020, 0.010])  # mm → m


def _receive(port: int, topics: set[str], timeout_s: float) -> dict[str, bytes]:
    """Speaks the Foxglove WebSocket protocol: subscribe to advertised topics, read message data."""
    got: dict[str, bytes] = {}
    subscribed: dict[int, str] = {}
    deadline = time.monotonic() + timeout_s
    with connect(f"ws://127.0.0.1:{port}", subprotocols=["foxglove.sdk.v1", "foxglove.websocket.v1"],
                 open_timeout=10) as ws:
        while set(got) != topics and time.monotonic() < deadline:
            try:
                frame = ws.recv(timeout=1.0)
            except TimeoutError:
                continue
            if isinstance(frame, str):
                msg = json.loads(frame)
                if msg.get("op") == "advertise":
                    new = []
                    for channel in msg["channels"]:
                        if channel["topic"] in topics and channel["topic"] not in subscribed.values():
                            sub_id = len(subscribed) + 1
                            subscribed[sub_id] = channel["topic"]
                            new.append({"id": sub_id, "channelId": channel["id"]})
                    if new:
                        ws.send(json.dumps({"op": "subscribe", "subscriptions": new}))
            elif frame[0] == 0x01:  # message data: opcode, subscription id, log time, payload
                (sub_id,) = struct.unpack_from("<I", frame, 1)
                got.setdefault(subscribed[sub_id], frame[13:])
    return got
