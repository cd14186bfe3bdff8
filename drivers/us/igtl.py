"""OpenIGTLink IMAGE client: ultrasound streamed by a PLUS Server (or 3D Slicer, or the emulator).

`igtl://host:18944` takes every IMAGE message; `igtl://host:18944/Image_Reference` only that device
name. pyigtl decodes the messages (header, IMAGE body, v2 metadata). The socket loop is ours, and
small, because pyigtl's client keeps only the newest message per device (frames would vanish
uncounted), polls at 10 ms (latency), skips the body CRC and prints tracebacks instead of raising.
Each message's CRC-64 is checked here; a corrupt one is dropped and counted (`bad_frames`), and the
counter gap it leaves is counted as a drop. The device frame number comes from the v2 metadata key
`FrameNumber` when the sender sets it, otherwise drops are judged from arrival times.
"""

from __future__ import annotations

import contextlib
import logging
import math
import socket
import struct
import threading
import time
from urllib.parse import urlparse

import numpy as np
from pyigtl.messages import CRC64, ImageMessage, MessageBase

from spinemotion.drivers.us.base import FrameGrabber, FrameQueue, RawFrame
from spinemotion.errors import ConfigError, DeviceTimeoutError, DeviceUnavailableError, ProtocolError

log = logging.getLogger(__name__)

DEFAULT_PORT = 18944
QUEUE_FRAMES = 4
MAX_BODY = 64 * 1024 * 1024
SPACING_RANGE_M = (1e-6, 1e-2)  # m per pixel of any B-mode image; outside it the matrix is not in mm
# what pyigtl raises on a malformed body (TypeError: it `raise`s a str for an unknown text encoding)
_PYIGTL_ERRORS = (ValueError, struct.error, NotImplementedError, KeyError, IndexError, TypeError)
_HEADER = struct.Struct("> H 12s 20s II Q Q")


def parse_igtl_url(url: str) -> tuple[str, int, str | None]:
    parsed = urlparse(url)
    if parsed.scheme != "igtl" or not parsed.hostname:
        raise ConfigError(f"us.url {url!r}: expected igtl://host[:port][/device]")
    device = parsed.path.strip("/") or None
    return parsed.hostname, parsed.port or DEFAULT_PORT, device


def decode_message(header: bytes, body: bytes) -> tuple[dict, ImageMessage | None]:
    """Header fields and, for a valid IMAGE, the message; ValueError when the CRC does not match."""
    fields = MessageBase.parse_header(header)
    crc = _HEADER.unpack(header)[-1]
    if CRC64(body) != crc:
        raise ValueError(f"OpenIGTLink {fields['message_type']} from {fields['device_name']!r}: bad CRC-64")
    if fields["message_type"] != "IMAGE":
        return fields, None
    message = ImageMessage()
    message.unpack(fields, body)
    return fields, message


def frame_from_message(header: bytes, body: bytes, stamp_ns: int, device_name: str | None = None,
                       ) -> RawFrame | None:
    """The frame of one IMAGE message; None for other messages and other devices' images.

    ProtocolError names what makes a message unusable: a bad CRC, a body pyigtl cannot unpack, an
    image without pixels, a FrameNumber that is no integer, a pixel spacing that is not in mm.
    """
    try:
        fields, message = decode_message(header, body)
    except _PYIGTL_ERRORS as err:
        raise ProtocolError(f"OpenIGTLink message does not decode: {err!r}") from err
    if message is None or (device_name and fields["device_name"] != device_name):
        return None
    what = f"OpenIGTLink IMAGE from {fields['device_name']!r}"
    image = np.asarray(message.image)
    if image.ndim < 3 or image.size == 0:
        raise ProtocolError(f"{what} has no pixels (shape {image.shape})")
    frame_number = message.metadata.get("FrameNumber")
    try:
        number = int(frame_number) if frame_number is not None else None
    except ValueError as err:
        raise ProtocolError(f"{what}: FrameNumber {frame_number[:20]!r} is not an integer") from err
    spacing = _spacing(message.ijk_to_world_matrix)
    low, high = SPACING_RANGE_M
    if not all(math.isfinite(s) and low <= s <= high for s in spacing):
        raise ProtocolError(f"{what}: pixel spacing {spacing} m is not within {low:g}..{high:g} m")
    return RawFrame(image=image[0], host_stamp_ns=stamp_ns, device_stamp_ns=round(fields["timestamp"] * 1e9),
                    device_frame_number=number, spacing=spacing)


