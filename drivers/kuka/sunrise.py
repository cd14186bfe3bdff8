"""The Sunrise channel: a TCP line protocol between this PC and the robot application on the controller.

FRI only streams joint values; opening the FRI session, choosing the control mode and impedance,
PTP moves and the controller's own force estimate belong to the robot application
(`sunrise_app/SpinemotionFriApp.java`). The protocol is ours, in the spirit of the KUKA Sunrise
Toolbox (ASCII, one request per line, an acknowledgement per request), and is documented in
docs/sunrise_protocol.md:

    request:  <id> <verb> [key=value ...]\\n
    reply:    <id> done [key=value ...]\\n      or      <id> error <reason>\\n

Values never contain spaces: vectors are comma-separated, free text is percent-encoded. SI units:
radians, seconds, N/m, Nm/rad; the send period travels in milliseconds because FRI defines it so.
"""

from __future__ import annotations

import contextlib
import logging
import socket
import time
from dataclasses import dataclass
from urllib.parse import quote, unquote

import numpy as np

from spinemotion.errors import (
    CommandRejected,
    DeviceOperationError,
    DeviceTimeoutError,
    DeviceUnavailableError,
    ProtocolError,
)

log = logging.getLogger(__name__)

DEFAULT_PORT = 30001
PROTOCOL_VERSION = 1
MAX_LINE = 4096
VERBS = ("hello", "status", "fri_start", "fri_stop", "joint_imp", "cart_imp", "ptp", "hold", "force", "bye")
IDEMPOTENT = frozenset({"hello", "status", "force", "hold", "fri_stop"})
CONTROL_MODES = {"position": 0, "cart_imp": 1, "joint_imp": 2}
COMMAND_MODES = {"joint_position": 1, "wrench": 2, "torque": 3}


# -- the line format (pure functions, shared with the emulator) -------------------------------------

def format_value(value: object) -> str:
    if isinstance(value, np.ndarray | list | tuple):
        return ",".join(repr(float(v)) for v in value)
    if isinstance(value, float):
        return repr(value)
    return quote(str(value), safe=":/.,_-+")


def format_line(msg_id: int, word: str, args: dict[str, object] | None = None) -> bytes:
    parts = [str(msg_id), word] + [f"{k}={format_value(v)}" for k, v in (args or {}).items()]
    return (" ".join(parts) + "\n").encode("ascii")


def format_error(msg_id: int, reason: str) -> bytes:
    return f"{msg_id} error {reason}".replace("\n", " ").encode("ascii", "replace") + b"\n"


@dataclass
class Line:
    msg_id: int
    word: str                  # the verb of a request, or "done" / "error" of a reply
    args: dict[str, str]
    text: str = ""             # the reason of an error reply


def parse_line(raw: bytes) -> Line:
    """Parses one request or reply line; ProtocolError says what is wrong with it."""
    if len(raw) > MAX_LINE:
        raise ProtocolError(f"Sunrise line of {len(raw)} bytes exceeds {MAX_LINE}")
    try:
        text = raw.decode("ascii").strip()
    except UnicodeDecodeError as err:
        raise ProtocolError(f"Sunrise line is not ASCII: {raw[:40]!r}") from err
    head, _, rest = text.partition(" ")
    word, _, tail = rest.partition(" ")
    if not head.isdigit() or not word:
        raise ProtocolError(f"Sunrise line {text[:60]!r}: expected '<id> <word> ...'")
    if word == "error":
        return Line(int(head), word, {}, tail)
    args: dict[str, str] = {}
    for item in tail.split():
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise ProtocolError(f"Sunrise line {text[:60]!r}: argument {item!r} is not key=value")
        args[key] = unquote(value)
    return Line(int(head), word, args)


def parse_vector(text: str, n: int, what: str) -> np.ndarray:
    try:
        values = np.array([float(v) for v in text.split(",")])
    except ValueError as err:
        raise ProtocolError(f"{what}: {text!r} is not a list of numbers") from err
    if values.shape != (n,) or not np.all(np.isfinite(values)):
        raise ProtocolError(f"{what}: expected {n} finite values, got {text!r}")
    return values


