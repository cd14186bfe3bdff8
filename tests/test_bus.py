"""The bus over real Zenoh sessions on loopback: typed streams, bad payloads, commands, liveliness."""

from __future__ import annotations

import multiprocessing as mp
import time

import pytest

from spinemotion.bus import Bus, schema_of
from spinemotion.errors import BusError, CommandRejected, DeviceTimeoutError
from spinemotion.keys import KeyLayout
from spinemotion.msgs import CommandReply, NodeHealth, RobotState, SimpleRequest


def wait_until(predicate, timeout_s: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.01)
    return predicate()


@pytest.fixture
def pair(rig_config):
    a = Bus.from_config(rig_config, "alpha")
    b = Bus.from_config(rig_config, "beta")
    time.sleep(0.3)
    yield a, b
    b.close()
    a.close()


def _publish_from_child(settings, rig, count):
    with Bus(settings, rig, "child") as bus:
        pub = bus.publisher("state", RobotState, node="robot")
        time.sleep(0.8)
        for i in range(count):
            pub.put(RobotState(stamp_ns=time.time_ns(), sequence=i, joint_position=[0.1 * i] * 7))
            time.sleep(0.002)
        time.sleep(0.5)


def test_typed_stream_between_two_processes(rig_config):
    with Bus.from_config(rig_config, "parent") as bus:
        sub = bus.subscriber("robot/state", RobotState)
        child = mp.get_context("spawn").Process(
            target=_publish_from_child, args=(rig_config.zenoh, rig_config.rig, 50))
        child.start()
        got = [sub.get(timeout_s=15.0) for _ in range(50)]
        child.join(timeout=10)
    assert [m.sequence for m in got] == list(range(50))
    assert got[7].joint_position == pytest.approx([0.7] * 7)
    assert child.exitcode == 0


def test_bad_payloads_are_counted_and_dropped_never_fatal(pair):
    a, b = pair
    received = []
    b.subscriber("robot/state", RobotState, received.append)
    pub = a.publisher("state", RobotState, node="robot")
    time.sleep(0.3)  # let the subscription reach the publisher's session
    key = a.keys.key("robot", "state")
    a.put_raw(key, b"\xff\xff\xff\xff not protobuf", "spinemotion.msgs.RobotState")
    a.put_raw(key, NodeHealth(node="x").SerializeToString(), "spinemotion.msgs.NodeHealth")
    pub.put(RobotState(stamp_ns=1, sequence=42))
    assert wait_until(lambda: received)
    assert [m.sequence for m in received] == [42]
    assert b.counters.decode_errors == 1
    assert b.counters.schema_mismatches == 1


def test_a_latest_subscriber_gives_the_newest_message_and_counts_bad_ones(pair):
    """`latest_subscriber` (the emulators' `sim/probe`): the newest message, decoded when read, the
    same object until a newer one comes; a bad newest payload is counted and the last good one kept."""
    a, b = pair
    latest = b.latest_subscriber("robot/state", RobotState)
    pub = a.publisher("state", RobotState, node="robot")
    time.sleep(0.3)
    assert latest.latest() is None
    for i in range(50):
        pub.put(RobotState(stamp_ns=i, sequence=i))
    assert wait_until(lambda: (m := latest.latest()) is not None and m.sequence == 49)
    newest = latest.latest()
    assert latest.latest() is newest and latest.received < 50  # the ring kept the newest only
    key = a.keys.key("robot", "state")
    a.put_raw(key, b"\xff\xff\xff\xff not protobuf", "spinemotion.msgs.RobotState")
    assert wait_until(lambda: latest.latest() is newest and b.counters.decode_errors == 1)
    a.put_raw(key, NodeHealth(node="x").SerializeToString(), "spinemotion.msgs.NodeHealth")
    assert wait_until(lambda: latest.latest() is newest and b.counters.schema_mismatches == 1)
    pub.put(RobotState(stamp_ns=50, sequence=50))
    assert wait_until(lambda: latest.latest().sequence == 50)


