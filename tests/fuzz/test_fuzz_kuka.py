"""Fuzzed FRI datagrams (both directions) and Sunrise reply lines: only ProtocolError (or the channel's
own errors) comes out, and nothing non-finite or out of range passes as a valid value."""

from __future__ import annotations

import contextlib
import socket
import threading
from collections.abc import Iterator

import numpy as np
import pytest
from fuzzhelp import CASES, fuzz_settings, mutated, nasty_floats, run
from hypothesis import given
from hypothesis import strategies as st

from spinemotion import fuzzing
from spinemotion.drivers.kuka import fri_pb2
from spinemotion.drivers.kuka import protocol as fri
from spinemotion.drivers.kuka.sunrise import SunriseChannel, format_line
from spinemotion.errors import ProtocolError, SpinemotionError

FRI_SEEDS = fuzzing.seeds("fri")
SUNRISE_SEEDS = fuzzing.seeds("sunrise")


def _varint(value: int) -> bytes:
    value &= (1 << 64) - 1  # negative ints travel as 10-byte two's complement, as protobuf does
    out = bytearray()
    while True:
        byte, value = value & 0x7F, value >> 7
        out.append(byte | (0x80 if value else 0))
        if not value:
            return bytes(out)


def _field(tag: int, payload: bytes) -> bytes:
    return _varint(tag << 3 | 2) + _varint(len(payload)) + payload


def _monitoring(q_tau: list[list[float]] | None = None, **enums: int) -> bytes:
    """A valid monitoring message with chosen joint vectors and raw enum values (known or not)."""
    msg = fri_pb2.FRIMonitoringMessage()
    msg.ParseFromString(FRI_SEEDS[4][1:])  # COMMANDING_ACTIVE, with IPO data
    where = {"sessionState": "connectionInfo", "quality": "connectionInfo", "safetyState": "robotInfo",
             "operationMode": "robotInfo", "controlMode": "robotInfo", "driveState": "robotInfo",
             "clientCommandMode": "ipoData", "overlayType": "ipoData"}
    extra = b""
    for name, value in enums.items():
        parent = getattr(msg, where[name])
        parent.ClearField(name)
        number = parent.DESCRIPTOR.fields_by_name[name].number
        parent_number = msg.DESCRIPTOR.fields_by_name[where[name]].number
        extra += _field(parent_number, _varint(number << 3) + _varint(value))
    if q_tau is not None:
        for name, values in zip(("measuredJointPosition", "measuredTorque", "externalTorque"), q_tau,
                                strict=True):
            getattr(msg.monitorData, name).value[:] = values
    return msg.SerializePartialToString() + extra


@fuzz_settings(300)
@given(st.binary(max_size=1600), st.sampled_from([b"\0", b"\1"]))
def test_fri_random_bytes(data: bytes, direction: bytes) -> None:
    run("fri", direction + data)


@fuzz_settings(600)
@given(mutated(FRI_SEEDS, keep_prefix=1))
def test_fri_mutated_datagrams(data: bytes) -> None:
    run("fri", data)


@fuzz_settings(300)
@given(st.lists(st.lists(nasty_floats(), min_size=7, max_size=7), min_size=3, max_size=3))
def test_fri_joint_values_of_any_float(q_tau: list[list[float]]) -> None:
    run("fri", b"\0" + _monitoring(q_tau))


@fuzz_settings(200)
@given(st.sampled_from(["sessionState", "quality", "safetyState", "operationMode", "controlMode",
                        "driveState", "clientCommandMode", "overlayType"]),
       st.integers(-(1 << 31), (1 << 31) - 1))
def test_fri_enum_fields_of_any_value(name: str, value: int) -> None:
    run("fri", b"\0" + _monitoring(**{name: value}))


def test_regression_fri_non_finite_torque_is_refused() -> None:
    """Bug: NaN external torques decoded as values, and the force estimate built on them went NaN."""
    q_tau = [[0.1] * 7, [0.0] * 7, [float("nan")] + [0.0] * 6]
    with pytest.raises(ProtocolError, match=r"externalTorque.*non-finite"):
        fri.MonitoringDecoder().decode(_monitoring(q_tau), fri.MonitoringSample())


