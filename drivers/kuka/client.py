"""The FRI client: binds the UDP port, answers every monitoring message, runs the controller chain.

The project's own implementation of KUKA's client side (the SDK's ClientApplication/LBRClient, in
Python): it answers each monitoring message (every `receiveMultiplier`-th) right away with the
counters reflected, mirrors the IPO position until the session is COMMANDING_ACTIVE, then sends
what its controller chain computes from the latest state, limited per cycle in step and range.
Silence while commanding is a fault: the client stops commanding for good (the controller then
sees no answers and halts the arm) and `run()` raises DeviceTimeoutError. Real-time habits: one
decoded sample and one encoder reused per cycle, automatic GC paused with gen-0 collections after
the send, and the caller may ask for SCHED_FIFO and affinity (drivers.kuka.realtime).
"""

from __future__ import annotations

import gc
import logging
import socket
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass, field

import numpy as np

from spinemotion.drivers.kuka.base import Controller, Estimator, JointCommand, Observer
from spinemotion.drivers.kuka.protocol import (
    DEFAULT_PORT,
    N_JOINTS,
    CommandEncoder,
    MonitoringDecoder,
    MonitoringSample,
    Quality,
    SafetyState,
    SessionState,
    sequence_gap,
)
from spinemotion.drivers.kuka.realtime import gc_paused
from spinemotion.errors import DeviceTimeoutError, DeviceUnavailableError, ProtocolError, SafetyTrip

log = logging.getLogger(__name__)

COMMANDING = (SessionState.COMMANDING_WAIT, SessionState.COMMANDING_ACTIVE)
STATS_RING = 1 << 16
FULL_GC_EVERY = 12  # young collections per full one: every 12 s at 1 kHz, every minute at the mock rig's 5 ms


@dataclass
class FriClientStats:
    """Counters of the link as the client sees it (published in robot state and node health)."""

    cycles: int = 0            # monitoring messages accepted
    replies: int = 0           # commands sent
    lost_packets: int = 0      # gaps in the controller's sequence counter
    duplicates: int = 0
    stale: int = 0             # older than one already seen (reordered)
    decode_errors: int = 0
    foreign: int = 0           # datagrams from another address than the controller's
    late_replies: int = 0      # own processing longer than the send period
    timeouts: int = 0          # receive waits that ended without a message
    quality_changes: int = 0
    session_changes: int = 0
    step_clamps: int = 0       # commands shortened by the step limit
    trips: int = 0             # SafetyTrip raised by a controller (or a controller failing)
    callback_errors: int = 0   # estimators or observers that raised (logged, the loop goes on)
    max_processing_ns: int = 0
    # filled now (np.zeros' pages would be faulted in by the loop, a page every 512 replies)
    processing_ns: np.ndarray = field(default_factory=lambda: np.full(STATS_RING, 0, dtype=np.int64))

    def counters(self) -> dict[str, int]:
        return {k: int(v) for k, v in self.__dict__.items() if not isinstance(v, np.ndarray)}

    def processing_percentiles_us(self, q: Sequence[float] = (50, 99, 99.9)) -> list[float]:
        n = min(self.replies, STATS_RING)
        if n == 0:
            return [float("nan")] * len(q)
        return [float(v) / 1e3 for v in np.percentile(self.processing_ns[:n], q)]


