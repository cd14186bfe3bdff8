"""`spinemotion node us`: the frame grabber publishing `us/frame` (one UsFrame per B-mode frame)."""

from __future__ import annotations

import logging
import threading
import time

from spinemotion.config import RigConfig
from spinemotion.drivers.device_node import Backoff
from spinemotion.drivers.us.base import FrameGrabber, GrabbedFrame
from spinemotion.drivers.us.opener import open_grabber
from spinemotion.errors import SpinemotionError
from spinemotion.msgs import UsFrame
from spinemotion.priority import apply_node_nice

log = logging.getLogger(__name__)

READ_TIMEOUT_S = 1.0


def frame_message(frame: GrabbedFrame, source: str) -> UsFrame:
    height, width = frame.image.shape
    return UsFrame(
        stamp_ns=frame.stamp_ns, frame_counter=frame.frame_counter, device_stamp_ns=frame.device_stamp_ns,
        width=width, height=height, spacing_x=frame.spacing[0], spacing_y=frame.spacing[1],
        data=frame.image.tobytes(), dropped=frame.dropped, source=source, published_ns=time.time_ns(),
    )


def run(config: RigConfig, name: str, stop: threading.Event) -> None:
    from spinemotion.node import NodeRuntime

    apply_node_nice(config, name)  # the grabber is the live path's first stage (args.nice)
    state: dict[str, FrameGrabber | None] = {"grabber": None}

    def counters() -> dict[str, int]:
        grabber = state["grabber"]
        return {f"us_{k}": v for k, v in grabber.counters.as_dict().items()} if grabber else {}

    with NodeRuntime(config, name, counters) as runtime:
        publisher = runtime.bus.publisher("frame", UsFrame)
        backoff = Backoff()
        while not stop.is_set():
            grabber = state["grabber"]
            if grabber is None:
                try:
                    state["grabber"] = open_grabber(config.us)
                    backoff.reset()
                except SpinemotionError as err:
                    runtime.status, runtime.message = "error", str(err)
                    log.warning("%s: %s", name, err)
                    stop.wait(backoff.next_delay())
                continue
            try:
                frame = grabber.read(READ_TIMEOUT_S)
            except SpinemotionError as err:
                runtime.status, runtime.message = "degraded", str(err)
                log.warning("%s: %s", name, err)
                stop.wait(0.05)
                continue
            publisher.put(frame_message(frame, config.us.url))
            runtime.status, runtime.message = "ok", ""
        if state["grabber"] is not None:
            state["grabber"].shutdown()
