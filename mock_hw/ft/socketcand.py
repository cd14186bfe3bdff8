"""A socketcand server on loopback TCP carrying the emulated F/T sensor's CAN bus to other processes.

The protocol is socketcand's text protocol (linux-can/socketcand doc/protocol.md), raw mode only:
server `< hi >`; client `< open can0 >` -> `< ok >`; client `< rawmode >` -> `< ok >`; then the server
sends every bus frame as `< frame ID SECS.USECS DATA >` (hex id, data as contiguous hex) and error
frames as `< error CLASS SECS.USECS >`, and the client sends `< send ID DLC B0 B1 ... >`. This is
what python-can's `socketcand` interface speaks, so the driver under test is the one used against
a real socketcand in front of a SocketCAN interface. Written here because no maintained Python
socketcand server exists; socketcand itself is a C daemon on top of a kernel CAN interface.
"""

from __future__ import annotations

import contextlib
import logging
import re
import socket
import threading
import time
from collections import deque

from spinemotion.mock_hw.ft.emulator import ERROR_FRAME, Frame, FtSensorModel, SensorLoop

log = logging.getLogger(__name__)

DEFAULT_PORT = 29536
HANDSHAKE_GAP_S = 0.05    # after the rawmode `< ok >`, before the first frame (python-can reads
                          # the `< ok >` with one recv and compares it whole)
_SEND = re.compile(r"<\s*send\s+([0-9A-Fa-f]{1,8})\s+([0-9A-Fa-f])((?:\s+[0-9A-Fa-f]{1,2})*)\s*>")


def format_frame(frame: Frame, stamp_s: float) -> bytes:
    arbitration_id, data = frame
    secs, usecs = int(stamp_s), int((stamp_s % 1.0) * 1e6)
    if arbitration_id == ERROR_FRAME:
        return f"< error {int.from_bytes(data, 'big'):03X} {secs}.{usecs:06d} >".encode()
    ident = f"{arbitration_id:03X}" if arbitration_id <= 0x7FF else f"{arbitration_id:08X}"
    return f"< frame {ident} {secs}.{usecs:06d} {data.hex().upper()} >".encode()


def parse_send(text: str) -> Frame | None:
    """`< send 601 8 2f 0 20 1 1 0 0 0 >` -> (0x601, bytes); None when it is not a valid send."""
    match = _SEND.fullmatch(text.strip())
    if match is None:
        return None
    dlc = int(match.group(2), 16)
    data = bytes(int(b, 16) for b in match.group(3).split())
    if dlc != len(data) or dlc > 8:
        return None
    return int(match.group(1), 16), data


class _Client:
    def __init__(self, sock: socket.socket) -> None:
        self.sock = sock
        self.raw = False
        self.lock = threading.Lock()

    def send(self, payload: bytes) -> bool:
        with self.lock:
            try:
                self.sock.sendall(payload)
                return True
            except OSError:
                return False


class SocketcandServer:
    """Serves one emulated bus `channel` on 127.0.0.1:`port` (0 picks a free port)."""

    def __init__(self, model: FtSensorModel, port: int = DEFAULT_PORT, channel: str = "can0",
                 host: str = "127.0.0.1") -> None:
        self.model = model
        self.channel = channel
        self.bad_commands = 0
        self._listener = socket.create_server((host, port))
        self._listener.settimeout(0.1)
        self.port = self._listener.getsockname()[1]
        self._clients: list[_Client] = []
        self._incoming: deque[Frame] = deque(maxlen=1000)
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self.loop = SensorLoop(model, self._broadcast, self._drain)

    def start(self) -> SocketcandServer:
        self.loop.start()
        accept = threading.Thread(target=self._accept, name="socketcand-accept", daemon=True)
        accept.start()
        self._threads.append(accept)
        return self

    def __enter__(self) -> SocketcandServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    def disconnect_all(self) -> None:
        """Drops every client connection (the daemon restarted, a cable pulled)."""
        with self._lock:
            clients, self._clients = self._clients, []
        for client in clients:
            with contextlib.suppress(OSError):
                client.sock.shutdown(socket.SHUT_RDWR)

    def stop(self) -> None:
        self._stop.set()
        self.loop.stop()
        self.disconnect_all()
        self._listener.close()
        for thread in self._threads:
            thread.join(timeout=2.0)

    # -- frames --------------------------------------------------------------------------------

    def _broadcast(self, frames: list[Frame]) -> None:
        stamp = time.time()
        payload = b"".join(format_frame(f, stamp) for f in frames)
        with self._lock:
            clients = [c for c in self._clients if c.raw]
        for client in clients:
            if not client.send(payload):
                self._drop(client)

    def _drain(self) -> list[Frame]:
        frames = []
        while self._incoming:
            frames.append(self._incoming.popleft())
        return frames

    def _drop(self, client: _Client) -> None:
        with self._lock:
            if client in self._clients:
                self._clients.remove(client)

    # -- connections -----------------------------------------------------------------------------

    def _accept(self) -> None:
        while not self._stop.is_set():
            try:
                sock, _ = self._listener.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            thread = threading.Thread(target=self._serve, args=(sock,), name="socketcand-client", daemon=True)
            thread.start()
            self._threads = [t for t in self._threads if t.is_alive()] + [thread]

    def _serve(self, sock: socket.socket) -> None:
        client = _Client(sock)
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        sock.settimeout(0.1)
        with self._lock:
            self._clients.append(client)
        try:
            if client.send(b"< hi >"):
                self._read_commands(client)
        finally:
            self._drop(client)
            with contextlib.suppress(OSError):
                sock.close()

    def _read_commands(self, client: _Client) -> None:
        buffer = ""
        while not self._stop.is_set():
            try:
                data = client.sock.recv(4096)
            except TimeoutError:
                continue
            except OSError:
                return
            if not data:
                return
            buffer += data.decode("ascii", errors="replace")
            while (end := buffer.find(">")) >= 0:
                command, buffer = buffer[:end + 1], buffer[end + 1:]
                self._command(client, command)
            if len(buffer) > 1024:
                self.bad_commands += 1
                buffer = ""

    def _command(self, client: _Client, command: str) -> None:
        words = command.strip("<> \r\n\t").split()
        if not words:
            return
        verb = words[0]
        if verb == "open":
            ok = len(words) == 2 and words[1] == self.channel
            client.send(b"< ok >" if ok else b"< error could not open bus >")
        elif verb == "rawmode":
            client.send(b"< ok >")
            time.sleep(HANDSHAKE_GAP_S)
            client.raw = True
        elif verb == "echo":
            client.send(b"< echo >")
        elif verb == "send" and client.raw:
            frame = parse_send(command)
            if frame is None:
                self.bad_commands += 1
                log.warning("socketcand: malformed send %r", command[:60])
                return
            self._incoming.append(frame)
            self.loop.frame_arrived.set()  # the sensor answers now, not at its next sample
        else:
            self.bad_commands += 1
            client.send(b"< error unknown command >")
