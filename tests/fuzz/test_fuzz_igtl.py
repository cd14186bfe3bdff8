"""Fuzzed OpenIGTLink messages: the pure decode step, and the real IgtlGrabber over loopback TCP, where
every bad message is dropped and counted, the reader never dies, and good frames keep coming."""

from __future__ import annotations

import contextlib
import socket
import struct
import threading
import time
from collections.abc import Iterator

import numpy as np
import pytest
from fuzzhelp import CASES, fuzz_settings, mutated, nasty_floats, run
from hypothesis import given
from hypothesis import strategies as st
from pyigtl.messages import CRC64, ImageMessage

from spinemotion import fuzzing
from spinemotion.drivers.us.base import to_gray8
from spinemotion.drivers.us.igtl import IgtlGrabber, frame_from_message
from spinemotion.errors import ProtocolError

SEEDS = fuzzing.seeds("igtl")


def _image(matrix=None, metadata=None, image=None, version: int = 2) -> bytes:
    pixels = np.full((1, 6, 8), 100, np.uint8) if image is None else image
    matrix = np.diag([0.2, 0.3, 1.0, 1.0]) if matrix is None else matrix
    message = ImageMessage(pixels, ijk_to_world_matrix=matrix, timestamp=1_700_000_000.5,
                           device_name="Image_Reference")
    message.header_version = version
    if metadata is not None:
        message.metadata = metadata
    return message.pack()


def _recrc(packed: bytes) -> bytes:
    """The message with its body size and CRC made consistent again after a mutation."""
    head, body = packed[:58].ljust(58, b"\0"), packed[58:]
    return head[:42] + struct.pack(">QQ", len(body), CRC64(body)) + body


@fuzz_settings(200)
@given(st.binary(max_size=300))
def test_igtl_random_bytes(data: bytes) -> None:
    run("igtl", data)


@fuzz_settings(400)
@given(mutated(SEEDS))
def test_igtl_mutated_messages(data: bytes) -> None:
    run("igtl", data)


@fuzz_settings(200)
@given(st.lists(nasty_floats(), min_size=9, max_size=9))
def test_igtl_any_image_matrix(values: list[float]) -> None:
    matrix = np.eye(4)
    with np.errstate(all="ignore"):
        matrix[:3, :3] = np.asarray(values).reshape(3, 3)
        run("igtl", _image(matrix))


@fuzz_settings(100)
@given(st.dictionaries(st.text(st.characters(max_codepoint=127), max_size=12),
                       st.text(st.characters(max_codepoint=127), max_size=12), max_size=3))
def test_igtl_any_metadata(metadata: dict[str, str]) -> None:
    run("igtl", _image(metadata=metadata))


def test_regression_igtl_messages_that_crashed_the_reader() -> None:
    """Bugs: an IMAGE of zero slices (IndexError), a non-integer FrameNumber (ValueError) and an
    unknown metadata text encoding (pyigtl raises TypeError) escaped the reader thread and killed it;
    a NaN or zero pixel spacing passed as the frame's spacing."""
    cases = {
        "no pixels": _image(image=np.zeros((0, 6, 8), np.uint8)),
        "FrameNumber": _image(metadata={"FrameNumber": "seventeen"}),
        "does not decode": _unknown_encoding(_image(metadata={"FrameNumber": "3"})),
        "pixel spacing": _image(np.diag([float("nan"), 0.2, 1.0, 1.0])),
    }
    for what, packed in cases.items():
        with pytest.raises(ProtocolError, match=what):
            frame_from_message(packed[:58], packed[58:], 1)
    with pytest.raises(ProtocolError, match="pixel spacing"):
        frame_from_message(*_split(_image(np.diag([0.0, 0.2, 1.0, 1.0]))), 1)
    with pytest.raises(ProtocolError, match="pixel spacing"):  # metres written where mm belong
        frame_from_message(*_split(_image(np.diag([0.0002, 0.0003, 1.0, 1.0]))), 1)
    frame = frame_from_message(*_split(_image(metadata={"FrameNumber": "3"})), 1)
    assert frame.spacing == (0.0002, 0.0003) and frame.device_frame_number == 3


