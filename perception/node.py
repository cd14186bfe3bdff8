"""`spinemotion node perception`: bone masks for every frame, compounded sweeps, live L1 motion.

Subscribes `us/frame`, `robot/state` (flange poses for T_C_U) and `fusion/vertebrae` (the CBCT
model's levels, for vertebra labels); publishes `us/bone_mask` and, while tracking,
`perception/l1_motion`. Commands (SimpleRequest → CommandReply): `sweep_start`, `sweep_stop`
(compounds the frames since `sweep_start` into `<output_dir>/<reason or 'sweep'>.ply` and `.nrrd`;
the reply's reason is the PLY path), `track_start`, `track_stop`.

Frames are processed in a worker thread, in order, from a hand-over that holds the newest
`perception.live_backlog_frames` (`spinemotion.handover.Latest`): a stall shorter than that costs no
frame, only latency until the worker has caught up; a frame pushed out by newer ones before the worker
took it is skipped and counted (`skipped_frames`), so a longer stall costs frames, never latency that
stays. While a sweep records, the hand-over holds up to
`SWEEP_BACKLOG` frames instead, and `sweep_stop` finishes the frames that arrived before it, then
compounds: the cloud does not depend on how much CPU the node got. While tracking, the U-Net runs
in a second thread on every `track_segment_every`-th frame and its mask replaces the carried one
when done, so a frame's motion waits for the flow only. The bus callbacks only hand over (frames,
robot states, the model's levels) and never wait for the worker's lock: a callback that blocks holds
up Zenoh's receive thread and with it every other stream of this process.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque

import cv2
import numpy as np

from spinemotion.config import RigConfig
from spinemotion.errors import CommandRejected, SpinemotionError
from spinemotion.geometry import from_quat
from spinemotion.handover import Latest
from spinemotion.msgs import (
    BoneMask,
    CommandReply,
    RegionMotion,
    RobotState,
    SimpleRequest,
    UsFrame,
    Vector3,
    VertebraPoses,
)
from spinemotion.node import NodeRuntime
from spinemotion.perception.pipeline import FrameResult, PerceptionPipeline, chain_from_config
from spinemotion.priority import apply_node_nice, lower_this_thread

log = logging.getLogger(__name__)

# While a sweep records, the hand-over keeps every frame instead of the live backlog, up to 900 (30 s at
# 30 Hz, ~60 MB of 256x256 frames): a sweep's cloud needs them all and no deadline waits for them. Kept
# to the newest two, a starved worker once compounded 34 of a sweep's ~500 frames.
SWEEP_BACKLOG = 900
SWEEP_DRAIN_S = 90.0  # `sweep_stop` waits this long for the sweep's frames still held (the demo: 120 s)
SEGMENT_NICE_STEP = 5  # the background U-Net below the tracking worker (a stale mask is only moved)


def pose_matrix(pose) -> np.ndarray:
    q = pose.orientation
    quat = [q.x, q.y, q.z, q.w] if (q.x, q.y, q.z, q.w) != (0, 0, 0, 0) else [0, 0, 0, 1]
    return from_quat(quat, [pose.position.x, pose.position.y, pose.position.z])


def decode_frame(msg: UsFrame) -> np.ndarray:
    """The frame's pixels; ProtocolError-like ValueError naming the mismatch."""
    expected = int(msg.width) * int(msg.height)
    if expected == 0 or len(msg.data) != expected:
        raise ValueError(f"us/frame {msg.frame_counter}: {len(msg.data)} bytes for {msg.width}x{msg.height}")
    return np.frombuffer(msg.data, dtype=np.uint8).reshape(msg.height, msg.width)


def mask_message(msg: UsFrame, result: FrameResult) -> BoneMask:
    return BoneMask(
        stamp_ns=msg.stamp_ns,
        frame_counter=msg.frame_counter,
        width=msg.width,
        height=msg.height,
        spacing_x=msg.spacing_x,
        spacing_y=msg.spacing_y,
        labels=result.labels.tobytes(),
        method=result.method,
        latency_s=result.latency_s,
    )


def motion_message(msg: UsFrame, result: FrameResult, level: str, method: str,
                   received_ns: int = 0) -> RegionMotion:
    """The tracked step of one frame, stamped with the frame's arrival here and its publication."""
    step = result.motion
    return RegionMotion(
        stamp_ns=msg.stamp_ns,
        frame_counter=msg.frame_counter,
        level=level,
        step=Vector3(x=float(step.step_m[0]), y=float(step.step_m[1])),
        total=Vector3(x=float(step.total_m[0]), y=float(step.total_m[1])),
        pixels=step.pixels,
        valid=step.valid,
        method=method,
        latency_s=result.latency_s,
        received_ns=received_ns,
        published_ns=time.time_ns(),
    )


