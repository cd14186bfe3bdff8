"""The phantom emulator node: bends on command, smoothly, and shares the bend on sim/phantom."""

from __future__ import annotations

import itertools
import threading
import time

import pytest

from spinemotion.bus import Bus
from spinemotion.mock_hw.phantom_node import BendMotion, PhantomEmulator, run
from spinemotion.msgs import CommandReply, SimBendRequest, SimPhantomState


def test_ramp_is_smooth_and_reaches_the_target():
    motion = BendMotion("flexion", 0.0, 1.0, start_s=1.0, duration_s=2.0)
    assert motion.fraction_at(0.5) == 0.0
    assert motion.fraction_at(2.0) == pytest.approx(0.5)
    assert motion.fraction_at(3.5) == 1.0
    values = [motion.fraction_at(1.0 + 0.01 * i) for i in range(201)]
    assert all(b >= a for a, b in itertools.pairwise(values))
    swing = BendMotion("left_lateral", 0.0, 0.8, oscillate=True, period_s=4.0)
    assert swing.fraction_at(2.0) == pytest.approx(0.8) and swing.fraction_at(4.0) == pytest.approx(0.0)


def test_emulator_refuses_a_direction_change_while_bent():
    clock = [0.0]
    emulator = PhantomEmulator("procedural", 3, clock=lambda: clock[0])
    assert emulator.bend(SimBendRequest(direction="left_lateral", fraction=1.0, duration_s=1.0)).accepted
    clock[0] = 2.0
    assert emulator.state().fraction == 1.0
    with pytest.raises(Exception, match="bring it to neutral first"):
        emulator.bend(SimBendRequest(direction="flexion", fraction=0.5))
    emulator.bend(SimBendRequest(direction="neutral", duration_s=0.0))
    assert emulator.state().fraction == 0.0
    with pytest.raises(Exception, match="unknown direction"):
        emulator.bend(SimBendRequest(direction="twist", fraction=0.5))


def test_node_serves_bend_and_publishes_the_state(rig_config):
    stop = threading.Event()
    node = threading.Thread(target=run, args=(rig_config, "mock_phantom", stop), daemon=True)
    node.start()
    try:
        with Bus.from_config(rig_config, "scan") as bus:
            states = bus.subscriber("sim/phantom", SimPhantomState)
            bus.wait_for_nodes({"mock_phantom"}, timeout_s=10)
            time.sleep(0.3)
            reply = bus.call("sim", "bend", SimBendRequest(direction="right_lateral", fraction=0.6,
                                                           duration_s=0.2), CommandReply)
            assert reply.accepted
            time.sleep(0.5)
            latest = states.latest()
            flexion = SimBendRequest(direction="flexion", fraction=0.5)
            rejected = bus.call("sim", "bend", flexion, CommandReply)
    finally:
        stop.set()
        node.join(timeout=5)
    assert latest is not None and latest.direction == "right_lateral"
    assert latest.fraction == pytest.approx(0.6) and latest.anatomy == "procedural"
    assert not rejected.accepted and "neutral first" in rejected.reason
