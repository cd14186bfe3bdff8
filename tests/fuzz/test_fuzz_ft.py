"""Fuzzed CAN frames and socketcand text into the F/T sensor driver: a frame is decoded, counted as
malformed, or raises the driver's own error; no sample with a non-finite value or stamp comes out."""

from __future__ import annotations

import contextlib
import socket
import threading
import time
from collections.abc import Iterator

import can
import numpy as np
import pytest
from fuzzhelp import CASES, fuzz_settings, mutated, run
from hypothesis import given
from hypothesis import strategies as st

from spinemotion import fuzzing
from spinemotion.drivers.ft import protocol as ftp
from spinemotion.drivers.ft.can_sensor import CanFtSensor
from spinemotion.errors import SpinemotionError

FT_SEEDS = fuzzing.seeds("ft")
FRAME_SEEDS = fuzzing.seeds("ft_frames")
STAMPS = st.one_of(st.sampled_from(["nan", "inf", "-inf", "1e300", "-1", "0.0", "1e-300", "NaN", ""]),
                   st.floats(allow_nan=True, allow_infinity=True).map(repr),
                   st.just("now"))


@fuzz_settings(300)
@given(st.one_of(st.binary(max_size=12), mutated(FRAME_SEEDS)))
def test_can_frames(data: bytes) -> None:
    run("ft_frames", data)


@fuzz_settings(300)
@given(st.one_of(st.binary(max_size=200), mutated(FT_SEEDS)))
def test_socketcand_text(data: bytes) -> None:
    run("ft", data)


def _frame(can_id: str, stamp: str, data_hex: str) -> str:
    stamp = f"{time.time():.6f}" if stamp == "now" else stamp
    return f"< frame {can_id} {stamp} {data_hex} >"


@fuzz_settings(200)
@given(st.sampled_from(["181", "281", "081", "581", "701", "000", "1FFFFFFF"]), STAMPS,
       st.binary(max_size=9).map(lambda b: b.hex().upper()))
def test_socketcand_frames_of_any_stamp_and_data(can_id: str, stamp: str, data_hex: str) -> None:
    pdo = ftp.encode_pdo((10, 20, 30), 0, 3).hex().upper()
    text = _frame(can_id, stamp, data_hex) + _frame("181", stamp, pdo) + _frame("281", stamp, pdo)
    run("ft", text.encode())


class _ScriptedSocketcand:
    """A socketcand peer on loopback TCP: the handshake python-can expects, then whatever is pushed."""

    def __init__(self) -> None:
        self._server = socket.create_server(("127.0.0.1", 0))
        self.port = self._server.getsockname()[1]
        self._client: socket.socket | None = None
        self._raw = threading.Event()
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self) -> None:
        while True:
            try:
                conn, _ = self._server.accept()
            except OSError:
                return
            threading.Thread(target=self._serve, args=(conn,), daemon=True).start()

    def _serve(self, conn: socket.socket) -> None:
        with contextlib.suppress(OSError), conn:
            conn.sendall(b"< hi >")
            while data := conn.recv(4096):
                if b"open" in data or b"rawmode" in data:
                    conn.sendall(b"< ok >")
                if b"rawmode" in data:
                    time.sleep(0.05)
                    self._client = conn
                    self._raw.set()

    def push(self, text: str) -> None:
        assert self._raw.wait(2.0), "no client in raw mode"
        with contextlib.suppress(OSError):
            self._client.sendall(text.encode("ascii", errors="replace"))

    def close(self) -> None:
        self._server.close()


@pytest.fixture(scope="module")
def sensor_and_peer() -> Iterator[tuple[CanFtSensor, _ScriptedSocketcand]]:
    peer = _ScriptedSocketcand()
    sensor = CanFtSensor(lambda: can.Bus(interface="socketcand", channel="can0", host="127.0.0.1",
                                         port=peer.port), max_failures=2)
    yield sensor, peer
    sensor.shutdown()
    peer.close()


SENTINEL = ftp.encode_pdo((1234, 0, 0), 0, 200).hex().upper()


def _exchange(sensor: CanFtSensor, peer: _ScriptedSocketcand, text: str) -> None:
    """Pushes the fuzzed text and a known sample; reads until the known sample comes back. Every read
    either yields a checked sample or raises the driver's own error (then the sentinel is sent again,
    since a reconnect starts a new connection)."""
    sentinel = _frame("181", "now", SENTINEL) + _frame("281", "now", SENTINEL)
    peer.push(text + sentinel)
    for _ in range(12):
        try:
            sample = sensor.read(timeout_s=0.2)
        except SpinemotionError as err:
            assert str(err)
            peer.push(sentinel)
            continue
        assert np.all(np.isfinite(sample.force)) and np.all(np.isfinite(sample.torque))
        assert isinstance(sample.stamp_ns, int) and abs(sample.stamp_ns - time.time_ns()) < 5e9
        if sample.counter == 200 and sample.force[0] == pytest.approx(1.234):
            return
    pytest.fail(f"the sensor never delivered the sample after {text[:80]!r}")


@fuzz_settings(60)
@given(st.lists(st.tuples(st.sampled_from(["181", "281", "081", "581", "7FF"]), STAMPS,
                          st.binary(max_size=9).map(lambda b: b.hex().upper())), max_size=3),
       st.sampled_from(["", "< error 040 0.0 >", "< frame zz 1.0 00 >", "< frame 181 1.0 0 >", "<<>>",
                        "\xff", "< frame 181 nan 0000000000000000 >"]))
def test_sensor_over_socketcand(sensor_and_peer: tuple[CanFtSensor, _ScriptedSocketcand],
                                frames: list[tuple[str, str, str]], garbage: str) -> None:
    """The real driver stack: python-can's socketcand client on loopback TCP, then the F/T driver."""
    CASES["ft"] += 1
    sensor, peer = sensor_and_peer
    _exchange(sensor, peer, "".join(_frame(*f) for f in frames) + garbage)


def test_regression_non_finite_frame_stamp(sensor_and_peer: tuple[CanFtSensor, _ScriptedSocketcand]) -> None:
    """Bug: a socketcand frame stamped `nan` (or `inf`) escaped read() as ValueError/OverflowError."""
    sensor, peer = sensor_and_peer
    pdo = ftp.encode_pdo((500, 0, 0), 0, 9).hex().upper()
    for stamp in ("nan", "inf", "1e300"):
        _exchange(sensor, peer, _frame("181", stamp, pdo) + _frame("281", stamp, pdo))