def _split(packed: bytes) -> tuple[bytes, bytes]:
    return packed[:58], packed[58:]


def _unknown_encoding(packed: bytes) -> bytes:
    """Metadata value encoding 3 (IANA US-ASCII) changed to 7, which pyigtl does not know."""
    body = bytearray(packed[58:])
    at = body.rfind(b"FrameNumber") - 8 + 2  # index entry: key size (2), value encoding (2), size (4)
    body[at:at + 2] = struct.pack(">H", 7)
    return _recrc(packed[:58] + bytes(body))


def test_regression_to_gray8_refuses_what_it_cannot_convert() -> None:
    """Bugs: two-channel images raised cv2.error, NaN float pixels became arbitrary bytes, int16 pixels
    wrapped around in the uint8 cast."""
    for image, what in ((np.zeros((4, 4, 2), np.uint8), "shape"),
                        (np.full((4, 4), np.nan, np.float32), "non-finite"),
                        (np.full((4, 4), -5, np.int16), "pixel type")):
        with pytest.raises(ProtocolError, match=what):
            to_gray8(image)
    assert to_gray8(np.full((2, 2), 0.5, np.float32))[0, 0] == 127


class _ScriptedIgtlServer:
    """An OpenIGTLink server on loopback TCP that sends each connected grabber what it is given."""

    def __init__(self) -> None:
        self._server = socket.create_server(("127.0.0.1", 0))
        self.url = f"igtl://127.0.0.1:{self._server.getsockname()[1]}"
        self._client: socket.socket | None = None
        self._connected = threading.Event()
        self.connections = 0
        threading.Thread(target=self._accept, daemon=True).start()

    def _accept(self) -> None:
        while True:
            try:
                conn, _ = self._server.accept()
            except OSError:
                return
            self.connections += 1
            self._client = conn
            self._connected.set()

    def send(self, data: bytes) -> None:
        assert self._connected.wait(2.0)
        with contextlib.suppress(OSError):
            self._client.sendall(data)

    def close(self) -> None:
        self._server.close()


@pytest.fixture(scope="module")
def grabber_and_server() -> Iterator[tuple[IgtlGrabber, _ScriptedIgtlServer]]:
    server = _ScriptedIgtlServer()
    grabber = IgtlGrabber(server.url, expected_rate_hz=30.0)
    yield grabber, server
    grabber.shutdown()
    server.close()


@fuzz_settings(80)
@given(mutated(SEEDS).map(_recrc))
def test_grabber_over_tcp(grabber_and_server: tuple[IgtlGrabber, _ScriptedIgtlServer], packed: bytes) -> None:
    """A fuzzed message (its CRC made right, so the body parser is reached), then a good frame: the good
    frame arrives on the same connection, and the bad one was dropped and counted or delivered sane."""
    CASES["igtl"] += 1
    grabber, server = grabber_and_server
    body_size = struct.unpack(">Q", packed[42:50])[0]
    if body_size > 1 << 20:
        return  # a header announcing a huge body makes the reader resynchronise by reconnecting
    connections, bad = server.connections, grabber.counters.bad_frames
    sentinel = _image(metadata={"FrameNumber": "999999"}, image=np.full((1, 4, 5), 42, np.uint8))
    server.send(packed + sentinel)
    deadline = time.monotonic() + 5.0
    while time.monotonic() < deadline:
        try:
            frame = grabber.read(timeout_s=2.0)
        except ProtocolError as err:  # decoded, but no usable image (to_gray8): counted, the stream goes on
            assert str(err) and grabber.counters.bad_frames > bad
            continue
        assert frame.image.dtype == np.uint8 and frame.image.ndim == 2
        assert all(np.isfinite(frame.spacing)) and min(frame.spacing) > 0
        if frame.image.shape == (4, 5) and frame.image[0, 0] == 42:
            break
    else:
        pytest.fail("the good frame after the fuzzed one never arrived")
    assert server.connections == connections, "the reader lost the connection over one message"
    assert grabber.counters.bad_frames >= bad