class FrameOrder:
    """Arrival numbers of the frames and the last one the worker finished, so that `sweep_stop`
    compounds exactly the frames that arrived before it: those still held are finished first, and
    frames from `sweep_end` on are not recorded into the sweep."""

    def __init__(self) -> None:
        self.arrived = 0
        self.finished = -1
        self.sweep_end: int | None = None
        self._done = threading.Condition()

    def next_number(self) -> int:
        """Called by the frame callback only (one thread)."""
        self.arrived += 1
        return self.arrived - 1

    def finish(self, number: int) -> None:
        with self._done:
            self.finished = number
            self._done.notify_all()

    def wait_finished(self, number: int, timeout_s: float) -> bool:
        with self._done:
            return self._done.wait_for(lambda: self.finished >= number, timeout_s)


def run(config: RigConfig, name: str, stop: threading.Event) -> None:
    apply_node_nice(config, name)  # the live path's deadline: args.nice in the rig config
    cv2.setNumThreads(config.perception.threads)  # DIS's pool would spin beside the graph's other nodes
    pipeline = PerceptionPipeline(config.perception, chain_from_config(config.calibration))
    pipeline.segment_in_background = True  # `_segment_tracked_frames` below
    # (arrival number, frame, arrival ns)
    frames: Latest[tuple[int, UsFrame, int]] = Latest(config.perception.live_backlog_frames)
    order = FrameOrder()
    to_segment: Latest[tuple[np.ndarray, tuple[float, float], int]] = Latest()
    models: Latest[dict[str, np.ndarray]] = Latest()
    flange: deque[tuple[int, np.ndarray]] = deque(maxlen=4096)  # robot states, drained by the worker
    counters = {"decode_errors": 0, "process_errors": 0, "sweep_frames_unprocessed": 0}
    lock = threading.Lock()  # the pipeline is used by the worker and by command handlers

    def all_counters() -> dict[str, int]:
        handover = {"received_frames": frames.put_count, "skipped_frames": frames.skipped,
                    "segmentations_skipped": to_segment.skipped}
        return {**pipeline.counters, **counters, **handover}

    with NodeRuntime(config, name, counters=all_counters) as node:
        bus = node.bus
        masks = bus.publisher("bone_mask", BoneMask, node="us")
        motions = bus.publisher("l1_motion", RegionMotion)

        def on_state(msg: RobotState) -> None:
            if msg.HasField("T_R_F"):
                flange.append((int(msg.stamp_ns), pose_matrix(msg.T_R_F)))

        def on_vertebrae(msg: VertebraPoses) -> None:
            if tuple(v.level for v in msg.vertebrae) != pipeline.levels:  # tracking repeats the levels
                models.put({v.level: pose_matrix(v.T_C_L) for v in msg.vertebrae})

        def on_frame(msg: UsFrame) -> None:
            # a malformed frame is counted here, where every frame passes: in the hand-over it could be
            # replaced by the next one before the worker looked at it
            if msg.width == 0 or len(msg.data) != msg.width * msg.height:
                counters["decode_errors"] += 1
                bus.rate_log.warning("frame", "%s: dropped frame %d: %d bytes for %dx%d", name,
                                     msg.frame_counter, len(msg.data), msg.width, msg.height)
                return
            frames.put((order.next_number(), msg, time.time_ns()))

        bus.subscriber("us/frame", UsFrame, on_frame)
        bus.subscriber("robot/state", RobotState, on_state)
        bus.subscriber("fusion/vertebrae", VertebraPoses, on_vertebrae)
        _serve_commands(bus, pipeline, lock, lambda: _drain(pipeline, flange), frames,
                        config.perception.live_backlog_frames, order, counters)
        threading.Thread(target=_segment_tracked_frames, name="perception-segment", daemon=True,
                         args=(pipeline, to_segment, lock, stop, counters, bus.rate_log)).start()
        node.status = "ok"

        def handle(number: int, msg: UsFrame, received_ns: int) -> None:
            try:
                image = decode_frame(msg)
                with lock:
                    if order.sweep_end is not None and number >= order.sweep_end:
                        pipeline.close_sweep()  # arrived after `sweep_stop`: not the sweep's
                    _drain(pipeline, flange)
                    model = models.take(0.0)
                    if model is not None and tuple(model) != pipeline.levels:
                        pipeline.set_model(model)
                    result = pipeline.process(image, (msg.spacing_x, msg.spacing_y), int(msg.stamp_ns))
            except (ValueError, SpinemotionError) as err:
                counters["decode_errors"] += 1
                bus.rate_log.warning("frame", "%s: dropped a frame: %s", name, err)
                return
            except Exception as err:  # a model or OpenCV failure on one frame must not end the worker
                counters["process_errors"] += 1
                bus.rate_log.warning("process", "%s: frame %d failed: %r", name, msg.frame_counter, err)
                return
            if result.segment_later:
                to_segment.put((image, (msg.spacing_x, msg.spacing_y), int(msg.stamp_ns)))
            if result.motion is not None:  # the tracked motion first: it is what live tracking waits for
                motions.put(motion_message(msg, result, config.perception.track_level,
                                           config.perception.flow, received_ns))
            masks.put(mask_message(msg, result))

        while not stop.is_set():
            for number, msg, received_ns in frames.take_all(0.2):  # oldest first
                handle(number, msg, received_ns)
                order.finish(number)


