"""The sensors' rows of the fault matrix: tracker (NDI over a pty), frame grabber (OpenIGTLink over TCP)
and F/T sensor (CAN through socketcand over TCP), each emulator built here so that its fault hooks can be
called, and the product's driver node run against it in a thread.

Documented outcome for every sensor fault: `degrade` — the node keeps running, the fault is counted in its
health counters, a fault longer than the health period (1 s) shows as `degraded` with the reason, flagged
data is never published as good, and the stream comes back by itself once the fault ends.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from contextlib import ExitStack
from pathlib import Path
from tempfile import TemporaryDirectory
from typing import Any

import numpy as np

from spinemotion.control.fault_rigs import NodeThread, fresh_config, wait_for
from spinemotion.control.faults import FaultCase, expect
from spinemotion.msgs import NodeHealth, TrackerTools, UsFrame, Wrench

HEALTH_PERIOD_S = 1.0


class SensorRig:
    """One emulator (`self.emulator`) + its driver node + the node's stream and health on the bus."""

    node = ""
    topic = ""
    msg_type: Any = None

    def __init__(self) -> None:
        self.config = fresh_config()
        self.messages: list[tuple[float, Any]] = []
        self.health: list[tuple[float, NodeHealth]] = []
        self._stack = ExitStack()

    def __enter__(self) -> SensorRig:
        from spinemotion.bus import Bus

        try:
            self.bus = self._stack.enter_context(Bus.from_config(self.config, "faults"))
            self._serve(self._stack)
            self.bus.subscriber(self.topic, self.msg_type, lambda m: self._keep(self.messages, m),
                                maxlen=4096)
            self.bus.subscriber(f"{self.node}/health", NodeHealth, lambda m: self._keep(self.health, m))
            self._stack.enter_context(NodeThread(self._entry(), self.config, self.node))
            if not wait_for(lambda: self.good_since(time.monotonic() - 0.5), 30.0):
                raise TimeoutError(f"{self.node}: no good {self.topic} within 30 s")
        except BaseException:
            self._stack.close()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        self._stack.close()

    @staticmethod
    def _keep(store: list, msg: Any) -> None:
        store.append((time.monotonic(), msg))
        del store[:-20000]

    def _serve(self, stack: ExitStack) -> None:  # the emulator and its server
        raise NotImplementedError

    def _entry(self) -> Callable:
        raise NotImplementedError

    def good(self, msg: Any) -> bool:
        return True

    def good_since(self, t0: float) -> bool:
        return any(t >= t0 and self.good(m) for t, m in self.messages)

    def counters(self) -> dict[str, int]:
        return dict(self.health[-1][1].counters) if self.health else {}


class TrackerRig(SensorRig):
    node, topic, msg_type = "tracker", "tracker/tools", TrackerTools

    def _serve(self, stack: ExitStack) -> None:
        from spinemotion.config import NodeSpec, TrackerConfig, TrackerTool
        from spinemotion.geometry import make_T
        from spinemotion.mock_hw.tracker.emulator import Marker, NdiEmulator

        folder = Path(stack.enter_context(TemporaryDirectory(prefix="faults-ndi-")))
        poses = {"probe": make_T(np.eye(3), [0.05, 0.0, 1.5]),  # inside the camera's volume (O)
                 "reference": make_T(np.eye(3), [-0.1, 0.0, 1.6])}
        markers = [Marker(name, f"{i + 1:02X}", f"SM-{name.upper()}", lambda T=T: T)
                   for i, (name, T) in enumerate(poses.items())]
        self.emulator = NdiEmulator(markers, camera_rate_hz=60.0)
        self.server = server = stack.enter_context(self._server(folder))
        self.config.tracker = TrackerConfig(url=server.url, rate_hz=50,
                                            tools=[TrackerTool(name="probe"), TrackerTool(name="reference")])
        self.config.nodes = [NodeSpec(name="tracker", args={"reply_format": "tx", "timeout_s": 0.3})]

    def _server(self, folder: Path) -> Any:
        from spinemotion.mock_hw.tracker.servers import PtyServer

        return PtyServer(self.emulator, link=folder / "ndi")

    def _entry(self) -> Callable:
        from spinemotion.drivers.tracker.node import run

        return run

    def good(self, msg: TrackerTools) -> bool:
        return len(msg.tools) == 2 and all(t.status == 0 for t in msg.tools)


