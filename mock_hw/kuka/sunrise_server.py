"""The robot application's TCP channel, emulated: the same line protocol as `SpinemotionFriApp.java`.

Each request maps onto the controller emulator as the Java application maps it onto the Sunrise API
(FRISession, FRIJointOverlay on a PositionHold, ptp, getExternalForceTorque). Fault injection:
a reply delay, a scripted error reply per verb, and dropping the connection instead of replying.
"""

from __future__ import annotations

import logging
import socketserver
import threading
import time
from dataclasses import dataclass, field

from spinemotion.drivers.kuka.protocol import SessionState
from spinemotion.drivers.kuka.sunrise import (
    COMMAND_MODES,
    CONTROL_MODES,
    PROTOCOL_VERSION,
    Line,
    format_error,
    format_line,
    parse_line,
    parse_vector,
)
from spinemotion.errors import CommandRejected, ConfigError, DeviceTimeoutError, ProtocolError
from spinemotion.mock_hw.kuka.controller import FriControllerEmulator, is_loopback

log = logging.getLogger(__name__)


@dataclass
class SunriseFaults:
    reply_delay_s: float = 0.0
    errors: dict[str, str] = field(default_factory=dict)   # verb -> reason of a scripted error reply
    disconnect_on: dict[str, int] = field(default_factory=dict)  # verb -> times to close instead of reply


class _Handler(socketserver.StreamRequestHandler):
    server: SunriseServer

    def handle(self) -> None:
        server = self.server
        while not server.closing:
            try:
                raw = self.rfile.readline(4097)
            except OSError:
                return
            if not raw:
                return
            server.requests += 1
            reply, last = server.answer(raw)
            if reply is None:  # fault: drop the connection instead of answering
                return
            try:
                self.wfile.write(reply)
                self.wfile.flush()
            except OSError:
                return
            if last:
                return