def test_regression_fri_unknown_safety_state_is_refused() -> None:
    """Bug: proto2 parks an unknown enum value among the unknown fields and reads the default, so a
    safetyState of 9 decoded as NORMAL_OPERATION."""
    with pytest.raises(ProtocolError, match=r"safetyState.*9"):
        fri.MonitoringDecoder().decode(_monitoring(safetyState=9), fri.MonitoringSample())
    with pytest.raises(ProtocolError, match=r"driveState.*7"):
        fri.MonitoringDecoder().decode(_monitoring(driveState=7), fri.MonitoringSample())
    sample = fri.MonitoringDecoder().decode(_monitoring(safetyState=2), fri.MonitoringSample())
    assert sample.safety_state == fri.SafetyState.SAFETY_STOP_LEVEL_1


@fuzz_settings(400)
@given(st.one_of(st.binary(max_size=200), mutated(SUNRISE_SEEDS)))
def test_sunrise_reply_lines(data: bytes) -> None:
    run("sunrise", data)


@fuzz_settings(200)
@given(st.dictionaries(st.sampled_from(["fri", "quality", "control", "safety", "motion", "q", "error",
                                        "force", "torque"]),
                       st.one_of(st.text(max_size=30), st.lists(nasty_floats(), max_size=8))))
def test_sunrise_reply_arguments(args: dict[str, object]) -> None:
    run("sunrise", format_line(7, "done", args))


class _ScriptedApp:
    """A TCP peer in the Sunrise application's place that answers each request line with the next
    scripted reply (the request's id substituted for `{id}`)."""

    def __init__(self) -> None:
        self.replies: list[bytes] = []
        self._server = socket.create_server(("127.0.0.1", 0))
        self.port = self._server.getsockname()[1]
        threading.Thread(target=self._serve, daemon=True).start()

    def _serve(self) -> None:
        while True:
            try:
                conn, _ = self._server.accept()
            except OSError:
                return
            with contextlib.suppress(OSError), conn, conn.makefile("rb") as lines:
                for line in lines:
                    reply = self.replies.pop(0) if self.replies else b"{id} done\n"
                    conn.sendall(reply.replace(b"{id}", line.split(b" ", 1)[0]))

    def close(self) -> None:
        self._server.close()


@pytest.fixture(scope="module")
def scripted_app() -> Iterator[_ScriptedApp]:
    app = _ScriptedApp()
    yield app
    app.close()


@fuzz_settings(150)
@given(reply=st.one_of(mutated([b"{id} done fri=IDLE quality=POOR control=position safety=NORMAL_OPERATION"
                                 b" motion=idle q=0.0,0.1,0.2,0.3,0.4,0.5,0.6\n",
                                 b"{id} done force=1.0,2.0,3.0 torque=0.1,0.2,0.3\n",
                                 b"{id} error joint%204%20limit\n"]),
                       st.binary(max_size=120).map(lambda b: b"{id} " + b + b"\n")))
def test_sunrise_channel_over_tcp(scripted_app: _ScriptedApp, reply: bytes) -> None:
    """The real client over loopback TCP: a reply either parses into checked values or raises the
    channel's own error; a reply without its newline is a timeout, never a hang."""
    CASES["sunrise"] += 1
    scripted_app.replies[:] = [reply, reply]
    with SunriseChannel("127.0.0.1", scripted_app.port, timeout_s=0.05, reconnect_attempts=0) as channel:
        try:
            status = channel.status()
            assert status.q.shape == (7,) and np.all(np.isfinite(status.q))
        except SpinemotionError as err:
            assert str(err)
        try:
            wrench = channel.external_wrench()
            assert wrench.shape == (6,) and np.all(np.isfinite(wrench))
        except SpinemotionError as err:
            assert str(err)


def test_regression_sunrise_force_reply_without_force(scripted_app: _ScriptedApp) -> None:
    """Bug: a `done` reply to `force` without `force=` escaped external_wrench() as a KeyError."""
    scripted_app.replies[:] = [b"{id} done torque=0.1,0.2,0.3\n"]
    with SunriseChannel("127.0.0.1", scripted_app.port, timeout_s=0.5) as channel, \
            pytest.raises(ProtocolError, match="force reply lacks 'force'"):
        channel.external_wrench()


def test_regression_fri_command_with_non_finite_wrench() -> None:
    """Bug (found by atheris): the controller side checked joint values for NaN/inf, not the wrench."""
    data = fri.CommandEncoder().encode(1, 1, np.zeros(7), wrench=np.array([0, 0, 0, 0, np.inf, 0.0]))
    with pytest.raises(ProtocolError, match="cartesianWrenchFeedForward: non-finite"):
        fri.CommandDecoder().decode(data)
