"""A KUKA Sunrise controller stand-in speaking FRI over UDP on loopback.

What it does, as the real controller does it:
- once a robot application opens an FRI session it sends a monitoring message every send period to
  the client's UDP port, and expects one command back per `receiveMultiplier` messages before the
  next one is due; the command's reflectedSequenceCounter must echo the monitoring counter;
- connection quality follows the share of missed or late answers over the last
  `quality_time_constant_s` (QUALITY_TIME_CONSTANT_S, 1 s): EXCELLENT < 2 %, GOOD < 15 %, FAIR < 40 %,
  else POOR, and POOR until a whole window of answers has been judged; so a few per cent of lost
  packets keep commanding alive while 150 ms without answers, or a third of them lost, end it;
- session states: MONITORING_WAIT until quality is GOOD, then MONITORING_READY; an overlay motion
  (Sunrise `fri_start`) enters COMMANDING_WAIT, where the client must mirror the IPO position for
  `commanding_wait_cycles` answers, then COMMANDING_ACTIVE; quality below GOOD, a safety stop or a
  command that breaks a joint position or velocity limit aborts the overlay (MONITORING_WAIT/READY,
  with the error kept for the Sunrise `status`); closing the session returns to IDLE;
- the arm follows the client's joint positions (COMMANDING_ACTIVE) or the application's own motion
  (hold, PTP) through the joint-impedance model in `arm.py`.
Reply latency is measured from just before `sendto` to the kernel's receive timestamp of the answer
(SO_TIMESTAMPNS), so the emulator's own scheduling does not enter the figure.
"""

from __future__ import annotations

import logging
import socket
import struct
import threading
import time
from collections import deque
from dataclasses import dataclass, field

import numpy as np
from ruckig import InputParameter, Result, Ruckig, Trajectory

from spinemotion.control.kinematics import FLANGE, PROBE, LbrModel, wrench_from_joint_torques
from spinemotion.drivers.kuka.protocol import (
    ClientCommandMode,
    CommandDecoder,
    CommandSample,
    ControlMode,
    DriveState,
    MonitoringEncoder,
    MonitoringFields,
    OperationMode,
    OverlayType,
    Quality,
    SafetyState,
    SessionState,
)
from spinemotion.drivers.kuka.realtime import StallWatch, gc_paused
from spinemotion.errors import CommandRejected, ConfigError, DeviceTimeoutError, ProtocolError
from spinemotion.mock_hw.kuka.arm import ImpedanceArm
from spinemotion.mock_hw.kuka.faults import FaultyLink, FriFaults
from spinemotion.mock_hw.kuka.world import ProbeTruth, WorldView

log = logging.getLogger(__name__)

SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)  # Linux value; SCM_TIMESTAMPNS is the same
_TIMESPEC = struct.Struct("qq")
HOME_Q = np.radians([0.0, 30.0, 0.0, -60.0, 0.0, 90.0, 0.0])  # probe pointing down, in front of the base
RING = 1 << 12
# KUKA does not publish how long the controller averages missed answers over. 1 s, not less: the 2-vCPU
# VMs that run the mock rig (PREEMPT_NONE kernels) hold even a SCHED_FIFO thread off its CPU for up to
# ~30 ms during disk writeback (`make test`, 2026-12-17) and `bench fri` saw gaps of 53-108 ms under
# load; a 0.2 s window ends the overlay after 30 ms of misses, and did so in CI in unrelated tests.
QUALITY_TIME_CONSTANT_S = 1.0
QUALITY_MIN_ANSWERS = 20   # the smallest window, for long send periods


def quality_of(miss_rate: float) -> Quality:
    if miss_rate < 0.02:
        return Quality.EXCELLENT
    if miss_rate < 0.15:
        return Quality.GOOD
    if miss_rate < 0.40:
        return Quality.FAIR
    return Quality.POOR


def is_loopback(host: str) -> bool:
    return host.startswith("127.") or host in ("::1", "localhost")


LATENCY_SAMPLES = 1 << 16  # > a 60 s `bench fri` run at 1 kHz