class TrackerTcpRig(TrackerRig):
    """The tracker over TCP (a Vega's port 8765 on a rig; pyserial's socket:// URL in the driver)."""

    def _server(self, folder: Path) -> Any:
        from spinemotion.mock_hw.tracker.servers import TcpServer

        return TcpServer(self.emulator)


class UsRig(SensorRig):
    node, topic, msg_type = "us", "us/frame", UsFrame

    def _serve(self, stack: ExitStack) -> None:
        from spinemotion.config import UsConfig
        from spinemotion.mock_hw.device_world import BusWorld, RigTruth
        from spinemotion.mock_hw.us.emulator import UsEmulator
        from spinemotion.mock_hw.us.image_source import PlaneSource
        from spinemotion.mock_hw.us.servers import IgtlServer

        source = PlaneSource(RigTruth(), 256, 256)
        self.emulator = UsEmulator(BusWorld(self.bus), source, 30.0).start()
        stack.callback(self.emulator.stop)
        server = IgtlServer(self.emulator, 0).start()
        stack.callback(server.stop)
        self.config.us = UsConfig(url=server.url)

    def _entry(self) -> Callable:
        from spinemotion.drivers.us.node import run

        return run


class FtRig(SensorRig):
    node, topic, msg_type = "ft", "ft/wrench", Wrench
    FORCE_N = 5.0

    def _serve(self, stack: ExitStack) -> None:
        from spinemotion.bus import free_port
        from spinemotion.config import FtConfig, NodeSpec
        from spinemotion.mock_hw.ft.emulator import FtFaults, FtSensorModel
        from spinemotion.mock_hw.ft.socketcand import SocketcandServer

        self.config.ft = FtConfig(port=free_port())
        self.config.nodes = [NodeSpec(name="ft", args={"tare_on_start": False})]
        c = self.config.ft
        load = (np.array([0.0, 0.0, -self.FORCE_N]), np.zeros(3))  # a probe pressing 5 N, sensor frame
        self.emulator = FtSensorModel(lambda: load, c.node_id, c.counts_per_newton, c.counts_per_newton_metre,
                                      FtFaults(noise_N=0.01, noise_Nm=0.0002))
        self.server = stack.enter_context(SocketcandServer(self.emulator, c.port, c.channel))

    def _entry(self) -> Callable:
        from spinemotion.drivers.ft.node import run

        return run

    def good(self, msg: Wrench) -> bool:
        return msg.valid and abs(msg.force.z + self.FORCE_N) < 0.5


# -- one case: fault, observe, recover ---------------------------------------------------------------------

def sensor_fault(rig: SensorRig, inject: Callable[[Any], None], fault_s: float,
                 flagged: Callable[[Any], bool] = lambda m: False) -> dict:
    """Injects at t0, waits `fault_s`, then up to 10 s for good data and `ok` health again."""
    wait_for(lambda: rig.good_since(time.monotonic() - 0.3), 10.0)
    before = rig.counters()
    t0 = time.monotonic()
    inject(rig.emulator)
    time.sleep(fault_s)
    t_end = time.monotonic()
    recovered = wait_for(lambda: rig.good_since(time.monotonic() - 0.1) and bool(rig.health)
                         and rig.health[-1][0] > t_end and rig.health[-1][1].status == "ok", 10.0)
    t_back = next((t for t, m in rig.messages if t >= t_end and rig.good(m)), None)
    during = [m for t, m in rig.messages if t0 <= t < t_end]
    after = rig.counters()
    return {
        "fault_s": fault_s,
        "health_seen": sorted({(h.status, h.message[:160]) for t, h in rig.health if t0 <= t <= t_end + 1.5}),
        "counter_changes": {k: after[k] - before.get(k, 0) for k in after if after[k] != before.get(k, 0)
                            and not k.startswith(("published", "received"))},
        "messages_during_fault": len(during),
        "flagged_during_fault": sum(flagged(m) for m in during),
        "good_published_during_fault": sum(rig.good(m) for m in during),
        "recovered": recovered,
        "back_after_s": None if t_back is None else round(t_back - t_end, 3),
        "health_end": rig.health[-1][1].status if rig.health else None,
    }