class IgtlGrabber(FrameGrabber):
    def __init__(self, url: str, spacing: tuple[float, float] | None = None,
                 roi: tuple[int, int, int, int] | None = None, expected_rate_hz: float = 30.0,
                 latency_s: float = 0.0, max_failures: int = 3, connect_timeout_s: float = 2.0) -> None:
        self.url = url
        self.host, self.port, self.device_name = parse_igtl_url(url)
        self.connect_timeout_s = connect_timeout_s
        self._queue = FrameQueue(QUEUE_FRAMES)
        self._stop = threading.Event()
        self._sock: socket.socket | None = None
        self._thread: threading.Thread | None = None
        self.bad_messages = 0
        super().__init__(spacing, roi, expected_rate_hz, latency_s, max_failures, source=url)
        self._open()

    def _open(self) -> None:
        try:
            sock = socket.create_connection((self.host, self.port), timeout=self.connect_timeout_s)
        except OSError as err:
            raise DeviceUnavailableError(
                f"frame grabber: no OpenIGTLink server at {self.url}: {err}") from err
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        sock.settimeout(0.2)
        self._sock = sock
        self._queue.reset()
        self._stop.clear()
        self._thread = threading.Thread(target=self._reader, args=(sock,), name="us-igtl", daemon=True)
        self._thread.start()

    # -- reader thread ---------------------------------------------------------------------------

    def _reader(self, sock: socket.socket) -> None:
        try:
            while not self._stop.is_set():
                header = self._recv_exact(sock, MessageBase.IGTL_HEADER_SIZE)
                if header is None:
                    break
                body_size = _HEADER.unpack(header)[5]
                if body_size > MAX_BODY:
                    log.warning("frame grabber %s: message of %d bytes; resynchronising", self.url, body_size)
                    break
                body = self._recv_exact(sock, body_size)
                if body is None:
                    break
                self._message(header, body, time.time_ns())
        finally:
            self._queue.mark_broken()

    def _recv_exact(self, sock: socket.socket, n: int) -> bytes | None:
        chunks, got = [], 0
        while got < n:
            if self._stop.is_set():
                return None
            try:
                chunk = sock.recv(n - got)
            except TimeoutError:
                continue
            except OSError:
                return None
            if not chunk:
                return None
            chunks.append(chunk)
            got += len(chunk)
        return b"".join(chunks)

    def _message(self, header: bytes, body: bytes, stamp_ns: int) -> None:
        try:
            raw = frame_from_message(header, body, stamp_ns, self.device_name)
        except ProtocolError as err:
            self.counters.bad_frames += 1
            self.bad_messages += 1
            log.warning("frame grabber %s: dropped a message: %s", self.url, err)
            return
        if raw is None:
            return
        self._queue.put(raw)

    # -- grabber ---------------------------------------------------------------------------------

    def _grab(self, timeout_s: float) -> RawFrame:
        raw = self._queue.take(timeout_s)
        if raw is not None:
            return raw
        if self._queue.broken:
            raise self._link_lost(f"frame grabber: connection to {self.url} lost")
        self.counters.timeouts += 1
        raise DeviceTimeoutError(f"frame grabber: no IMAGE from {self.url} within {timeout_s} s")

    def _reconnect(self) -> None:
        self._close()
        self._open()

    def _close(self) -> None:
        self._stop.set()
        sock, self._sock = self._sock, None
        if sock is not None:
            with contextlib.suppress(OSError):
                sock.shutdown(socket.SHUT_RDWR)
            sock.close()
        thread, self._thread = self._thread, None
        if thread is not None:
            thread.join(timeout=1.0)
        self._queue.clear()


def _spacing(ijk_to_world: np.ndarray) -> tuple[float, float]:
    """Pixel spacing (m) along i (columns) and j (rows) from the IMAGE matrix, which is in mm."""
    matrix = np.asarray(ijk_to_world, dtype=float)
    # float32 on the wire: round to 1 nm so 0.15 mm stays 0.15 mm
    return (round(float(np.linalg.norm(matrix[:3, 0])) * 1e-3, 9),
            round(float(np.linalg.norm(matrix[:3, 1])) * 1e-3, 9))