@dataclass
class ReplyStats:
    """What the controller saw of the client's answers (for tests and `bench fri`)."""

    expected: int = 0
    in_time: int = 0
    late: int = 0
    missing: int = 0
    bad_reflection: int = 0
    decode_errors: int = 0
    foreign: int = 0
    commands_applied: int = 0
    monitoring_sent: int = 0
    overruns: int = 0
    max_command_gap_ns: int = 0
    max_send_gap_ns: int = 0
    # in-time and late answers, the newest LATENCY_SAMPLES (a list grows ~13 MB per 30 min at 200 Hz)
    latencies_ns: deque[int] = field(default_factory=lambda: deque(maxlen=LATENCY_SAMPLES))
    # (command sequence, reflected sequence, q, arrival ns) of every in-time command, when recording
    command_log: list[tuple[int, int, np.ndarray, int]] = field(default_factory=list)
    record_commands: bool = False


class FriControllerEmulator:
    """The controller: FRI session, quality, arm; the Sunrise application's calls are its methods."""

    def __init__(
        self,
        arm: ImpedanceArm | None = None,
        model: LbrModel | None = None,
        host: str = "127.0.0.1",
        port: int = 0,
        world: WorldView | None = None,
        faults: FriFaults | None = None,
        seed: int = 0,
        tick_s: float = 0.001,
        quality_time_constant_s: float = QUALITY_TIME_CONSTANT_S,
        commanding_wait_cycles: int = 10,
        mirror_tolerance_rad: float = 1e-4,
        velocity_tolerance: float = 1.05,
        probe_publish_every: int = 4,
    ) -> None:
        if not is_loopback(host):
            raise ConfigError(f"FRI emulator host {host!r}: loopback addresses only")
        self.model = model or (arm.model if arm is not None else LbrModel())
        self.arm = arm or ImpedanceArm(self.model, HOME_Q)
        self.world = world
        self.faults = faults or FriFaults()
        self.link = FaultyLink(self.faults, seed)
        self.tick_s = tick_s
        self.quality_tau_s = quality_time_constant_s
        self.commanding_wait_cycles = commanding_wait_cycles
        self.mirror_tolerance_rad = mirror_tolerance_rad
        self.velocity_tolerance = velocity_tolerance
        self.probe_publish_every = probe_publish_every
        self.stats = ReplyStats()
        self.lock = threading.RLock()
        self.changed = threading.Condition(self.lock)
        self._encoder = MonitoringEncoder(self.model.n_joints)
        self._decoder = CommandDecoder(self.model.n_joints)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
        self.sock.bind((host, port))
        self.sock.setblocking(False)
        self.address = self.sock.getsockname()
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._reset_session()
        self.control_mode = ControlMode.POSITION
        self.safety_state = SafetyState.NORMAL_OPERATION
        self.last_error = ""
        self.hold_q = self.arm.q.copy()
        self._ptp: tuple[Trajectory, int] | None = None  # trajectory, start tick
        self._tick = 0

    # -- session bookkeeping -------------------------------------------------------------------

    def _reset_session(self) -> None:
        self.session_state = SessionState.IDLE
        self.client_addr: tuple[str, int] | None = None
        self.send_period_ms = 1
        self.receive_multiplier = 1
        self.command_mode = ClientCommandMode.NO
        self.quality = Quality.POOR
        self._window = np.zeros(1, dtype=np.int8)   # sized when the session opens
        self._window_count = 0
        self._window_misses = 0
        self._sequence = 0
        self._send_ns = np.zeros(RING, dtype=np.int64)
        self._answered = np.zeros(RING, dtype=np.int8)  # per slot: 0 not yet, 1 in time, 2 late
        self._awaiting: int | None = None
        self._mirror_ok = 0
        self._last_cmd_seq: int | None = None
        self._last_cmd_q: np.ndarray | None = None
        self._last_cmd_stamp_ns = 0
        self._last_send_mono_ns = 0
        self._last_reply_mono_ns = 0

    @property
    def commanding(self) -> bool:
        return self.session_state in (SessionState.COMMANDING_WAIT, SessionState.COMMANDING_ACTIVE)

    def _set_state(self, state: SessionState, error: str = "") -> None:
        if state != self.session_state:
            log.debug("FRI session %s -> %s %s", self.session_state.name, state.name, error)
            self.session_state = state
            if error:
                self.last_error = error
            self.changed.notify_all()

    # -- the application's side (Sunrise server, tests) ----------------------------------------

    def open_session(self, client: tuple[str, int], send_period_ms: int = 1,
                     receive_multiplier: int = 1) -> None:
        """FRIConfiguration + FRISession: start sending monitoring messages to `client`."""
        if not is_loopback(client[0]):
            raise CommandRejected("fri_start", f"client {client[0]} is not a loopback address")
        if not 1 <= send_period_ms <= 100:
            raise CommandRejected("fri_start", f"send period {send_period_ms} ms outside 1..100 ms")
        if receive_multiplier < 1:
            raise CommandRejected("fri_start", f"receive multiplier {receive_multiplier} must be >= 1")
        ticks = send_period_ms * 1e-3 / self.tick_s
        if abs(ticks - round(ticks)) > 1e-6:  # the controller sends on its ticks
            raise CommandRejected("fri_start", f"send period {send_period_ms} ms is not a whole number of "
                                               f"the emulator's {self.tick_s * 1e3:g} ms ticks")
        with self.lock:
            if self.session_state != SessionState.IDLE:
                raise CommandRejected("fri_start",
                                      f"an FRI session is already open ({self.session_state.name})")
            self._reset_session()
            self.client_addr = (client[0], int(client[1]))
            self.send_period_ms = int(send_period_ms)
            self.receive_multiplier = int(receive_multiplier)
            answers_per_s = 1.0 / (self.send_period_ms * 1e-3 * self.receive_multiplier)
            size = max(QUALITY_MIN_ANSWERS, round(self.quality_tau_s * answers_per_s))
            self._window = np.zeros(size, dtype=np.int8)
            self.last_error = ""
            self._set_state(SessionState.MONITORING_WAIT)

    def close_session(self) -> None:
        """FRISession.close(): a last monitoring message says IDLE, then the controller stops sending."""
        with self.lock:
            self._end_overlay("")
            if self.client_addr is not None:
                self.session_state = SessionState.IDLE
                self._send_monitoring(time.monotonic_ns())
            self._reset_session()
            self.changed.notify_all()

    def start_overlay(self, control_mode: int, command_mode: int) -> None:
        """An FRIJointOverlay on a PositionHold: needs MONITORING_READY; enters COMMANDING_WAIT."""
        with self.lock:
            if self.safety_state != SafetyState.NORMAL_OPERATION:
                raise CommandRejected("fri_start",
                                      f"safety stop active ({SafetyState(self.safety_state).name})")
            if self.session_state != SessionState.MONITORING_READY:
                raise CommandRejected("fri_start", f"FRI session is {self.session_state.name}, "
                                      "needs MONITORING_READY (quality GOOD)")
            if self._ptp is not None:
                raise CommandRejected("fri_start", "a PTP motion is running")
            if control_mode == ControlMode.POSITION and command_mode in (ClientCommandMode.TORQUE,
                                                                          ClientCommandMode.WRENCH):
                raise CommandRejected("fri_start",
                                      "torque and wrench command modes need an impedance control mode")
            if command_mode == ClientCommandMode.TORQUE and self.send_period_ms > 5:
                raise CommandRejected("fri_start", "torque command mode needs a send period <= 5 ms")
            self.control_mode = ControlMode(control_mode)
            self.arm.set_control_mode(control_mode)
            self.command_mode = ClientCommandMode(command_mode)
            self.hold_q = self.arm.q_cmd.copy()
            self._mirror_ok = 0
            self.last_error = ""
            self._set_state(SessionState.COMMANDING_WAIT)

    def stop_overlay(self) -> None:
        with self.lock:
            self._end_overlay("")

    def _end_overlay(self, error: str) -> None:
        if not self.commanding:
            return
        self.hold_q = self.arm.q_cmd.copy()
        self.arm.tau_add[:] = 0.0
        self.command_mode = ClientCommandMode.NO
        ready = self.quality >= Quality.GOOD
        self._set_state(SessionState.MONITORING_READY if ready else SessionState.MONITORING_WAIT, error)
        if error:
            log.info("FRI overlay aborted: %s", error)

    def wait_for(self, states: set[SessionState], timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        with self.changed:
            while self.session_state not in states:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return False
                self.changed.wait(min(remaining, 0.05))
            return True

    def ptp(self, q_target: np.ndarray, rel_speed: float = 0.2) -> Trajectory:
        """Starts a joint PTP of the application (jerk-limited); the IPO position follows it."""
        q_target = np.asarray(q_target, dtype=float)
        if q_target.shape != (self.model.n_joints,):
            raise CommandRejected("ptp", f"expected {self.model.n_joints} joint values, got {q_target.size}")
        reason = self.model.limit_violation(q_target)
        if reason:
            raise CommandRejected("ptp", reason)
        if not 0.0 < rel_speed <= 1.0:
            raise CommandRejected("ptp", f"relative speed {rel_speed} outside (0, 1]")
        with self.lock:
            if self.commanding:
                raise CommandRejected("ptp", "an FRI overlay is commanding the robot; fri_stop first")
            if self.safety_state != SafetyState.NORMAL_OPERATION:
                raise CommandRejected("ptp", "safety stop active")
            n = self.model.n_joints
            inp = InputParameter(n)
            inp.current_position = self.hold_q.tolist()
            inp.target_position = q_target.tolist()
            inp.max_velocity = (self.model.v_max * rel_speed).tolist()
            inp.max_acceleration = (self.model.v_max * 2.0 * rel_speed).tolist()
            inp.max_jerk = (self.model.v_max * 20.0 * rel_speed).tolist()
            traj = Trajectory(n)
            if Ruckig(n).calculate(inp, traj) not in (Result.Working, Result.Finished):
                raise CommandRejected("ptp", "no trajectory to that target within the limits")
            self._ptp = (traj, self._tick)
            return traj

    def motion_busy(self) -> bool:
        return self._ptp is not None

    def wait_motion(self, timeout_s: float) -> None:
        deadline = time.monotonic() + timeout_s
        with self.changed:
            while self._ptp is not None:
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise DeviceTimeoutError(f"PTP motion not finished within {timeout_s} s")
                self.changed.wait(min(remaining, 0.05))
        if self.last_error.startswith("ptp"):
            raise CommandRejected("ptp", self.last_error)

    def hold(self) -> None:
        """Stops the application's motion (and any overlay) where the arm now is."""
        with self.lock:
            self._end_overlay("")
            if self._ptp is not None:
                self._ptp = None
                self.changed.notify_all()
            self.arm.hold_here()
            self.hold_q = self.arm.q.copy()

    def set_joint_impedance(self, stiffness: np.ndarray, damping: np.ndarray) -> None:
        stiffness, damping = np.asarray(stiffness, dtype=float), np.asarray(damping, dtype=float)
        n = self.model.n_joints
        if stiffness.shape != (n,) or damping.shape != (n,):
            raise CommandRejected("joint_imp", f"expected {n} stiffness and {n} damping values")
        if np.any(stiffness < 0) or np.any(stiffness > 5000):
            raise CommandRejected("joint_imp", "stiffness must be within 0..5000 Nm/rad")
        if np.any(damping < 0.1) or np.any(damping > 1.0):
            raise CommandRejected("joint_imp", "damping ratio must be within 0.1..1.0")
        with self.lock:
            if self.commanding:
                raise CommandRejected("joint_imp", "cannot change impedance while FRI commands")
            self.arm.params.joint_stiffness = stiffness
            self.arm.params.joint_damping_ratio = damping
            self.arm.set_control_mode(self.arm.control_mode)

    def set_cartesian_impedance(self, stiffness: np.ndarray, damping: float) -> None:
        stiffness = np.asarray(stiffness, dtype=float)
        if stiffness.shape != (6,):
            raise CommandRejected("cart_imp",
                                  "expected 6 stiffness values (x, y, z in N/m; a, b, c in Nm/rad)")
        if np.any(stiffness[:3] < 0) or np.any(stiffness[:3] > 5000) or np.any(stiffness[3:] < 0) \
                or np.any(stiffness[3:] > 300):
            raise CommandRejected("cart_imp", "stiffness within 0..5000 N/m and 0..300 Nm/rad")
        if not 0.1 <= damping <= 1.0:
            raise CommandRejected("cart_imp", "damping ratio must be within 0.1..1.0")
        with self.lock:
            if self.commanding:
                raise CommandRejected("cart_imp", "cannot change impedance while FRI commands")
            self.arm.params.cart_stiffness = stiffness
            self.arm.params.cart_damping_ratio = damping
            self.arm.set_control_mode(self.arm.control_mode)

    def trigger_safety_stop(self, reason: str = "emergency stop pressed") -> None:
        """Fault injection: a controller-side safety stop (STOP 1): overlay aborted, arm halted."""
        with self.lock:
            self.safety_state = SafetyState.SAFETY_STOP_LEVEL_1
            self._end_overlay(f"safety stop: {reason}")
            self.last_error = f"safety stop: {reason}"
            self._ptp = None
            self.arm.hold_here()
            self.hold_q = self.arm.q.copy()
            self.changed.notify_all()

    def acknowledge_safety(self) -> None:
        with self.lock:
            self.safety_state = SafetyState.NORMAL_OPERATION
            self.changed.notify_all()

    def external_wrench(self) -> np.ndarray:
        """The controller's estimate of the wrench at the probe (Sunrise getExternalForceTorque)."""
        with self.lock:
            q, tau = self.arm.q.copy(), self.arm.reported_external_torque()
        return wrench_from_joint_torques(self.model.jacobian(q, PROBE), tau, 0.01)

    def status(self) -> dict[str, object]:
        with self.lock:
            return {
                "fri": self.session_state.name,
                "quality": Quality(self.quality).name,
                "control": ControlMode(self.control_mode).name,
                "safety": SafetyState(self.safety_state).name,
                "motion": "ptp" if self._ptp is not None else ("overlay" if self.commanding else "idle"),
                "q": self.arm.q.copy(),
                "error": self.last_error,
            }

    # -- the real-time side --------------------------------------------------------------------

    def start(self) -> FriControllerEmulator:
        self._stop.clear()
        self._thread = threading.Thread(target=self.run, args=(self._stop,), name="fri-controller",
                                        daemon=True)
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
            self._thread = None

    def close(self) -> None:
        self.stop()
        self.sock.close()

    def __enter__(self) -> FriControllerEmulator:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def run(self, stop: threading.Event, max_duration_s: float | None = None,
            stall_watch: StallWatch | None = None) -> None:
        """The controller's cycle at `tick_s` until `stop` (or the duration) ends it; `stall_watch`
        dumps every thread's stack when a cycle stalls (a diagnostic, node arg `stall_dump_ms`)."""
        tick_ns = int(self.tick_s * 1e9)
        start = time.monotonic_ns()
        end = start + int(max_duration_s * 1e9) if max_duration_s else None
        next_tick = start
        with gc_paused():
            try:
                while not stop.is_set() and (end is None or next_tick < end):
                    self._cycle()
                    if self._tick % 1000 == 0:
                        import gc

                        gc.collect(0)
                    next_tick += tick_ns
                    now = time.monotonic_ns()
                    if stall_watch is not None:
                        stall_watch.arm(now)
                    if now > next_tick + tick_ns:  # fell more than a tick behind: resync, counted
                        self.stats.overruns += 1
                        next_tick = now
                    elif next_tick > now:
                        time.sleep((next_tick - now) * 1e-9)
            finally:
                if stall_watch is not None:
                    stall_watch.disarm()

    def _cycle(self) -> None:
        with self.lock:
            now = time.monotonic_ns()
            for data in self.link.due(now):
                self._send(data)
            self._drain()
            send_every = max(1, round(self.send_period_ms * 1e-3 / self.tick_s))
            if self.client_addr is not None and self._tick % send_every == 0:
                self._close_expectation()
                self._update_session()
                self._send_monitoring(now)
            self._advance_motion()
            self.arm.step(self._target(), self.tick_s)
            if self.world is not None and self._tick % self.probe_publish_every == 0:
                self._publish_truth()
            self._tick += 1

    def _target(self) -> np.ndarray:
        if self.session_state == SessionState.COMMANDING_ACTIVE and self._last_cmd_q is not None:
            return self._last_cmd_q
        return self.hold_q

    def _advance_motion(self) -> None:
        if self._ptp is None:
            return
        traj, start_tick = self._ptp
        t = (self._tick - start_tick) * self.tick_s
        if t >= traj.duration:
            self.hold_q = np.array(traj.at_time(traj.duration)[0])
            self._ptp = None
            self.changed.notify_all()
        else:
            self.hold_q = np.array(traj.at_time(t)[0])

    def _publish_truth(self) -> None:
        arm = self.arm
        self.world.publish_probe(ProbeTruth(  # type: ignore[union-attr]
            stamp_ns=time.time_ns(), T_R_F=self.model.fk(arm.q, FLANGE), contact_force_R=arm.force_R.copy(),
            in_contact=arm.in_contact, q=arm.q.copy()))

    # monitoring out -----------------------------------------------------------------------------

    def _send_monitoring(self, now_mono_ns: int) -> None:
        self._sequence += 1
        seq = self._sequence
        arm = self.arm
        tau_ext = arm.reported_external_torque()
        drives = DriveState.ACTIVE if self.safety_state == SafetyState.NORMAL_OPERATION else DriveState.OFF
        torque_mode = self.command_mode == ClientCommandMode.TORQUE
        commanded_torque = arm.tau_add if torque_mode else np.zeros_like(arm.q)
        fields = MonitoringFields(
            sequence=seq, reflected_sequence=self._last_cmd_seq or 0,
            session_state=self.session_state, quality=self.quality, send_period_ms=self.send_period_ms,
            receive_multiplier=self.receive_multiplier, safety_state=self.safety_state,
            operation_mode=OperationMode.AUTOMATIC_MODE, control_mode=self.control_mode, drive_state=drives,
            client_command_mode=self.command_mode,
            overlay_type=OverlayType.JOINT if self.commanding else OverlayType.NO_OVERLAY,
            tracking_performance=1.0 if self.commanding else 0.0,
            q_measured=arm.measured_position(), tau_measured=arm.reported_torque(tau_ext),
            q_commanded=self._target(), tau_commanded=commanded_torque, tau_external=tau_ext,
            q_ipo=self.hold_q, stamp_ns=time.time_ns(),
        )
        data = self._encoder.encode(fields)
        slot = seq % RING
        self._answered[slot] = 0
        expects = seq % self.receive_multiplier == 0
        self._awaiting = seq if expects else None
        if self._last_send_mono_ns:
            gap = now_mono_ns - self._last_send_mono_ns
            self.stats.max_send_gap_ns = max(self.stats.max_send_gap_ns, gap)
        self._last_send_mono_ns = now_mono_ns
        self._send_ns[slot] = time.time_ns()
        for datagram in self.link.outgoing(data, now_mono_ns):
            self._send(datagram)
        self.stats.monitoring_sent += 1

    def _send(self, data: bytes) -> None:
        if self.client_addr is None:
            return
        try:
            self.sock.sendto(data, self.client_addr)
        except OSError as err:  # nobody listening yet (ICMP port unreachable) is normal at start
            log.debug("FRI send failed: %s", err)

    # commands in ------------------------------------------------------------------------------

    def _drain(self) -> None:
        while True:
            try:
                data, anc, _flags, addr = self.sock.recvmsg(2048, socket.CMSG_SPACE(_TIMESPEC.size))
            except (BlockingIOError, InterruptedError):
                return
            except OSError as err:  # ICMP errors from an earlier send surface here
                log.debug("FRI receive error: %s", err)
                continue
            arrived_ns = time.time_ns()
            for level, kind, payload in anc:
                if level == socket.SOL_SOCKET and kind == SO_TIMESTAMPNS:
                    sec, nsec = _TIMESPEC.unpack(payload[: _TIMESPEC.size])
                    arrived_ns = sec * 1_000_000_000 + nsec
            if self.client_addr is None or addr[1] != self.client_addr[1]:
                self.stats.foreign += 1
                continue
            if self.link.drop_command():
                continue
            self._on_command(data, arrived_ns + int(self.faults.delay_s * 1e9))

    def _on_command(self, data: bytes, arrived_ns: int) -> None:
        stats = self.stats
        try:
            cmd = self._decoder.decode(data)
        except ProtocolError as err:
            stats.decode_errors += 1
            log.debug("FRI command rejected: %s", err)
            return
        seq = cmd.reflected_sequence
        slot = seq % RING
        if seq > self._sequence or seq <= self._sequence - RING or self._answered[slot] \
                or seq % self.receive_multiplier != 0:
            stats.bad_reflection += 1
            return
        latency = arrived_ns - int(self._send_ns[slot])
        stats.latencies_ns.append(latency)
        if latency > self.send_period_ms * 1_000_000:
            self._answered[slot] = 2
            stats.late += 1  # too late for its cycle: the controller does not use it
            return
        self._answered[slot] = 1
        stats.in_time += 1
        self._last_reply_mono_ns = time.monotonic_ns()
        if self._last_cmd_stamp_ns:
            stats.max_command_gap_ns = max(stats.max_command_gap_ns, arrived_ns - self._last_cmd_stamp_ns)
        self._last_cmd_stamp_ns = arrived_ns
        if cmd.q is None:
            stats.decode_errors += 1
            return
        if stats.record_commands:
            stats.command_log.append((cmd.sequence, seq, cmd.q, arrived_ns))
        self._apply(seq, cmd)

    def _apply(self, seq: int, cmd: CommandSample) -> None:
        q = cmd.q
        if self.session_state == SessionState.COMMANDING_WAIT:
            if np.max(np.abs(q - self.hold_q)) <= self.mirror_tolerance_rad:
                self._mirror_ok += 1
            else:
                self._mirror_ok = 0
        elif self.session_state == SessionState.COMMANDING_ACTIVE:
            error = self._command_error(seq, q)
            if error:
                self._end_overlay(error)
                self.arm.hold_here()
                self.hold_q = self.arm.q.copy()
                return
            self._last_cmd_q = q
            self.stats.commands_applied += 1
            if self.command_mode == ClientCommandMode.TORQUE and cmd.torque is not None:
                self.arm.tau_add[:] = cmd.torque
            elif self.command_mode == ClientCommandMode.WRENCH and cmd.wrench is not None:
                self.arm.tau_add[:] = self.model.jacobian(self.arm.q, PROBE).T @ cmd.wrench
        self._last_cmd_seq = seq

    def _command_error(self, seq: int, q: np.ndarray) -> str:
        reason = self.model.limit_violation(q)
        if reason:
            return f"commanded position out of range: {reason}"
        previous = self._last_cmd_q if self._last_cmd_q is not None else self.hold_q
        cycles = max(1, seq - (self._last_cmd_seq or seq - 1))
        velocity = np.abs(q - previous) / (cycles * self.send_period_ms * 1e-3)
        over = velocity > self.model.v_max * self.velocity_tolerance
        if np.any(over):
            j = int(np.argmax(over))
            return (f"commanded velocity of A{j + 1} {np.degrees(velocity[j]):.1f} deg/s exceeds "
                    f"{np.degrees(self.model.v_max[j]):.1f} deg/s")
        return ""

    # session state per monitoring cycle ---------------------------------------------------------

    def _close_expectation(self) -> None:
        seq = self._awaiting
        if seq is None:
            return
        self._awaiting = None
        self.stats.expected += 1
        answer = int(self._answered[seq % RING])
        if answer == 0:
            self.stats.missing += 1
        miss = 0 if answer == 1 else 1
        slot = self._window_count % self._window.size
        if self._window_count >= self._window.size:
            self._window_misses -= int(self._window[slot])  # the oldest answer leaves the window
        self._window_misses += miss
        self._window[slot] = miss
        self._window_count += 1

    def miss_rate(self) -> float:
        """Share of missed or late answers over the last `quality_time_constant_s`."""
        n = min(self._window_count, self._window.size)
        return self._window_misses / n if n else 1.0

    def _update_session(self) -> None:
        # a fresh session is POOR until a whole window has been judged: a share of the first few
        # answers swings on one miss (two misses in the first 20 ended an overlay as it began)
        full = self._window_count >= self._window.size
        quality = quality_of(self.miss_rate()) if full else Quality.POOR
        if quality != self.quality:
            self.quality = quality
            self.changed.notify_all()
        good = quality >= Quality.GOOD
        state = self.session_state
        if state in (SessionState.MONITORING_WAIT, SessionState.MONITORING_READY):
            self._set_state(SessionState.MONITORING_READY if good else SessionState.MONITORING_WAIT)
        elif state in (SessionState.COMMANDING_WAIT, SessionState.COMMANDING_ACTIVE) and not good:
            self._end_overlay(f"FRI connection quality dropped to {Quality(quality).name}: overlay aborted")
        elif state == SessionState.COMMANDING_WAIT and self._mirror_ok >= self.commanding_wait_cycles:
            self._last_cmd_q = self.hold_q.copy()
            self._set_state(SessionState.COMMANDING_ACTIVE)
