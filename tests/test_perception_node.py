"""The perception node over a real Zenoh bus on loopback: frames and robot states in, bone masks,
compounded sweeps and the tracked vertebra's motion out; bad frames are counted, never fatal."""

from __future__ import annotations

import threading
import time

import cv2
import numpy as np
import pytest

from spinemotion.bus import Bus
from spinemotion.geometry import make_T, to_quat
from spinemotion.msgs import (
    BoneMask,
    CommandReply,
    NodeHealth,
    Pose,
    Quaternion,
    RegionMotion,
    RobotState,
    SimpleRequest,
    UsFrame,
    Vector3,
)
from spinemotion.perception.compounding import read_ply
from spinemotion.perception.node import run
from spinemotion.perception.pipeline import PerceptionPipeline

SPACING = (0.15e-3, 0.27e-3)


def frame(i: int, tex: np.ndarray) -> np.ndarray:
    """Synthetic B-mode: speckle moving 1 px right per frame, a bone echo with a shadow."""
    moved = cv2.warpAffine(tex, np.float32([[1, 0, i], [0, 1, 0]]), tex.shape[::-1])
    img = moved[16 : 16 + 128, 16 : 16 + 160].copy()
    img[70:73, 30:130] = 235
    img[73:, 30:130] *= 0.1
    return np.clip(img, 0, 255).astype(np.uint8)


def pose_msg(T: np.ndarray) -> Pose:
    q, t = to_quat(T)
    return Pose(
        position=Vector3(x=t[0], y=t[1], z=t[2]), orientation=Quaternion(x=q[0], y=q[1], z=q[2], w=q[3])
    )


def wait_until(predicate, timeout_s: float = 10.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.02)
    return predicate()


@pytest.fixture
def node(rig_config, tmp_path):
    rig_config.perception.segmenter = "classical"
    rig_config.perception.flow = "dis"
    rig_config.perception.output_dir = tmp_path
    stop = threading.Event()
    thread = threading.Thread(target=run, args=(rig_config, "perception", stop), daemon=True)
    thread.start()
    with Bus.from_config(rig_config, "probe") as bus:
        assert wait_until(lambda: "perception" in bus.alive_nodes(0.5), 10.0)
        yield bus
    stop.set()
    thread.join(timeout=10)
    assert not thread.is_alive()


def frame_sender(bus: Bus):
    """send(i, pause_s): frame i of a probe moving 1 mm per frame in z, with robot states around it."""
    frames = bus.publisher("frame", UsFrame, node="us")
    states = bus.publisher("state", RobotState, node="robot")
    time.sleep(0.5)
    tex = (
        cv2.GaussianBlur(np.random.default_rng(0).rayleigh(1, (160, 200)).astype(np.float32), (0, 0), 1.0)
        * 70
    )
    t0 = time.time_ns()

    def send(i: int, pause_s: float = 0.06) -> None:
        stamp = t0 + i * 33_000_000
        for k in range(-1, 2):  # robot states around the frame's stamp: the probe moves 1 mm per frame in z
            states.put(
                RobotState(
                    stamp_ns=stamp + k * 10_000_000, T_R_F=pose_msg(make_T(t=[0, 0, 1e-3 * (i + k / 3)]))
                )
            )
        image = frame(i, tex)
        frames.put(
            UsFrame(
                stamp_ns=stamp,
                frame_counter=i,
                width=image.shape[1],
                height=image.shape[0],
                spacing_x=SPACING[0],
                spacing_y=SPACING[1],
                data=image.tobytes(),
            )
        )
        time.sleep(pause_s)

    return send, frames


def test_masks_sweep_and_tracking_over_the_bus(node, tmp_path):
    bus = node
    masks, motions, health = [], [], []
    bus.subscriber("us/bone_mask", BoneMask, masks.append)
    bus.subscriber("perception/l1_motion", RegionMotion, motions.append)
    bus.subscriber("perception/health", NodeHealth, health.append)
    send, frames = frame_sender(bus)
    assert bus.call("perception", "sweep_start", SimpleRequest(), CommandReply).accepted
    for i in range(12):
        send(i)
    assert wait_until(lambda: len(masks) >= 10)
    reply = bus.call("perception", "sweep_stop", SimpleRequest(reason="s1"), CommandReply, timeout_s=10)
    assert reply.accepted, reply.reason
    cloud = read_ply(tmp_path / "s1.ply")
    assert len(cloud) > 500 and (tmp_path / "s1.nrrd").exists()
    # the frames were 1 mm apart in z (with an identity chain, C = R): the cloud spans the sweep
    assert 0.008 < np.ptp(cloud.points_m[:, 2]) < 0.013
    m = masks[-1]
    labels = np.frombuffer(m.labels, np.uint8).reshape(m.height, m.width)
    assert m.method == "classical" and set(np.unique(labels)) <= {0, 255} and (labels == 255).sum() > 50
    rejected = bus.call("perception", "sweep_stop", SimpleRequest(), CommandReply)
    assert not rejected.accepted and "no sweep" in rejected.reason

    assert bus.call("perception", "track_start", SimpleRequest(), CommandReply).accepted
    for i in range(12, 20):
        send(i)
    assert wait_until(lambda: len(motions) >= 5)
    last = motions[-1]
    assert last.valid and last.level == "L1" and last.method == "dis"
    assert last.total.x == pytest.approx(len(motions) * SPACING[0], rel=0.35)  # 1 px per frame, right

    # a frame whose size does not match its bytes: counted, the node keeps going
    frames.put(UsFrame(stamp_ns=time.time_ns(), frame_counter=99, width=100, height=100, data=b"\0" * 10))
    send(20)
    assert wait_until(lambda: health and health[-1].counters.get("decode_errors", 0) >= 1, 5.0)
    # while tracking, the U-Net ran off the path on every 2nd frame and its masks came back
    assert health[-1].counters.get("segmentations_adopted", 0) >= 1
    assert bus.call("perception", "track_stop", SimpleRequest(), CommandReply).accepted


