"""`spinemotion bench devices`: frame, pose and force rates and the grabber's latency, end to end.

Every device runs as on the mock rig, one process per node: the three emulators (`mock_us`,
`mock_tracker` on a pty, `mock_ft` behind socketcand) and the four driver nodes (`us` on the MJPEG
URL through cv2.VideoCapture, `us_igtl` on OpenIGTLink, `tracker`, `ft`). This process stands in for
the robot emulator (the probe resting on the phantom, pressing 5 N, on `sim/probe` at 200 Hz) and
subscribes to the streams. Latency is render -> bus delivery: the emulator writes its render stamp
into each frame (a block code in the top rows) and the subscriber decodes it on arrival, so it
includes the Zenoh hop as well as JPEG, HTTP, FFmpeg, the driver and the publish.
"""

from __future__ import annotations

import multiprocessing as mp
import tempfile
import threading
import time
import uuid
from pathlib import Path

import numpy as np

from spinemotion.bus import Bus, free_port
from spinemotion.config import FtConfig, NodeSpec, RigConfig, TrackerConfig, UsConfig, ZenohSettings
from spinemotion.geometry import to_quat
from spinemotion.msgs import (
    NodeHealth,
    Pose,
    Quaternion,
    SimProbeState,
    TrackerTools,
    UsFrame,
    Vector3,
    Wrench,
)

ROI = (192, 112, 256, 256)
ENTRIES = {
    "mock_us": "spinemotion.mock_hw.us.node:run",
    "mock_tracker": "spinemotion.mock_hw.tracker.node:run",
    "mock_ft": "spinemotion.mock_hw.ft.node:run",
    "us": "spinemotion.drivers.us.node:run",
    "us_igtl": "spinemotion.drivers.us.node:run",
    "tracker": "spinemotion.drivers.tracker.node:run",
    "ft": "spinemotion.drivers.ft.node:run",
}


def bench_config(tmp: Path, source: str) -> RigConfig:
    """A private rig: its own hub, ports and pty, so the bench never meets a running rig."""
    igtl_port = free_port()
    return RigConfig(
        rig=f"bench{uuid.uuid4().hex[:6]}",
        zenoh=ZenohSettings(hub=f"tcp/127.0.0.1:{free_port()}"),
        us=UsConfig(url=f"http://127.0.0.1:{free_port()}/stream.mjpg", roi=ROI, expected_rate_hz=30.0),
        tracker=TrackerConfig(url=str(tmp / "ndi-tracker"), rate_hz=50.0),
        ft=FtConfig(port=free_port()),
        nodes=[NodeSpec(name="mock_us", args={"source": source, "stamp_strip": True, "igtl_port": igtl_port}),
               NodeSpec(name="mock_tracker", args={"noise_m": 0.00015}),
               NodeSpec(name="mock_ft", args={"noise_N": 0.02}),
               NodeSpec(name="us_igtl", args={"url": f"igtl://127.0.0.1:{igtl_port}"})],
    )


def _node_process(name: str, config_data: dict, stop: mp.Event) -> None:
    """Child: runs one node until the parent sets `stop`."""
    import importlib
    import logging

    logging.basicConfig(level=logging.WARNING)
    config = RigConfig.model_validate(config_data)
    if name == "us_igtl":  # a second grabber on the OpenIGTLink stream of the same machine
        url = config.node("us_igtl").args["url"]
        config.us = UsConfig(url=url, expected_rate_hz=config.us.expected_rate_hz)
    module, _, function = ENTRIES[name].partition(":")
    entry = getattr(importlib.import_module(module), function)
    local_stop = threading.Event()
    threading.Thread(target=lambda: (stop.wait(), local_stop.set()), daemon=True).start()
    entry(config, name, local_stop)


def _probe_message(T_R_F: np.ndarray, force_N: float) -> SimProbeState:
    q, t = to_quat(T_R_F)
    return SimProbeState(stamp_ns=time.time_ns(), in_contact=True, contact_force=Vector3(z=force_N),
                         T_R_F=Pose(position=Vector3(x=t[0], y=t[1], z=t[2]),
                                    orientation=Quaternion(x=q[0], y=q[1], z=q[2], w=q[3])))


class _Streams:
    """Arrival times (and grabber latencies) of every stream, recorded only while `measuring`."""

    def __init__(self) -> None:
        from spinemotion.mock_hw.us.emulator import decode_stamp_strip

        self._decode = decode_stamp_strip
        self.measuring = False
        self.arrivals: dict[str, list[int]] = {k: [] for k in ("us", "us_igtl", "tracker", "ft")}
        self.latency_ms: dict[str, list[float]] = {"us": [], "us_igtl": []}
        self.dropped = {"us": 0, "us_igtl": 0}
        self.first: set[str] = set()
        self.health: dict[str, dict[str, int]] = {}

    def frame(self, stream: str):
        def on_frame(msg: UsFrame) -> None:
            now = time.time_ns()
            self.first.add(stream)
            if not self.measuring:
                return
            image = np.frombuffer(msg.data, np.uint8).reshape(msg.height, msg.width)
            self.arrivals[stream].append(now)
            self.dropped[stream] += msg.dropped
            self.latency_ms[stream].append((now - self._decode(image)) / 1e6)

        return on_frame

    def tick(self, stream: str):
        def on_message(msg) -> None:
            self.first.add(stream)
            if self.measuring:
                self.arrivals[stream].append(time.time_ns())

        return on_message

    def tools(self, msg: TrackerTools) -> None:
        # ready once every tool is seen: the emulator has placed the phantom (reference marker)
        if all(tool.status == 0 for tool in msg.tools):
            self.first.add("tracker")
        if self.measuring:
            self.arrivals["tracker"].append(time.time_ns())

    def on_health(self, msg: NodeHealth) -> None:
        self.health[msg.node] = dict(msg.counters)