class FriClient:
    """One FRI connection; `run()` is the real-time loop, `step()` one cycle of it."""

    def __init__(
        self,
        host: str = "127.0.0.1",
        port: int = DEFAULT_PORT,
        controller_host: str | None = None,
        n_joints: int = N_JOINTS,
        receive_timeout_s: float = 0.1,
        max_joint_step_rad: float | np.ndarray = 0.002,
        q_min: np.ndarray | None = None,
        q_max: np.ndarray | None = None,
        controllers: Sequence[Controller] = (),
        gc_every: int = 1000,
        max_joint_speed_rad_s: float = 3.0,
    ) -> None:
        self.host, self.port = host, port
        self.controller_host = controller_host
        self.n_joints = n_joints
        self.receive_timeout_s = receive_timeout_s
        self.max_step = np.broadcast_to(np.asarray(max_joint_step_rad, dtype=float), (n_joints,)).copy()
        self.q_min = np.full(n_joints, -np.inf) if q_min is None else np.asarray(q_min, dtype=float)
        self.q_max = np.full(n_joints, np.inf) if q_max is None else np.asarray(q_max, dtype=float)
        self.gc_every = gc_every
        self.max_joint_speed = max_joint_speed_rad_s  # faster measured motion is read as a bad datagram
        self.stats = FriClientStats()
        self.state = MonitoringSample.for_joints(n_joints)    # the latest accepted sample
        self._scratch = MonitoringSample.for_joints(n_joints)
        self.command = JointCommand(q=np.zeros(n_joints))
        self.fault: str | None = None
        self.trip_reason: str | None = None
        self._decoder = MonitoringDecoder(n_joints)
        self._encoder = CommandEncoder(n_joints)
        self._chain: tuple[Controller, ...] = tuple(controllers)
        self._pending_chain: tuple[Controller, ...] | None = None
        self._observers: list[tuple[Observer, int]] = []
        self._estimators: list[Estimator] = []
        self._sock: socket.socket | None = None
        self._last_sent = np.zeros(n_joints)
        self._delta = np.zeros(n_joints)
        self._send_seq = 0
        self._have_state = False
        self._active = False
        self._tripped = False
        self._rearm = False
        self._last_rx_ns = 0
        self._silent_counted = False
        self._period_s = 0.0
        self._changed = False
        self.ready = threading.Event()  # set once run() answers: GC collected and frozen before it

    # -- life cycle ----------------------------------------------------------------------------

    def open(self) -> FriClient:
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        try:
            sock.bind((self.host, self.port))
        except OSError as err:
            sock.close()
            raise DeviceUnavailableError(
                f"FRI client cannot bind UDP {self.host}:{self.port}: {err}") from err
        sock.settimeout(min(self.receive_timeout_s / 4, 0.02))
        self._sock = sock
        self.port = sock.getsockname()[1]
        self._last_rx_ns = time.monotonic_ns()
        return self

    def close(self) -> None:
        if self._sock is not None:
            self._sock.close()
            self._sock = None

    def __enter__(self) -> FriClient:
        return self.open()

    def __exit__(self, *exc: object) -> None:
        self.close()

    def wait_ready(self, timeout_s: float = 10.0) -> None:
        """Blocks until run() answers. Open the FRI session only after this: run() starts with a full
        collection (over 100 ms in a large heap), and a session opened meanwhile starts with that
        many unanswered messages in the controller's quality window."""
        if not self.ready.wait(timeout_s):
            raise DeviceUnavailableError(f"FRI client loop not answering within {timeout_s} s of its start")

    @property
    def active(self) -> bool:
        """True while the session is COMMANDING_ACTIVE and the chain is commanding."""
        return self._active

    def set_controllers(self, controllers: Sequence[Controller]) -> None:
        """Replaces the chain; taken over at the next cycle (safe from any thread)."""
        self._pending_chain = tuple(controllers)

    def add_estimator(self, estimator: Estimator) -> None:
        """Calls estimator(state, period_s) on every accepted message, right after the reply is sent.

        Controllers therefore read estimates one cycle old (one send period); in exchange the heavy
        work (kinematics, force estimate) stays off the reply's critical path.
        """
        self._estimators.append(estimator)

    def add_observer(self, observer: Observer, every: int = 1) -> None:
        """Calls observer(state, command) after every `every`-th reply, outside the reply's latency."""
        self._observers.append((observer, max(1, every)))

    def rearm(self) -> None:
        """Resumes the chain after a SafetyTrip (it restarts from the held position)."""
        self._rearm = True

    # -- the loop --------------------------------------------------------------------------------

    def run(self, stop: threading.Event, duration_s: float | None = None,
            max_cycles: int | None = None) -> None:
        """Cycles until `stop`, the duration or the cycle count; raises DeviceTimeoutError on silence."""
        if self._sock is None:
            self.open()
        end = time.monotonic() + duration_s if duration_s is not None else None
        start_cycles = self.stats.cycles
        with gc_paused():
            self.ready.set()
            while not stop.is_set():
                if end is not None and time.monotonic() >= end:
                    return
                if max_cycles is not None and self.stats.cycles - start_cycles >= max_cycles:
                    return
                if self.step() and self.stats.replies % self.gc_every == 0:
                    # right after a send, young generations only: tens of microseconds; and every
                    # FULL_GC_EVERY of those the oldest too (only what was made since the freeze):
                    # with automatic GC off process-wide, cyclic garbage that reached generation 2
                    # was never freed (the robot node grew 11 MB/min in a soak)
                    k = self.stats.replies // self.gc_every
                    gc.collect(2 if k % FULL_GC_EVERY == 0 else 1 if k % 10 == 0 else 0)

    def step(self) -> bool:
        """Receives one monitoring message and answers it; False when none came or it was dropped."""
        if self.fault is not None:
            raise DeviceTimeoutError(self.fault)
        assert self._sock is not None, "open() first"
        try:
            data, addr = self._sock.recvfrom(2048)
        except TimeoutError:
            self._on_silence()
            return False
        t0 = time.perf_counter_ns()
        if self.controller_host is not None and addr[0] != self.controller_host:
            self.stats.foreign += 1
            return False
        if not self._accept(data):
            return False
        state = self.state
        replied = state.sequence % state.receive_multiplier == 0
        if replied:
            self._compute(state)
            self._send_seq += 1
            self._sock.sendto(self._encoder.encode(self._send_seq, state.sequence, self.command.q,
                                                   self.command.torque, self.command.wrench), addr)
            self._record(time.perf_counter_ns() - t0, state)
        for estimator in self._estimators:  # after the send: their results serve the next cycle
            self._call(estimator, state, self._period_s)
        if not replied:
            return False
        for observer, every in self._observers:
            if self.stats.replies % every == 0 or self._changed:
                self._call(observer, state, self.command)
        return True

    def _call(self, callback: Estimator | Observer, *args: object) -> None:
        """Runs a callback of the loop; its failure is logged and counted, never the loop's end."""
        try:
            callback(*args)  # type: ignore[arg-type]
        except Exception:
            self.stats.callback_errors += 1
            if self.stats.callback_errors <= 10 or self.stats.callback_errors % 1000 == 0:
                log.exception("FRI loop callback %r failed (%d so far)", callback, self.stats.callback_errors)

    def _accept(self, data: bytes) -> bool:
        """Decodes into the scratch sample and swaps it in when it is new and sane."""
        stats = self.stats
        sample = self._scratch
        try:
            self._decoder.decode(data, sample)
            if not (np.isfinite(sample.q_measured).all() and np.isfinite(sample.q_ipo).all()):
                raise ProtocolError("FRI monitoring message with non-finite joint values")
        except ProtocolError as err:
            stats.decode_errors += 1
            if stats.decode_errors <= 10 or stats.decode_errors % 1000 == 0:
                log.warning("FRI: dropped a monitoring message (%d so far): %s", stats.decode_errors, err)
            return False
        if self._have_state:
            gap = sequence_gap(self.state.sequence, sample.sequence)
            if gap == 0:
                stats.duplicates += 1
                return False
            if gap >= 1 << 31:
                stats.stale += 1
                return False
            reach = self.max_joint_speed * sample.send_period_s * min(gap, 100)
            if np.max(np.abs(sample.q_measured - self.state.q_measured)) > reach:
                stats.decode_errors += 1  # parsed, but no arm moves like that: damaged in transit
                return False
            stats.lost_packets += gap - 1
            if sample.quality != self.state.quality:
                stats.quality_changes += 1
            self._changed = sample.session_state != self.state.session_state
            if self._changed:
                stats.session_changes += 1
                log.info("FRI session %s -> %s (quality %s)", SessionState(self.state.session_state).name,
                         SessionState(sample.session_state).name, Quality(sample.quality).name)
            self._period_s = sample.send_period_s * min(gap, 10)
        else:
            self._period_s = sample.send_period_s
            self._changed = True
        self.state, self._scratch = sample, self.state
        # IDLE is a session's last message: the next session starts its counters afresh
        self._have_state = sample.session_state != SessionState.IDLE
        self._last_rx_ns = time.monotonic_ns()
        self._silent_counted = False
        stats.cycles += 1
        return True

    def _compute(self, state: MonitoringSample) -> None:
        """The command of this cycle: the chain's output when active, else the IPO position."""
        cmd = self.command
        commanding = (state.session_state == SessionState.COMMANDING_ACTIVE
                      and state.safety_state == SafetyState.NORMAL_OPERATION)
        if not commanding:
            if self._active:
                self._deactivate(f"FRI session {SessionState(state.session_state).name}, "
                                 f"quality {Quality(state.quality).name}")
            cmd.q[:] = state.q_ipo if state.has_ipo else state.q_measured
            cmd.source = "mirror"
            self._last_sent[:] = cmd.q
            return
        if self._pending_chain is not None:
            self._swap_chain()
        if not self._active:
            cmd.q[:] = state.q_ipo if state.has_ipo else state.q_commanded
            self._last_sent[:] = cmd.q
            self._active = True
            self._activate(state)
        else:
            cmd.q[:] = self._last_sent
            cmd.source = "tripped" if self._tripped else "hold"  # until a controller claims the cycle
        if self._rearm and self._tripped:
            self._tripped, self._rearm = False, False
            self._activate(state)
        if not self._tripped:
            try:
                for controller in self._chain:
                    controller.update(state, cmd, self._period_s)
            except SafetyTrip as trip:
                self._trip(trip.reason)
                cmd.q[:] = self._last_sent
            except Exception as err:  # a broken controller holds the arm like a trip, with its error
                log.exception("FRI controller failed")
                self._trip(f"controller failed: {type(err).__name__}: {err}")
                cmd.q[:] = self._last_sent
        self._limit(cmd.q)

    def _limit(self, q: np.ndarray) -> None:
        """Step limit against the last command sent, then the joint range."""
        delta = self._delta
        np.subtract(q, self._last_sent, out=delta)
        if np.any(np.abs(delta) > self.max_step):
            self.stats.step_clamps += 1
            np.clip(delta, -self.max_step, self.max_step, out=delta)
        np.add(self._last_sent, delta, out=q)
        np.clip(q, self.q_min, self.q_max, out=q)
        self._last_sent[:] = q

    def _activate(self, state: MonitoringSample) -> None:
        self.command.source = "hold"
        for controller in self._chain:
            controller.on_activate(state, self.command)

    def _deactivate(self, reason: str) -> None:
        self._active = False
        for controller in self._chain:
            controller.on_deactivate(reason)
        log.info("FRI commanding ended: %s", reason)

    def _swap_chain(self) -> None:
        new, self._pending_chain = self._pending_chain or (), None
        if self._active:
            for controller in self._chain:
                if controller not in new:
                    controller.on_deactivate("removed from the chain")
        old, self._chain = self._chain, new
        if self._active and not self._tripped:
            for controller in new:
                if controller not in old:
                    controller.on_activate(self.state, self.command)

    def _trip(self, reason: str) -> None:
        self.stats.trips += 1
        self._tripped = True
        self.trip_reason = reason
        for controller in self._chain:
            controller.on_deactivate(f"safety trip: {reason}")
        self.command.source = "tripped"
        log.warning("FRI loop holding after safety trip: %s", reason)

    def _record(self, elapsed_ns: int, state: MonitoringSample) -> None:
        stats = self.stats
        stats.processing_ns[stats.replies % STATS_RING] = elapsed_ns
        stats.replies += 1
        if elapsed_ns > stats.max_processing_ns:
            stats.max_processing_ns = elapsed_ns
        if elapsed_ns > state.send_period_s * 1e9:
            stats.late_replies += 1

    def _on_silence(self) -> None:
        silent_s = (time.monotonic_ns() - self._last_rx_ns) * 1e-9
        if silent_s < self.receive_timeout_s:
            return
        if not self._silent_counted:
            self.stats.timeouts += 1
            self._silent_counted = True
        if self._have_state and self.state.session_state not in COMMANDING:
            self._have_state = False  # the session ended; a new one restarts the counters
            return
        if self._have_state and self.state.session_state in COMMANDING:
            state = SessionState(self.state.session_state).name
            self.fault = (f"FRI: no monitoring message for {silent_s * 1e3:.0f} ms while {state} "
                          f"(limit {self.receive_timeout_s * 1e3:.0f} ms); stopped commanding, "
                          "the controller halts the arm")
            if self._active:
                self._deactivate("FRI link lost")
            log.error("%s", self.fault)
            raise DeviceTimeoutError(self.fault)
