"""The emulated US machine's two outputs on loopback: MJPEG over HTTP and OpenIGTLink IMAGE.

MJPEG: `GET /stream.mjpg` answers `multipart/x-mixed-replace; boundary=frame` with one JPEG part per
frame (what mjpg-streamer and network grabbers serve; FFmpeg's mpjpeg demuxer reads it, so
`cv2.VideoCapture(url)` opens it); `GET /snapshot.jpg` gives one frame. http.server from the standard
library serves it. OpenIGTLink: every connected client gets each frame as an IMAGE message (header
v2 with metadata `FrameNumber`), packed by pyigtl. The accept/send loop is ours because pyigtl's
server installs process-wide SIGINT/SIGTERM handlers, shares one outgoing queue among all clients and
polls it every 10 ms.
"""

from __future__ import annotations

import contextlib
import http.server
import logging
import socket
import struct
import threading

import cv2
import numpy as np
from pyigtl.messages import ImageMessage

from spinemotion.mock_hw.us.emulator import FrameHub, RenderedFrame, UsEmulator

log = logging.getLogger(__name__)

BOUNDARY = b"frame"
JPEG_QUALITY = 90
CLIENT_WAIT_S = 0.5


def encode_jpeg(image: np.ndarray) -> bytes:
    ok, data = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
    if not ok:
        raise RuntimeError("JPEG encoding failed")
    return data.tobytes()


class _JpegCache:
    """Encodes each frame once, whoever asks first (every client gets the same bytes)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._number = -1
        self._data = b""

    def get(self, frame: RenderedFrame) -> bytes:
        with self._lock:
            if frame.number != self._number:
                self._data, self._number = encode_jpeg(frame.screen), frame.number
            return self._data


class MjpegServer:
    """HTTP on 127.0.0.1:`port` (0 picks one); `url` is the stream's address."""

    def __init__(self, emulator: UsEmulator, port: int = 0, host: str = "127.0.0.1") -> None:
        hub, cache = emulator.hub, _JpegCache()

        class Handler(http.server.BaseHTTPRequestHandler):
            protocol_version = "HTTP/1.0"

            def do_GET(self) -> None:
                if self.path.startswith("/stream.mjpg"):
                    self._stream()
                elif self.path.startswith("/snapshot.jpg"):
                    frame = hub.next_after(-1, CLIENT_WAIT_S * 4)
                    if frame is None:
                        self.send_error(503, "no frame yet")
                        return
                    data = cache.get(frame)
                    self.send_response(200)
                    self.send_header("Content-Type", "image/jpeg")
                    self.send_header("Content-Length", str(len(data)))
                    self.end_headers()
                    self.wfile.write(data)
                else:
                    self.send_error(404, "try /stream.mjpg")

            def _stream(self) -> None:
                self.send_response(200)
                self.send_header("Content-Type", f"multipart/x-mixed-replace; boundary={BOUNDARY.decode()}")
                self.send_header("Cache-Control", "no-cache")
                self.end_headers()
                generation, last = hub.generation, 0
                while not hub.closed and hub.generation == generation:
                    frame = hub.next_after(last, CLIENT_WAIT_S)
                    if frame is None:
                        continue
                    last = frame.seq
                    data = cache.get(frame)
                    head = (f"--{BOUNDARY.decode()}\r\nContent-Type: image/jpeg\r\n"
                            f"Content-Length: {len(data)}\r\n"
                            f"X-Timestamp: {frame.stamp_ns / 1e9:.6f}\r\n\r\n").encode()
                    try:
                        self.wfile.write(head + data + b"\r\n")
                        self.wfile.flush()
                    except OSError:
                        return

            def log_message(self, format: str, *args: object) -> None:
                log.debug("mjpeg: " + format, *args)

        self._server = http.server.ThreadingHTTPServer((host, port), Handler)
        self._server.daemon_threads = True
        self.port = self._server.server_address[1]
        self.url = f"http://127.0.0.1:{self.port}/stream.mjpg"
        self._thread = threading.Thread(target=self._server.serve_forever, args=(0.1,),
                                        name="mjpeg-server", daemon=True)

    def start(self) -> MjpegServer:
        self._thread.start()
        return self

    def stop(self) -> None:
        self._server.shutdown()
        self._server.server_close()
        self._thread.join(timeout=2.0)


def pack_image(frame: RenderedFrame, device_name: str = "Image_Reference") -> bytes:
    """One OpenIGTLink v2 IMAGE message: the B-mode image, spacing in mm, the render stamp."""
    sx, sy = frame.spacing
    matrix = np.diag([sx * 1e3, sy * 1e3, 1.0, 1.0])
    message = ImageMessage(frame.image[np.newaxis, :, :], ijk_to_world_matrix=matrix,
                           timestamp=frame.stamp_ns / 1e9, device_name=device_name)
    message.header_version = 2
    message.metadata = {"FrameNumber": str(frame.number)}
    return message.pack()


def corrupt_crc(packed: bytes) -> bytes:
    """The same message with its CRC-64 (header bytes 50..57) changed."""
    (crc,) = struct.unpack_from(">Q", packed, 50)
    return packed[:50] + struct.pack(">Q", crc ^ 0xDEADBEEF) + packed[58:]


class IgtlServer:
    """OpenIGTLink server on 127.0.0.1:`port` (0 picks one); every client gets every frame."""

    def __init__(self, emulator: UsEmulator, port: int = 0, host: str = "127.0.0.1",
                 device_name: str = "Image_Reference") -> None:
        self.emulator = emulator
        self.device_name = device_name
        self._listener = socket.create_server((host, port))
        self._listener.settimeout(0.1)
        self.port = self._listener.getsockname()[1]
        self.url = f"igtl://127.0.0.1:{self.port}"
        self._stop = threading.Event()
        self._lock = threading.Lock()
        self._packed: tuple[int, bytes] = (-1, b"")
        self._thread = threading.Thread(target=self._accept, name="igtl-server", daemon=True)

    def start(self) -> IgtlServer:
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._listener.close()
        self._thread.join(timeout=2.0)

    def _pack(self, frame: RenderedFrame) -> bytes:
        with self._lock:
            if self._packed[0] != frame.number:
                self._packed = (frame.number, pack_image(frame, self.device_name))
            return self._packed[1]

    def _accept(self) -> None:
        while not self._stop.is_set():
            try:
                client, _ = self._listener.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            threading.Thread(target=self._serve, args=(client,), name="igtl-client", daemon=True).start()

    def _serve(self, client: socket.socket) -> None:
        hub: FrameHub = self.emulator.hub
        client.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        generation, last = hub.generation, 0
        with client:
            while not self._stop.is_set() and not hub.closed and hub.generation == generation:
                frame = hub.next_after(last, CLIENT_WAIT_S)
                if frame is None:
                    continue
                last = frame.seq
                data = self._pack(frame)
                if self.emulator.take_corruption():
                    data = corrupt_crc(data)
                try:
                    client.sendall(data)
                except OSError:
                    return
            with contextlib.suppress(OSError):
                client.shutdown(socket.SHUT_RDWR)