def _segment_tracked_frames(pipeline: PerceptionPipeline, requests: Latest, lock: threading.Lock,
                            stop: threading.Event, counters: dict[str, int], rate_log) -> None:
    """While tracking, the U-Net runs here on the newest frame the pipeline asked for, outside the
    lock (ONNX Runtime and OpenCV release the GIL), so the frame-to-motion path is flow only; the mask
    is handed back, moved by the motion tracked since its frame. The thread runs `SEGMENT_NICE_STEP`
    nice levels below the worker, so on a busy PC the U-Net waits for the flow, not the flow for it."""
    log.info("background segmentation: %s", lower_this_thread(SEGMENT_NICE_STEP))
    while not stop.is_set():
        request = requests.take(0.2)
        if request is None:
            continue
        image, spacing, stamp_ns = request
        try:
            mask = pipeline.segmenter.segment(image, spacing).mask
        except Exception as err:  # one bad frame must not end the worker; the carried mask stays
            counters["process_errors"] += 1
            rate_log.warning("segment", "background segmentation of frame %d failed: %r", stamp_ns, err)
            continue
        with lock:
            pipeline.adopt_segmentation(mask, spacing, stamp_ns)


def _drain(pipeline: PerceptionPipeline, flange: deque) -> None:
    """Robot states handed over since the last frame into the pipeline's pose history (under the lock)."""
    while flange:
        pipeline.add_flange_pose(*flange.popleft())


def _serve_commands(bus, pipeline: PerceptionPipeline, lock: threading.Lock, drain, frames: Latest,
                    live_backlog: int, order: FrameOrder, counters: dict[str, int]) -> None:
    def reply(reason: str = "") -> CommandReply:
        return CommandReply(stamp_ns=time.time_ns(), accepted=True, done=True, reason=reason)

    def sweep_start(_req: SimpleRequest) -> CommandReply:
        with lock:
            pipeline.start_sweep()
            order.sweep_end = None
            frames.resize(SWEEP_BACKLOG)
        return reply()

    def sweep_stop(req: SimpleRequest) -> CommandReply:
        with lock:
            if pipeline.sweep is None:
                raise CommandRejected("sweep_stop", "no sweep is being recorded")
            end = order.sweep_end = order.arrived
        if not order.wait_finished(end - 1, SWEEP_DRAIN_S):
            left = end - 1 - order.finished
            counters["sweep_frames_unprocessed"] += left
            log.warning("sweep_stop: %d of the sweep's frames still unprocessed after %.0f s; compounding "
                        "without them", left, SWEEP_DRAIN_S)
        with lock:
            pipeline.close_sweep()
            order.sweep_end = None
            frames.resize(live_backlog)
            drain()  # the robot states up to now: the last frames' poses are interpolated
            try:
                cloud, paths = pipeline.stop_sweep(req.reason or "sweep")
            except SpinemotionError as err:
                raise CommandRejected("sweep_stop", str(err)) from err
        log.info("compounded %d points into %s", len(cloud), paths["cloud"])
        return reply(str(paths["cloud"]))

    def track_start(_req: SimpleRequest) -> CommandReply:
        with lock:
            pipeline.start_tracking()
        return reply()

    def track_stop(_req: SimpleRequest) -> CommandReply:
        with lock:
            total = pipeline.stop_tracking()
        return reply("" if total is None else f"total displacement {total[0]:.6f} {total[1]:.6f} m")

    for verb, handler in (
        ("sweep_start", sweep_start),
        ("sweep_stop", sweep_stop),
        ("track_start", track_start),
        ("track_stop", track_stop),
    ):
        bus.serve(verb, SimpleRequest, CommandReply, handler)