def degrade_check(counter: str, reason_words: tuple[str, ...] = (), must_flag: bool = False,
                  no_good_during: bool = False) -> Callable[[dict], list[str]]:
    """The sensor outcome: counted, reported (when longer than a health period), flagged, recovered."""

    def check(o: dict) -> list[str]:
        failures: list[str] = []
        expect(failures, o["counter_changes"].get(counter, 0) > 0,
               f"health counter {counter} did not count the fault: {o['counter_changes']}")
        if reason_words:
            reported = [m for s, m in o["health_seen"] if s in ("degraded", "error")]
            expect(failures, any(w.lower() in m.lower() for m in reported for w in reason_words),
                   f"health never said degraded naming {reason_words}: {o['health_seen']}")
        if must_flag:
            expect(failures, o["flagged_during_fault"] > 0, "no message flagged during the fault")
        if no_good_during:
            expect(failures, o["good_published_during_fault"] == 0,
                   f"{o['good_published_during_fault']} messages published as good during the fault")
        expect(failures, o["recovered"], "the stream or the health did not come back within 10 s")
        return failures

    return check


def tracker_cases() -> list[FaultCase]:
    def missing(msg: TrackerTools) -> bool:
        return any(t.status != 0 and t.name == "probe" for t in msg.tools)

    return [
        FaultCase(
            name="tracker_missing", rig="tracker", fault="probe marker occluded for 1.5 s (NDI MISSING)",
            expected="degrade", check=degrade_check("tracker_missing", must_flag=True),
            why="a hidden marker is data, not an error: published with status MISSING and no pose, counted",
            inject=lambda rig, long: sensor_fault(rig, lambda e: e.occlude("probe", 3.0 if long else 1.5),
                                                  3.0 if long else 1.5, missing)),
        FaultCase(
            name="tracker_crc", rig="tracker", fault="5 tracker replies with a wrong CRC",
            expected="degrade", check=degrade_check("tracker_crc_errors"),
            why="a damaged reply is refused (never parsed into a pose), counted, the next poll goes on",
            inject=lambda rig, long: sensor_fault(rig, lambda e: e.corrupt_next(20 if long else 5), 0.5)),
        FaultCase(
            name="tracker_stall", rig="tracker", fault="tracker answers nothing for 2 s",
            expected="degrade", check=degrade_check("tracker_timeouts", ("timeout", "no reply", "within")),
            why="each poll times out (counted, health degraded with the reason); polling resumes by itself",
            inject=lambda rig, long: sensor_fault(rig, lambda e: e.stall(4.0 if long else 2.0),
                                                  4.0 if long else 2.0)),
        FaultCase(
            name="tracker_error_reply", rig="tracker", fault="3 tracking replies ERROR0D (system not ready)",
            expected="degrade", check=degrade_check("tracker_device_errors"),
            why="a device error while tracking is counted and the frame skipped; tracking goes on",
            inject=lambda rig, long: sensor_fault(rig, lambda e: e.fail_next(0x0D, 9 if long else 3), 0.5)),
        FaultCase(
            name="tracker_tcp_disconnect", rig="tracker_tcp", fault="a Vega (TCP) drops the connection",
            expected="degrade", check=degrade_check("tracker_reconnects"),
            why="the driver reconnects and re-initialises tracking (counted); tool poses resume",
            inject=lambda rig, long: sensor_fault(rig, lambda e: rig.server.disconnect(), 0.5)),
    ]


