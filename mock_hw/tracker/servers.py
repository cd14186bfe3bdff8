"""Transports of the tracker emulator: a pseudo-terminal (as a USB-serial Polaris) and TCP (as a Vega).

`PtyServer` holds the master side of a pty and keeps a slave descriptor open itself, so the driver
can open, close and reopen the slave path (or a stable symlink to it) like a serial device without
the master seeing a hang-up. Both serve command lines ending in CR through `NdiEmulator.handle_line`.
"""

from __future__ import annotations

import contextlib
import logging
import os
import select
import socket
import threading
import tty
from pathlib import Path

from spinemotion.mock_hw.tracker.emulator import NdiEmulator

log = logging.getLogger(__name__)

MAX_LINE = 4096      # a command longer than this is garbage: dropped and counted
POLL_S = 0.05


class _LineServer:
    def __init__(self, device: NdiEmulator) -> None:
        self.device = device
        self.garbage_lines = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def _split(self, buffer: bytearray) -> list[bytes]:
        lines = []
        while (end := buffer.find(b"\r")) >= 0:
            lines.append(bytes(buffer[:end + 1]))
            del buffer[:end + 1]
        if len(buffer) > MAX_LINE:
            self.garbage_lines += 1
            buffer.clear()
        return lines

    def start(self) -> None:
        self._thread = threading.Thread(target=self._serve, name=type(self).__name__, daemon=True)
        self._thread.start()

    def _serve(self) -> None:
        raise NotImplementedError

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)

    def __enter__(self):
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()


class PtyServer(_LineServer):
    """The emulator on a pty; `path` is the slave device, `link` (if given) a symlink to it."""

    def __init__(self, device: NdiEmulator, link: Path | None = None) -> None:
        super().__init__(device)
        self._master, self._slave = os.openpty()
        tty.setraw(self._slave)
        self.path = os.ttyname(self._slave)
        self.link = Path(link) if link is not None else None
        if self.link is not None:
            self.link.parent.mkdir(parents=True, exist_ok=True)
            with contextlib.suppress(FileNotFoundError):
                self.link.unlink()
            self.link.symlink_to(self.path)

    @property
    def url(self) -> str:
        return str(self.link or self.path)

    def _serve(self) -> None:
        buffer = bytearray()
        while not self._stop.is_set():
            ready, _, _ = select.select([self._master], [], [], POLL_S)
            if not ready:
                continue
            try:
                buffer += os.read(self._master, 4096)
            except OSError:  # no slave open any more (cannot happen while we hold one)
                continue
            for line in self._split(buffer):
                reply = self.device.handle_line(line)
                if reply is not None:
                    os.write(self._master, reply)

    def stop(self) -> None:
        super().stop()
        for fd in (self._master, self._slave):
            with contextlib.suppress(OSError):
                os.close(fd)
        if self.link is not None:
            with contextlib.suppress(FileNotFoundError):
                self.link.unlink()


class TcpServer(_LineServer):
    """The emulator on TCP 127.0.0.1 (a Vega's port 8765 on a rig); one host at a time."""

    def __init__(self, device: NdiEmulator, port: int = 0, host: str = "127.0.0.1") -> None:
        super().__init__(device)
        self._listener = socket.create_server((host, port))
        self._listener.settimeout(POLL_S)
        self.port = self._listener.getsockname()[1]
        self._client: socket.socket | None = None

    @property
    def url(self) -> str:
        return f"socket://127.0.0.1:{self.port}"

    def disconnect(self) -> None:
        """Drops the current host's connection (a cable pulled)."""
        client = self._client
        if client is not None:
            with contextlib.suppress(OSError):
                client.shutdown(socket.SHUT_RDWR)

    def _serve(self) -> None:
        while not self._stop.is_set():
            try:
                client, _ = self._listener.accept()
            except TimeoutError:
                continue
            except OSError:
                break
            self._client = client
            with client:
                self._serve_client(client)
            self._client = None

    def _serve_client(self, client: socket.socket) -> None:
        client.settimeout(POLL_S)
        buffer = bytearray()
        while not self._stop.is_set():
            try:
                data = client.recv(4096)
            except TimeoutError:
                continue
            except OSError:
                return
            if not data:
                return
            buffer += data
            for line in self._split(buffer):
                reply = self.device.handle_line(line)
                if reply is not None:
                    try:
                        client.sendall(reply)
                    except OSError:
                        return

    def stop(self) -> None:
        super().stop()
        self._listener.close()
