"""`tracker` and `mock_tracker` nodes end to end over Zenoh: the true flange pose on `sim/probe`
reaches `tracker/tools` through the emulator's pty, the NDI wire protocol and the driver."""

from __future__ import annotations

import time

import numpy as np

from spinemotion.bus import Bus
from spinemotion.config import NodeSpec, TrackerConfig, TrackerTool
from spinemotion.drivers.tracker.node import run as run_tracker
from spinemotion.geometry import from_quat, from_rotvec, to_quat
from spinemotion.mock_hw.device_world import RigTruth
from spinemotion.mock_hw.tracker.node import run as run_mock_tracker
from spinemotion.msgs import Pose, Quaternion, SimProbeState, ToolStatus, TrackerTools, Vector3
from spinemotion.node import NodeThread


def probe_state(T_R_F: np.ndarray) -> SimProbeState:
    q, t = to_quat(T_R_F)
    return SimProbeState(stamp_ns=time.time_ns(), in_contact=True, T_R_F=Pose(
        position=Vector3(x=t[0], y=t[1], z=t[2]), orientation=Quaternion(x=q[0], y=q[1], z=q[2], w=q[3])))


def pose_of(tool) -> np.ndarray:
    p, q = tool.T_O_T.position, tool.T_O_T.orientation
    return from_quat([q.x, q.y, q.z, q.w], [p.x, p.y, p.z])


def test_flange_pose_reaches_tracker_tools(rig_config, tmp_path):
    rig_config.tracker = TrackerConfig(url=str(tmp_path / "ndi-tracker"), rate_hz=50,
                                       tools=[TrackerTool(name="probe"), TrackerTool(name="reference")])
    rig_config.nodes = [NodeSpec(name="tracker", args={"reply_format": "tx", "timeout_s": 0.3})]
    T_R_F = from_rotvec([np.pi, 0.0, 0.2], [0.6, 0.05, 0.32])
    received: list[TrackerTools] = []
    with Bus.from_config(rig_config, "test") as bus:
        bus.subscriber("tracker/tools", TrackerTools, received.append)
        sim = bus.publisher("probe", SimProbeState, node="sim")
        with (NodeThread(run_mock_tracker, rig_config, "mock_tracker"),
              NodeThread(run_tracker, rig_config, "tracker")):
            deadline = time.monotonic() + 20.0
            while time.monotonic() < deadline and not (received and received[-1].tools[1].status == 0):
                time.sleep(0.05)  # the reference marker shows once the emulator has placed the phantom
            assert received, "no tracker/tools within 20 s"
            assert received[-1].tools[0].status == ToolStatus.TOOL_MISSING  # no sim/probe yet
            start = len(received)
            for _ in range(50):  # 1 s of the robot emulator's stream, decimated
                sim.put(probe_state(T_R_F))
                time.sleep(0.02)
            rate = (len(received) - start) / 1.0
    last = received[-1]
    probe, reference = last.tools
    assert (probe.name, reference.name) == ("probe", "reference")
    assert probe.status == ToolStatus.TOOL_OK and reference.status == ToolStatus.TOOL_OK
    expected = RigTruth().T_O_probe_marker(T_R_F)
    np.testing.assert_allclose(pose_of(probe)[:3, 3], expected[:3, 3], atol=2e-5)  # 0.01 mm on the wire
    np.testing.assert_allclose(pose_of(probe)[:3, :3], expected[:3, :3], atol=3e-4)  # 4-digit quaternion
    assert 35 <= rate <= 60
    assert 0 < time.time_ns() - last.stamp_ns < 2e9