def test_a_failing_callback_is_counted_and_the_subscriber_lives_on(pair):
    a, b = pair
    seen = []

    def callback(msg):
        seen.append(msg.sequence)
        if msg.sequence == 0:
            raise RuntimeError("boom")

    b.subscriber("robot/state", RobotState, callback)
    pub = a.publisher("state", RobotState, node="robot")
    time.sleep(0.2)
    pub.put(RobotState(sequence=0))
    pub.put(RobotState(sequence=1))
    assert wait_until(lambda: len(seen) == 2)
    assert b.counters.callback_errors == 1


def test_publisher_refuses_the_wrong_type(pair):
    a, _ = pair
    with pytest.raises(BusError, match="expected RobotState"):
        a.publisher("state", RobotState, node="robot").put(NodeHealth())


def test_commands_reply_reject_fail_and_time_out(pair):
    a, b = pair

    def hold(request: SimpleRequest) -> CommandReply:
        if request.reason == "refuse":
            raise CommandRejected("hold", "robot is not commanding")
        if request.reason == "crash":
            raise ValueError("handler bug")
        if request.reason == "slow":
            time.sleep(1.0)
        return CommandReply(stamp_ns=time.time_ns(), accepted=True, reason=request.reason)

    b.serve("hold", SimpleRequest, CommandReply, hold)
    time.sleep(0.2)
    ok = a.call("beta", "hold", SimpleRequest(reason="test"), CommandReply)
    assert ok.accepted and ok.reason == "test"
    rejected = a.call("beta", "hold", SimpleRequest(reason="refuse"), CommandReply)
    assert not rejected.accepted and rejected.reason == "robot is not commanding"
    with pytest.raises(BusError, match="ValueError: handler bug"):
        a.call("beta", "hold", SimpleRequest(reason="crash"), CommandReply)
    with pytest.raises(DeviceTimeoutError, match=r"no reply within 0\.3 s"):
        a.call("beta", "hold", SimpleRequest(reason="slow"), CommandReply, timeout_s=0.3)
    with pytest.raises(DeviceTimeoutError, match=r"no node serves it within 1 s \(is the nobody node"):
        a.call("nobody", "hold", SimpleRequest(), CommandReply, timeout_s=1.0)
    assert b.counters.queries_served >= 2


def test_liveliness_shows_which_nodes_are_up(rig_config):
    with Bus.from_config(rig_config, "monitor") as monitor:
        events = []
        monitor.watch_alive(lambda node, alive: events.append((node, alive)))
        robot = Bus.from_config(rig_config, "robot")
        assert wait_until(lambda: "robot" in monitor.alive_nodes(timeout_s=0.3))
        robot.close()
        robot.close()  # safe twice
        assert wait_until(lambda: "robot" not in monitor.alive_nodes(timeout_s=0.3))
        assert wait_until(lambda: ("robot", False) in events)
        assert ("robot", True) in events


@pytest.mark.parametrize("bad", ["Robot", "robot/*", "ro bot", "", "@alive", "a$b"])
def test_malformed_keys_are_refused(bad):
    layout = KeyLayout("mock")
    with pytest.raises(BusError, match="malformed"):
        layout.key(bad, "state")
    with pytest.raises(BusError, match="malformed"):
        layout.parse(f"spinemotion/mock/{bad}/x" if bad else "spinemotion/mock")


def test_key_layout_round_trips():
    layout = KeyLayout("rig1")
    key = layout.command_key("robot", "move_to")
    assert key == "spinemotion/rig1/robot/cmd/move_to"
    parsed = layout.parse(key)
    assert (parsed.rig, parsed.node, parsed.stream) == ("rig1", "robot", "cmd/move_to")
    assert schema_of("application/protobuf;spinemotion.msgs.RobotState") == "spinemotion.msgs.RobotState"
    assert schema_of("text/plain") is None