class SunriseServer(socketserver.ThreadingTCPServer):
    """Serves the channel on a loopback TCP port; one thread per connection."""

    daemon_threads = True
    allow_reuse_address = True

    def __init__(self, controller: FriControllerEmulator, host: str = "127.0.0.1", port: int = 0,
                 faults: SunriseFaults | None = None) -> None:
        if not is_loopback(host):
            raise ConfigError(f"Sunrise emulator host {host!r}: loopback addresses only")
        self.controller = controller
        self.faults = faults or SunriseFaults()
        self.closing = False
        self.requests = 0
        self.errors = 0
        super().__init__((host, port), _Handler)
        self.address = self.server_address
        self._thread: threading.Thread | None = None

    def start(self) -> SunriseServer:
        self._thread = threading.Thread(target=self.serve_forever, kwargs={"poll_interval": 0.05},
                                        name="sunrise-server", daemon=True)
        self._thread.start()
        return self

    def close(self) -> None:
        self.closing = True
        self.shutdown()
        self.server_close()
        if self._thread is not None:
            self._thread.join(timeout=2.0)

    def __enter__(self) -> SunriseServer:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- requests --------------------------------------------------------------------------------

    def answer(self, raw: bytes) -> tuple[bytes | None, bool]:
        """(reply line or None to drop the connection, whether the connection ends after it)."""
        try:
            line = parse_line(raw)
        except ProtocolError as err:
            self.errors += 1
            return format_error(0, f"bad request: {err}"), False
        if self.faults.reply_delay_s:
            time.sleep(self.faults.reply_delay_s)
        if self.faults.disconnect_on.get(line.word, 0) > 0:
            self.faults.disconnect_on[line.word] -= 1
            return None, True
        return self._reply(line), line.word == "bye"

    def _reply(self, line: Line) -> bytes:
        if line.word in self.faults.errors:
            self.errors += 1
            return format_error(line.msg_id, self.faults.errors[line.word])
        handler = getattr(self, f"_do_{line.word}", None)
        if handler is None:
            self.errors += 1
            return format_error(line.msg_id, f"unknown verb {line.word!r}")
        try:
            return format_line(line.msg_id, "done", handler(line))
        except (CommandRejected, ProtocolError, DeviceTimeoutError) as err:
            self.errors += 1
            reason = err.reason if isinstance(err, CommandRejected) else str(err)
            return format_error(line.msg_id, reason)
        except KeyError as err:
            self.errors += 1
            return format_error(line.msg_id, f"{line.word}: missing argument {err.args[0]!r}")
        except ValueError as err:
            self.errors += 1
            return format_error(line.msg_id, f"{line.word}: bad argument: {err}")

    def _do_hello(self, line: Line) -> dict[str, object]:
        return {"protocol": PROTOCOL_VERSION, "robot": "LBR_iiwa_14_R820",
                "app": "SpinemotionFriApp/1 (emulated)"}

    def _do_bye(self, line: Line) -> dict[str, object]:
        return {}

    def _do_status(self, line: Line) -> dict[str, object]:
        return self.controller.status()

    def _do_fri_start(self, line: Line) -> dict[str, object]:
        c = self.controller
        a = line.args
        control = CONTROL_MODES.get(a.get("control", "position"))
        command = COMMAND_MODES.get(a.get("command", "joint_position"))
        if control is None or command is None:
            raise CommandRejected("fri_start",
                                  f"unknown control {a.get('control')!r} or command {a.get('command')!r}")
        host, _, port = a["client"].rpartition(":")
        timeout_s = float(a.get("timeout_s", "10"))
        if c.session_state != SessionState.IDLE:
            raise CommandRejected("fri_start", f"an FRI session is already open ({c.session_state.name}); "
                                  "fri_stop first")
        c.open_session((host, int(port)), int(a["period_ms"]), int(a.get("multiplier", "1")))
        if not c.wait_for({SessionState.MONITORING_READY}, timeout_s):
            state = c.session_state.name
            c.close_session()
            raise CommandRejected("fri_start", f"FRI quality not GOOD within {timeout_s} s "
                                  f"(session {state}); is the client answering on that port?")
        c.start_overlay(control, command)
        # ends at COMMANDING_ACTIVE, or at once when the controller aborts the overlay (quality, limits)
        ended = {SessionState.COMMANDING_ACTIVE, SessionState.MONITORING_READY, SessionState.MONITORING_WAIT}
        if not c.wait_for(ended, timeout_s):
            state = c.session_state.name
            c.close_session()
            raise CommandRejected("fri_start", "overlay did not become COMMANDING_ACTIVE within "
                                  f"{timeout_s} s (session {state}); the client must mirror the IPO")
        if c.session_state != SessionState.COMMANDING_ACTIVE:
            state, error = c.session_state.name, c.last_error or "no reason given"
            c.close_session()
            raise CommandRejected("fri_start", f"overlay aborted before COMMANDING_ACTIVE (session {state}): "
                                  f"{error}")
        return {"fri": c.session_state.name}

    def _do_fri_stop(self, line: Line) -> dict[str, object]:
        self.controller.close_session()
        return {"fri": self.controller.session_state.name}

    def _do_joint_imp(self, line: Line) -> dict[str, object]:
        n = self.controller.model.n_joints
        self.controller.set_joint_impedance(parse_vector(line.args["stiffness"], n, "stiffness"),
                                            parse_vector(line.args["damping"], n, "damping"))
        return {}

    def _do_cart_imp(self, line: Line) -> dict[str, object]:
        self.controller.set_cartesian_impedance(parse_vector(line.args["stiffness"], 6, "stiffness"),
                                                float(line.args["damping"]))
        return {}

    def _do_ptp(self, line: Line) -> dict[str, object]:
        c = self.controller
        q = parse_vector(line.args["q"], c.model.n_joints, "q")
        traj = c.ptp(q, float(line.args.get("speed", "0.2")))
        c.wait_motion(traj.duration + 5.0)
        return {"duration_s": float(traj.duration)}

    def _do_hold(self, line: Line) -> dict[str, object]:
        self.controller.hold()
        return {}

    def _do_force(self, line: Line) -> dict[str, object]:
        wrench = self.controller.external_wrench()
        return {"force": wrench[:3], "torque": wrench[3:], "frame": "probe"}
