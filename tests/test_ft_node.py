"""`ft` and `mock_ft` nodes end to end over Zenoh: the true contact force on `sim/probe` reaches
`ft/wrench` through the socketcand emulator, python-can and the driver; `ft/cmd/tare` zeroes it."""

from __future__ import annotations

import time

import numpy as np
import pytest

from spinemotion.bus import Bus, free_port
from spinemotion.config import FtConfig, NodeSpec
from spinemotion.drivers.ft.node import run as run_ft
from spinemotion.mock_hw.ft.node import run as run_mock_ft
from spinemotion.msgs import CommandReply, Pose, Quaternion, SimpleRequest, SimProbeState, Vector3, Wrench
from spinemotion.node import NodeThread, wait_for


def pressing(force_N: float) -> SimProbeState:
    # flange z pointing down (a half turn about x); the gelatin pushes the probe up (+z_R)
    return SimProbeState(stamp_ns=time.time_ns(), in_contact=True, contact_force=Vector3(z=force_N),
                         T_R_F=Pose(position=Vector3(x=0.6, z=0.3), orientation=Quaternion(x=1.0)))


def test_contact_force_reaches_ft_wrench_and_tare(rig_config):
    rig_config.ft = FtConfig(port=free_port())
    rig_config.nodes = [NodeSpec(name="ft", args={"tare_on_start": False}),
                        NodeSpec(name="mock_ft", args={"noise_N": 0.01, "noise_Nm": 0.0002})]
    wrenches: list[Wrench] = []
    with Bus.from_config(rig_config, "test") as bus:
        bus.subscriber("ft/wrench", Wrench, wrenches.append, maxlen=10000)
        sim = bus.publisher("probe", SimProbeState, node="sim")
        with NodeThread(run_mock_ft, rig_config, "mock_ft"), NodeThread(run_ft, rig_config, "ft"):
            assert wait_for(lambda: len(wrenches) > 50, 15.0), "no ft/wrench within 15 s"
            for _ in range(10):
                sim.put(pressing(5.0))
                time.sleep(0.05)
            start, t0 = len(wrenches), time.monotonic()
            time.sleep(1.0)
            rate = (len(wrenches) - start) / (time.monotonic() - t0)
            pressed = wrenches[-200:]
            request = SimpleRequest(stamp_ns=time.time_ns(), reason="test")
            reply = bus.call("ft", "tare", request, CommandReply)
            time.sleep(0.3)
            tared = wrenches[-200:]
    assert reply.accepted and reply.done
    force = np.array([[w.force.x, w.force.y, w.force.z] for w in pressed])
    np.testing.assert_allclose(force.mean(axis=0), [0.0, 0.0, -5.0], atol=0.01)  # in the sensor frame
    assert all(w.valid and w.frame_id == "ft_sensor" for w in pressed)
    assert np.mean([w.force.z for w in tared]) == pytest.approx(0.0, abs=0.01)
    counters = [w.device_counter for w in pressed]
    assert counters == sorted(counters)
    assert rate > 500