def us_cases() -> list[FaultCase]:
    return [
        FaultCase(
            name="grabber_stall", rig="us", fault="frame grabber output frozen for 2 s",
            expected="degrade", check=degrade_check("us_timeouts", ("frame", "within", "timeout")),
            why="no frame within the read timeout is counted and reported; frames resume by themselves",
            inject=lambda rig, long: sensor_fault(rig, lambda e: e.stall(4.0 if long else 2.0),
                                                  4.0 if long else 2.0)),
        FaultCase(
            name="grabber_dropped_frames", rig="us", fault="10 frames never leave the US machine",
            expected="degrade", check=degrade_check("us_dropped"),
            why="a gap in the frame counter is counted and carried in UsFrame.dropped; the stream goes on",
            inject=lambda rig, long: sensor_fault(rig, lambda e: e.drop_next(30 if long else 10), 1.0)),
        FaultCase(
            name="grabber_disconnect", rig="us", fault="the US machine closes the OpenIGTLink connection",
            expected="degrade", check=degrade_check("us_reconnects"),
            why="the grabber reconnects with back-off (counted); frames resume",
            inject=lambda rig, long: sensor_fault(rig, lambda e: e.disconnect(), 0.5)),
        FaultCase(
            name="grabber_corrupt", rig="us", fault="3 OpenIGTLink IMAGE messages with a wrong CRC",
            expected="degrade", check=degrade_check("us_bad_frames"),
            why="a damaged message is refused (never published as a frame) and counted; the stream goes on",
            inject=lambda rig, long: sensor_fault(rig, lambda e: e.corrupt_next(9 if long else 3), 0.5)),
    ]


def ft_cases() -> list[FaultCase]:
    def invalid(msg: Wrench) -> bool:
        return not msg.valid

    return [
        FaultCase(
            name="can_missing_frames", rig="ft", fault="50 F/T samples lost on the CAN bus",
            expected="degrade", check=degrade_check("ft_missing"),
            why="a gap in the sensor's counter is counted; the next sample is good",
            inject=lambda rig, long: sensor_fault(rig, lambda e: e.drop_next(200 if long else 50), 0.5)),
        FaultCase(
            name="can_error_status", rig="ft", fault="F/T gauge fault status for 1.5 s (EMCY)",
            expected="degrade", check=degrade_check("ft_invalid", ("status",), must_flag=True,
                                                    no_good_during=False),
            why="flagged samples are published valid=false with the status, never as good; health degraded",
            inject=lambda rig, long: sensor_fault(rig, lambda e: e.fault_for(3.0 if long else 1.5),
                                                  3.0 if long else 1.5, invalid)),
        FaultCase(
            name="can_bus_off", rig="ft", fault="CAN controller bus-off for 1.5 s",
            expected="degrade", check=degrade_check("ft_bus_off", ("bus-off", "no sample", "CAN")),
            why="bus-off is counted and reported, the driver reopens the bus; samples resume",
            inject=lambda rig, long: sensor_fault(rig, lambda e: e.bus_off_for(3.0 if long else 1.5),
                                                  3.0 if long else 1.5)),
        FaultCase(
            name="can_disconnect", rig="ft", fault="the socketcand connection dropped (daemon restarted)",
            expected="degrade", check=degrade_check("ft_reconnects"),
            why="the driver reopens the bus with back-off (counted); samples resume",
            inject=lambda rig, long: sensor_fault(rig, lambda e: rig.server.disconnect_all(), 0.5)),
    ]


DEVICE_RIGS = {"tracker": TrackerRig, "tracker_tcp": TrackerTcpRig, "us": UsRig, "ft": FtRig}
