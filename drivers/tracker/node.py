"""`spinemotion node tracker`: polls the NDI tracker at `tracker.rate_hz` and publishes every new
camera frame on `tracker/tools` (one ToolPose per configured tool, in metres)."""

from __future__ import annotations

import logging
import threading
import time

from spinemotion.config import RigConfig
from spinemotion.drivers.device_node import Backoff, node_args
from spinemotion.drivers.tracker.base import Tracker, TrackerFrame
from spinemotion.drivers.tracker.opener import open_tracker
from spinemotion.errors import SpinemotionError
from spinemotion.geometry import to_quat
from spinemotion.msgs import Pose, Quaternion, ToolPose, TrackerTools, Vector3

log = logging.getLogger(__name__)

DRIVER_OPTIONS = ("reply_format", "timeout_s", "latency_s", "max_failures")


def tools_message(frame: TrackerFrame) -> TrackerTools:
    msg = TrackerTools(stamp_ns=frame.stamp_ns, frame_number=frame.frame_number,
                       system_status=frame.system_status)
    for tool in frame.tools:
        entry = ToolPose(name=tool.name, handle=tool.handle, status=int(tool.state),
                         rms_error=tool.rms_error, port_status=tool.port_status)
        if tool.T_O_T is not None:
            q, t = to_quat(tool.T_O_T)
            entry.T_O_T.CopyFrom(Pose(position=Vector3(x=t[0], y=t[1], z=t[2]),
                                      orientation=Quaternion(x=q[0], y=q[1], z=q[2], w=q[3])))
        msg.tools.append(entry)
    return msg


def run(config: RigConfig, name: str, stop: threading.Event) -> None:
    from spinemotion.node import NodeRuntime

    options = {k: v for k, v in node_args(config, name).items() if k in DRIVER_OPTIONS}
    state: dict[str, Tracker | None] = {"tracker": None}

    def counters() -> dict[str, int]:
        tracker = state["tracker"]
        return {f"tracker_{k}": v for k, v in tracker.counters.as_dict().items()} if tracker else {}

    with NodeRuntime(config, name, counters) as runtime:
        publisher = runtime.bus.publisher("tools", TrackerTools)
        backoff, period = Backoff(), 1.0 / config.tracker.rate_hz
        next_due = time.monotonic()
        while not stop.is_set():
            tracker = state["tracker"]
            if tracker is None:
                try:
                    base_dir = config.source.parent if config.source else None
                    state["tracker"] = open_tracker(config.tracker, base_dir, **options)
                    backoff.reset()
                except SpinemotionError as err:
                    runtime.status, runtime.message = "error", str(err)
                    log.warning("%s: %s", name, err)
                    stop.wait(backoff.next_delay())
                continue
            next_due = max(next_due + period, time.monotonic() - period)
            try:
                frame = tracker.read_frame()
            except SpinemotionError as err:
                runtime.status, runtime.message = "degraded", str(err)
                log.warning("%s: %s", name, err)
            else:
                if frame.is_new:
                    publisher.put(tools_message(frame))
                runtime.status, runtime.message = "ok", ""
            stop.wait(max(0.0, next_due - time.monotonic()))
        if state["tracker"] is not None:
            state["tracker"].shutdown()