@dataclass
class SunriseStatus:
    fri: str                   # FRI session state name
    quality: str
    control: str
    safety: str
    motion: str                # idle, ptp, overlay
    q: np.ndarray
    error: str


# -- the client --------------------------------------------------------------------------------------

class SunriseChannel:
    """Client of the robot application's TCP channel: one request at a time, each with a timeout.

    A lost connection is re-opened (bounded attempts); idempotent requests are then retried, motion
    requests are not (their outcome is unknown: the error says to check `status`). Error replies
    raise CommandRejected with the application's reason.
    """

    def __init__(self, host: str, port: int = DEFAULT_PORT, timeout_s: float = 2.0,
                 connect_timeout_s: float = 2.0, reconnect_attempts: int = 3) -> None:
        self.host, self.port = host, port
        self.timeout_s = timeout_s
        self.connect_timeout_s = connect_timeout_s
        self.reconnect_attempts = reconnect_attempts
        self.reconnects = 0
        self._sock: socket.socket | None = None
        self._buffer = b""
        self._next_id = 1

    def __enter__(self) -> SunriseChannel:
        self.connect()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def connect(self) -> None:
        self.close()
        try:
            sock = socket.create_connection((self.host, self.port), timeout=self.connect_timeout_s)
        except OSError as err:
            raise DeviceUnavailableError(
                f"Sunrise application at {self.host}:{self.port} not reachable: {err}") from err
        sock.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        self._sock, self._buffer = sock, b""

    def close(self) -> None:
        if self._sock is not None:
            try:
                self._sock.close()
            finally:
                self._sock = None

    def request(self, verb: str, args: dict[str, object] | None = None,
                timeout_s: float | None = None) -> dict[str, str]:
        """Sends one request and returns the arguments of its `done` reply."""
        attempts = self.reconnect_attempts + 1 if verb in IDEMPOTENT else 1
        for attempt in range(attempts):
            try:
                if self._sock is None:
                    self.connect()
                return self._exchange(verb, args or {}, timeout_s or self.timeout_s)
            except (ConnectionError, BrokenPipeError) as err:
                self.close()
                if attempt + 1 >= attempts:
                    if verb not in IDEMPOTENT:
                        raise DeviceOperationError(
                            f"Sunrise connection lost during {verb!r}: its outcome is unknown, "
                            "check `status` before retrying") from err
                    raise DeviceUnavailableError(
                        f"Sunrise connection lost, {attempts} attempts: {err}") from err
                self.reconnects += 1
                log.warning("Sunrise connection lost (%s); reconnecting", err)
                time.sleep(min(0.05 * 2**attempt, 0.5))
        raise AssertionError("unreachable")

    def _exchange(self, verb: str, args: dict[str, object], timeout_s: float) -> dict[str, str]:
        assert self._sock is not None
        msg_id, self._next_id = self._next_id, self._next_id + 1
        self._sock.sendall(format_line(msg_id, verb, args))
        deadline = time.monotonic() + timeout_s
        while True:
            line = self._read_line(deadline, verb)
            if line.msg_id != msg_id:  # the late answer to a request that timed out
                log.debug("Sunrise: dropped stale reply %d while waiting for %d", line.msg_id, msg_id)
                continue
            if line.word == "error":
                raise CommandRejected(verb, line.text or "error without reason")
            if line.word != "done":
                raise ProtocolError(f"Sunrise reply to {verb!r}: expected done/error, got {line.word!r}")
            return line.args

    def _read_line(self, deadline: float, verb: str) -> Line:
        assert self._sock is not None
        while b"\n" not in self._buffer:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise DeviceTimeoutError(f"Sunrise application did not answer {verb!r} in time")
            self._sock.settimeout(remaining)
            try:
                chunk = self._sock.recv(4096)
            except TimeoutError:
                continue
            if not chunk:
                raise ConnectionError("Sunrise application closed the connection")
            self._buffer += chunk
            if len(self._buffer) > MAX_LINE and b"\n" not in self._buffer:
                raise ProtocolError(f"Sunrise reply longer than {MAX_LINE} bytes without a newline")
        raw, self._buffer = self._buffer.split(b"\n", 1)
        return parse_line(raw)

    # -- the verbs -------------------------------------------------------------------------------

    def hello(self) -> dict[str, str]:
        reply = self.request("hello", {"version": PROTOCOL_VERSION})
        if reply.get("protocol") != str(PROTOCOL_VERSION):
            raise DeviceOperationError(f"Sunrise application speaks protocol {reply.get('protocol')!r}, "
                                       f"this client {PROTOCOL_VERSION}")
        return reply

    def status(self) -> SunriseStatus:
        r = self.request("status")
        try:
            return SunriseStatus(
                fri=r["fri"], quality=r["quality"], control=r["control"], safety=r["safety"],
                motion=r["motion"], q=parse_vector(r["q"], 7, "status q"), error=r.get("error", ""))
        except KeyError as err:
            raise ProtocolError(f"Sunrise status reply lacks {err.args[0]!r}: {r}") from err

    def fri_start(self, client_host: str, client_port: int, send_period_s: float = 0.001,
                  control_mode: str = "position", command_mode: str = "joint_position",
                  receive_multiplier: int = 1, timeout_s: float = 10.0) -> dict[str, str]:
        """Opens the FRI session towards this PC and starts the overlay; done once COMMANDING_ACTIVE.

        The FRI client loop must already be answering, or the quality never becomes GOOD.
        """
        if control_mode not in CONTROL_MODES:
            raise CommandRejected("fri_start",
                                  f"control mode {control_mode!r}; expected one of {list(CONTROL_MODES)}")
        if command_mode not in COMMAND_MODES:
            raise CommandRejected("fri_start",
                                  f"command mode {command_mode!r}; expected one of {list(COMMAND_MODES)}")
        period_ms = round(send_period_s * 1e3)
        if abs(period_ms * 1e-3 - send_period_s) > 1e-9 or not 1 <= period_ms <= 100:
            raise CommandRejected("fri_start",
                                  f"send period {send_period_s} s: whole milliseconds 1..100 only")
        return self.request("fri_start", {
            "period_ms": period_ms, "control": control_mode, "command": command_mode,
            "client": f"{client_host}:{client_port}", "multiplier": receive_multiplier,
            "timeout_s": timeout_s,
        }, timeout_s=timeout_s + self.timeout_s)

    def fri_stop(self) -> None:
        self.request("fri_stop")

    def set_joint_impedance(self, stiffness: np.ndarray, damping: np.ndarray) -> None:
        """Joint stiffness (Nm/rad) and damping ratios (0.1..1), used by the next JOINT_IMP overlay."""
        self.request("joint_imp", {"stiffness": np.asarray(stiffness), "damping": np.asarray(damping)})

    def set_cartesian_impedance(self, stiffness: np.ndarray, damping: float) -> None:
        """Stiffness x, y, z (N/m) and a, b, c (Nm/rad), one damping ratio; for the next CART_IMP overlay."""
        self.request("cart_imp", {"stiffness": np.asarray(stiffness), "damping": float(damping)})

    def ptp(self, q: np.ndarray, rel_speed: float = 0.2, timeout_s: float = 60.0) -> None:
        """A joint PTP by the application (not over FRI); returns when the robot has arrived."""
        self.request("ptp", {"q": np.asarray(q), "speed": float(rel_speed)}, timeout_s=timeout_s)

    def hold(self) -> None:
        self.request("hold")

    def external_wrench(self) -> np.ndarray:
        """The controller's estimate of the contact wrench at the tool: (Fx, Fy, Fz, Mx, My, Mz) in R."""
        r = self.request("force")
        try:
            return np.concatenate([parse_vector(r["force"], 3, "force"),
                                   parse_vector(r["torque"], 3, "torque")])
        except KeyError as err:
            raise ProtocolError(f"Sunrise force reply lacks {err.args[0]!r}: {r}") from err

    def bye(self) -> None:
        with contextlib.suppress(DeviceOperationError, DeviceUnavailableError, CommandRejected):
            self.request("bye", timeout_s=0.5)
        self.close()