def test_a_sweep_keeps_every_frame_a_slow_worker_gets_behind_on(node, rig_config, tmp_path, monkeypatch):
    """A starved node once compounded 34 of a sweep's ~500 frames (it kept the newest two): while a
    sweep records every frame is held, and `sweep_stop` finishes those that arrived before it."""
    process = PerceptionPipeline.process

    def slow_process(self, *args, **kwargs):
        time.sleep(0.05)  # 50 ms a frame: the burst below comes ~10x faster than that
        return process(self, *args, **kwargs)

    monkeypatch.setattr(PerceptionPipeline, "process", slow_process)
    bus = node
    health = []
    bus.subscriber("perception/health", NodeHealth, health.append)
    send, _ = frame_sender(bus)

    def received() -> int:
        return health[-1].counters.get("received_frames", 0) if health else 0

    assert bus.call("perception", "sweep_start", SimpleRequest(), CommandReply).accepted
    for i in range(40):  # within ~0.2 s: the worker needs 2 s for them
        # 5 ms apart, not back to back: a burst that fills Zenoh's send queue is dropped by the bus
        # (congestion control DROP, as a live stream should be) before the node could hold it
        send(i, pause_s=0.005)
    assert wait_until(lambda: received() >= 40, 5.0), f"the bus delivered {received()} of the 40 frames"
    replies = []
    stopping = threading.Thread(target=lambda: replies.append(bus.call(
        "perception", "sweep_stop", SimpleRequest(reason="burst"), CommandReply, timeout_s=20)))
    stopping.start()
    time.sleep(0.2)
    for i in range(60, 60 + rig_config.perception.live_backlog_frames):  # after the stop: not the sweep's
        send(i, pause_s=0.0)  # (more than the live hand-over holds would push out the oldest, counted)
    stopping.join(25)
    assert replies and replies[0].accepted, replies
    z_mm = np.round(read_ply(tmp_path / "burst.ply").points_m[:, 2] * 1e3)  # frame i lies at i mm
    assert set(np.unique(z_mm)) == set(range(40))
    assert wait_until(lambda: health and health[-1].counters.get("sweep_frames") == 40, 5.0), health[-1:]
    counters = health[-1].counters
    assert counters["skipped_frames"] == 0 and counters["sweep_frames_unprocessed"] == 0, counters


def test_a_stall_while_tracking_costs_latency_up_to_the_backlog_and_counted_frames_beyond(
        node, rig_config, monkeypatch):
    """The 2-core VM stalls the node for 0.1-0.25 s now and then; with 2 frames held, soak 24 lost 44.
    The frames that arrive while the worker is held up, up to the backlog, are all tracked in order
    once it goes on; beyond the backlog the oldest are skipped and counted, and tracking goes on."""
    backlog = rig_config.perception.live_backlog_frames
    process = PerceptionPipeline.process
    gate, held = threading.Event(), threading.Event()
    gate.set()

    def stalling_process(self, *args, **kwargs):
        if not gate.is_set():
            held.set()
            assert gate.wait(20)
        return process(self, *args, **kwargs)

    monkeypatch.setattr(PerceptionPipeline, "process", stalling_process)
    bus = node
    motions, health = [], []
    bus.subscriber("perception/l1_motion", RegionMotion, lambda m: motions.append(m.frame_counter))
    bus.subscriber("perception/health", NodeHealth, health.append)
    send, _ = frame_sender(bus)

    def stall_with(first: int, behind: int) -> list[int]:
        """Holds the worker at frame `first`, sends `behind` more, lets it go: the frames tracked."""
        start = len(motions)
        gate.clear()
        held.clear()
        send(first, pause_s=0.0)
        assert held.wait(5)
        for i in range(first + 1, first + 1 + behind):
            send(i, pause_s=0.005)  # 5 ms apart: the bus drops a burst that fills its queue (as it should)
        assert wait_until(lambda: health and health[-1].counters["received_frames"] >= first + 1 + behind, 5)
        gate.set()
        last = first + behind
        assert wait_until(lambda: motions and motions[-1] == last, 10), motions[start:]
        return motions[start:]

    assert bus.call("perception", "track_start", SimpleRequest(), CommandReply).accepted
    for i in range(4):
        send(i)
    assert wait_until(lambda: motions and motions[-1] == 3), motions  # frame 0 starts the track
    tracked = stall_with(4, behind=backlog)
    assert tracked == list(range(4, 5 + backlog))  # every frame, in order
    assert health[-1].counters["skipped_frames"] == 0

    first = 5 + backlog
    tracked = stall_with(first, behind=backlog + 3)  # 3 more than it holds: the 3 oldest are pushed out
    assert tracked == [first, *range(first + 4, first + 4 + backlog)], tracked
    assert wait_until(lambda: health[-1].counters["skipped_frames"] == 3, 5), health[-1].counters
    assert bus.call("perception", "track_stop", SimpleRequest(), CommandReply).accepted
