"""The monitor sees nodes come and go and shows the latest of each stream it subscribes to."""

from __future__ import annotations

import time

from rich.console import Console

from spinemotion.bus import Bus
from spinemotion.monitor import MonitorModel, attach, render
from spinemotion.msgs import RobotState, ScanState, Vector3, Wrench
from spinemotion.node import NodeRuntime


def _text(model: MonitorModel, rig: str) -> str:
    console = Console(width=160, record=True, file=open("/dev/null", "w"))  # noqa: SIM115
    console.print(render(model, rig))
    return console.export_text()


def test_monitor_shows_nodes_streams_and_trips(rig_config):
    model = MonitorModel()
    with Bus.from_config(rig_config, "monitor") as bus:
        attach(bus, model)
        with NodeRuntime(rig_config, "robot") as robot:
            robot.status = "ok"
            state = robot.bus.publisher("state", RobotState)
            wrench = robot.bus.publisher("wrench", Wrench, node="ft")
            scan = robot.bus.publisher("state", ScanState, node="scan")
            time.sleep(0.5)
            for _ in range(20):
                state.put(RobotState(stamp_ns=time.time_ns(), session_state=4, quality=3,
                                     joint_position=[0.0] * 7, probe_force=Vector3(z=-5.0)))
                wrench.put(Wrench(stamp_ns=time.time_ns(), force=Vector3(z=-5.0), valid=True))
                time.sleep(0.01)
            scan.put(ScanState(stamp_ns=time.time_ns(), step="sweep_left_lateral", status="error",
                               trip_reason="contact force 16.2 N above the 15.0 N limit"))
            robot.publish_health()
            time.sleep(0.5)
            text = _text(model, rig_config.rig)
        deadline = time.monotonic() + 5
        while "robot" in model.alive and time.monotonic() < deadline:
            time.sleep(0.05)
    assert "COMMANDING_ACTIVE EXCELLENT" in text
    assert "|F|=5.00 N" in text
    assert "sweep_left_lateral: error" in text
    assert "TRIP: contact force 16.2 N above the 15.0 N limit" in text
    assert "robot" in model.health and model.health["robot"].status == "ok"
    assert "robot" not in model.alive
    assert "node robot went away" in model.warnings