def _rate(arrivals: list[int], duration_s: float) -> float:
    return len(arrivals) / duration_s


def _percentile(values: list[float], q: float) -> float | None:
    return float(np.percentile(values, q)) if values else None


def run(duration_s: float = 10.0, source: str = "plane", startup_timeout_s: float = 60.0) -> dict:
    """Starts the seven nodes, waits for every stream, measures for `duration_s`, stops them."""
    from spinemotion.mock_hw.device_world import RigTruth, resting_probe

    with tempfile.TemporaryDirectory(prefix="bench-devices-") as tmp:
        config = bench_config(Path(tmp), source)
        ctx, stop = mp.get_context("spawn"), None
        streams = _Streams()
        with Bus.from_config(config, "bench") as bus:  # holds the hub for the whole run
            stop = ctx.Event()
            children = [ctx.Process(target=_node_process, args=(n, config.model_dump(mode="json"), stop),
                                    name=n, daemon=True) for n in ENTRIES]
            for child in children:
                child.start()
            bus.subscriber("us/frame", UsFrame, streams.frame("us"))
            bus.subscriber("us_igtl/frame", UsFrame, streams.frame("us_igtl"))
            bus.subscriber("tracker/tools", TrackerTools, streams.tools)
            bus.subscriber("ft/wrench", Wrench, streams.tick("ft"), maxlen=1)
            bus.subscriber(f"spinemotion/{config.rig}/*/health", NodeHealth, streams.on_health)
            sim = bus.publisher("probe", SimProbeState, node="sim")
            probe = resting_probe(RigTruth())
            feeder_stop = threading.Event()

            def feed() -> None:  # the robot emulator's 200 Hz true probe state
                while not feeder_stop.wait(0.005):
                    sim.put(_probe_message(probe.T_R_F, 5.0))

            feeder = threading.Thread(target=feed, daemon=True)
            feeder.start()
            try:
                deadline = time.monotonic() + startup_timeout_s
                while len(streams.first) < 4 and time.monotonic() < deadline:
                    time.sleep(0.1)
                started = sorted(streams.first)
                time.sleep(1.0)  # settle: first frames, reconnect back-offs
                streams.measuring = True
                t0 = time.monotonic()
                time.sleep(duration_s)
                streams.measuring = False
                measured_s = time.monotonic() - t0
                time.sleep(1.2)  # one more health message with the final counters
            finally:
                feeder_stop.set()
                stop.set()
                for child in children:
                    child.join(timeout=10)
                    if child.is_alive():
                        child.terminate()
                        child.join(timeout=5)
    return _result(streams, measured_s, started, source, config)


def _result(streams: _Streams, measured_s: float, started: list[str], source: str, config: RigConfig) -> dict:
    us, igtl = streams.latency_ms["us"], streams.latency_ms["us_igtl"]
    health = streams.health
    return {
        "duration_s": round(measured_s, 2),
        "streams_up": started,
        "image_source": source,
        "grabber_fps": round(_rate(streams.arrivals["us"], measured_s), 2),
        "grabber_latency_p50_ms": _percentile(us, 50),
        "grabber_latency_p99_ms": _percentile(us, 99),
        "grabber_dropped": streams.dropped["us"],  # in the window; estimated from arrival gaps
        "grabber_path": "MJPEG over HTTP -> cv2.VideoCapture (FFmpeg) -> us node -> Zenoh",
        "igtl_fps": round(_rate(streams.arrivals["us_igtl"], measured_s), 2),
        "igtl_latency_p50_ms": _percentile(igtl, 50),
        "igtl_latency_p99_ms": _percentile(igtl, 99),
        "igtl_dropped": streams.dropped["us_igtl"],  # in the window; from the frame numbers
        "emulator_rate_hz": config.us.expected_rate_hz,
        "tracker_hz": round(_rate(streams.arrivals["tracker"], measured_s), 2),
        "tracker_poll_hz": config.tracker.rate_hz,
        "tracker_crc_errors": health.get("tracker", {}).get("tracker_crc_errors"),
        "ft_hz": round(_rate(streams.arrivals["ft"], measured_s), 2),
        "ft_sensor_hz": 1000.0,
        "ft_missing": health.get("ft", {}).get("ft_missing"),
        "latency_definition": "emulator render stamp -> arrival at a Zenoh subscriber in another process",
    }
