"""Fuzzed bus payloads over real Zenoh sessions on loopback, and fuzzed key expressions: every sample is
delivered, or counted as a decode error or a schema mismatch; no callback sees an exception."""

from __future__ import annotations

import time
from collections.abc import Iterator

import pytest
from fuzzhelp import CASES, fuzz_settings, mutated, run
from hypothesis import given
from hypothesis import strategies as st

from spinemotion import fuzzing
from spinemotion.bus import Bus
from spinemotion.errors import BusError
from spinemotion.keys import KeyLayout, check_chunk
from spinemotion.msgs import MESSAGE_TYPES, RobotState

SEEDS = fuzzing.seeds("bus")
SCHEMAS = [*sorted(MESSAGE_TYPES), None, "spinemotion.msgs.Nope", "", "x" * 300]


def _robot_state_seeds() -> list[bytes]:
    msg = RobotState(stamp_ns=time.time_ns(), sequence=3, joint_position=[0.1] * 7, joint_torque=[1.0] * 7)
    return [msg.SerializeToString()]


@fuzz_settings(400)
@given(st.one_of(st.binary(max_size=300), mutated(SEEDS, keep_prefix=1)))
def test_payload_decode_step(data: bytes) -> None:
    run("bus", data)


@pytest.fixture(scope="module")
def pair(rig_config_module) -> Iterator[tuple[Bus, Bus]]:
    a = Bus.from_config(rig_config_module, "fuzzer")
    b = Bus.from_config(rig_config_module, "listener")
    time.sleep(0.3)
    yield a, b
    b.close()
    a.close()


@pytest.fixture(scope="module")
def rig_config_module():
    import uuid

    from spinemotion.bus import free_port
    from spinemotion.config import RigConfig, ZenohSettings

    return RigConfig(rig=f"f{uuid.uuid4().hex[:8]}", zenoh=ZenohSettings(hub=f"tcp/127.0.0.1:{free_port()}"))


@pytest.fixture(scope="module")
def listening(pair: tuple[Bus, Bus]) -> tuple[Bus, Bus, list[RobotState]]:
    a, b = pair
    got: list[RobotState] = []
    b.subscriber("robot/state", RobotState, callback=got.append)
    time.sleep(0.3)
    return a, b, got


def _handled(bus: Bus, got: list) -> int:
    c = bus.counters
    return len(got) + c.decode_errors + c.schema_mismatches


@fuzz_settings(120)
@given(st.one_of(st.binary(max_size=400), mutated(_robot_state_seeds())), st.sampled_from(SCHEMAS))
def test_payloads_over_zenoh(listening: tuple[Bus, Bus, list[RobotState]], payload: bytes,
                             schema: str | None) -> None:
    """A real publisher's raw put reaches the real Subscriber: delivered or counted, always one of them."""
    CASES["bus"] += 1
    a, b, got = listening
    before, callback_errors = _handled(b, got), b.counters.callback_errors
    try:
        a.put_raw(a.keys.stream_key("robot/state"), payload, schema or None)
    except BusError as err:  # a schema name Zenoh cannot carry: refused before it reaches the wire
        assert "exceeds" in str(err)
        return
    deadline = time.monotonic() + 5.0
    while _handled(b, got) == before and time.monotonic() < deadline:
        time.sleep(0.002)
    assert _handled(b, got) == before + 1, "a sample was neither delivered nor counted"
    assert b.counters.callback_errors == callback_errors


@fuzz_settings(300)
@given(st.text(max_size=40))
def test_key_chunks(text: str) -> None:
    """A chunk passes only when it is the documented alphabet from end to end."""
    CASES["bus"] += 1
    try:
        assert check_chunk(text) == text
    except BusError as err:
        assert text in str(err) or repr(text) in str(err)
        return
    assert all(c in "abcdefghijklmnopqrstuvwxyz0123456789_-" for c in text) and text[:1] not in "_-"


@fuzz_settings(200)
@given(st.lists(st.text(alphabet="ab1_-/*$@\n", max_size=6), min_size=1, max_size=6).map("/".join))
def test_key_parsing(key: str) -> None:
    CASES["bus"] += 1
    try:
        parsed = KeyLayout("mock").parse(f"spinemotion/{key}")
    except BusError:
        return
    assert KeyLayout(parsed.rig).key(parsed.node, parsed.stream) == f"spinemotion/{key}"


def test_regression_key_chunk_with_trailing_newline_is_refused() -> None:
    """Bug: the chunk pattern ended in `$`, which also matches before a final newline, so a rig name
    "mock\\n" passed and built keys with a newline in them."""
    with pytest.raises(BusError, match="malformed"):
        check_chunk("mock\n")
    with pytest.raises(BusError):
        KeyLayout("mock\n")


def test_regression_overlong_schema_is_refused_before_zenoh(pair: tuple[Bus, Bus]) -> None:
    """Bug: put_raw with a schema name over 255 bytes made Zenoh panic (PanicException, a
    BaseException) and poisoned the session's transport."""
    a, _ = pair
    with pytest.raises(BusError, match="exceeds 255"):
        a.put_raw(a.keys.stream_key("robot/state"), b"", "x" * 256)
    a.put_raw(a.keys.stream_key("robot/state"), b"", "x" * 255)
