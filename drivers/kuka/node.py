"""`spinemotion node robot`: the 1 kHz FRI loop and the robot's command queries.

The loop (FriClient with its controller chain: the Ruckig joint trajectory controller; later issues
add force control and the supervisor) runs in its own thread, optionally SCHED_FIFO. Zenoh queries
`robot/cmd/move_to|hold|stop|reset` reach it only through the controllers' request methods; the
state goes out on `robot/state`, decimated, after each reply is on the wire. The Sunrise channel
opens the FRI session once the loop answers, and is the second way to halt the arm if FRI is lost.
Commands that break the configured limits (joint range with margin, probe workspace, velocity
scale) are rejected with the reason; after an FRI fault only `reset` brings commanding back.

The node is the composition root of the robot: it uses the kinematics of `spinemotion.control`
(IK for Cartesian targets, the probe frame), which is why it imports from that layer.
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from typing import Any

import numpy as np

from spinemotion.config import RigConfig
from spinemotion.errors import CommandRejected, DeviceTimeoutError, DeviceUnavailableError, SpinemotionError

log = logging.getLogger(__name__)


def tool_transform(xyz: tuple[float, float, float], rpy: tuple[float, float, float]) -> np.ndarray:
    """T_F_probe from the config's tool_xyz (m) and tool_rpy (rad, fixed x-y-z axes)."""
    from scipy.spatial.transform import Rotation

    from spinemotion.geometry import make_T

    return make_T(Rotation.from_euler("xyz", rpy).as_matrix(), xyz)


def _pose_to_T(pose: Any) -> np.ndarray:
    from spinemotion.geometry import from_quat

    q = pose.orientation
    quat = [q.x, q.y, q.z, q.w]
    if not np.isclose(np.linalg.norm(quat), 1.0, atol=1e-3):
        raise CommandRejected("move_to", f"flange orientation quaternion {quat} is not a unit quaternion")
    return from_quat(quat, [pose.position.x, pose.position.y, pose.position.z])


def _fill_pose(pose: Any, T: np.ndarray) -> None:
    from spinemotion.geometry import to_quat

    quat, pos = to_quat(T)
    pose.position.x, pose.position.y, pose.position.z = pos.tolist()
    pose.orientation.x, pose.orientation.y, pose.orientation.z, pose.orientation.w = quat.tolist()


class RobotNode:
    """The robot's FRI loop, its commands and its state stream (one instance per process)."""

    def __init__(self, config: RigConfig, runtime: Any) -> None:
        from spinemotion.control.kinematics import LbrModel
        from spinemotion.drivers.kuka.controllers import JointTrajectoryController, StateEstimator
        from spinemotion.msgs import RobotState

        self.config = config
        self.runtime = runtime
        rc, safety = config.robot, config.safety
        self.T_F_probe = tool_transform(rc.tool_xyz, rc.tool_rpy)
        self.model = LbrModel(T_F_probe=self.T_F_probe)             # command threads
        self.estimator = StateEstimator(LbrModel(T_F_probe=self.T_F_probe))  # loop thread
        self.trajectory = JointTrajectoryController(self.model.v_max, safety.velocity_scale)
        self.margin = safety.joint_limit_margin
        self._state_msg = RobotState()
        self._publisher = runtime.bus.publisher("state", RobotState)
        self._lock = threading.Lock()
        self.client: Any = None
        self.thread: threading.Thread | None = None
        self.fault: str | None = None
        self.sunrise: Any = None
        self._last_session = 0
        self._stop_requested = False  # commanding ended by robot/cmd/stop: not a trip
        from spinemotion.control.robot_service import node_stages

        self.stages = node_stages(self)  # sweep + safety supervisor after the trajectory (issue 6)

    # -- life cycle ----------------------------------------------------------------------------

    def start_loop(self, stop: threading.Event) -> None:
        """Binds FRI and starts the loop thread (answering before the session is asked for)."""
        from spinemotion.drivers.kuka.client import FriClient

        rc, safety = self.config.robot, self.config.safety
        client = FriClient(
            host=rc.client_host, port=rc.fri_port, controller_host=rc.controller_host,
            receive_timeout_s=safety.fri_timeout_s, max_joint_step_rad=safety.max_joint_step,
            q_min=self.model.q_min + self.margin, q_max=self.model.q_max - self.margin,
            controllers=[self.trajectory, *self.stages.controllers],
        ).open()
        client.add_estimator(self.estimator)
        client.add_observer(self._publish_state, every=rc.state_decimation)
        # a fresh session starts from IDLE: the old loop's last COMMANDING_ACTIVE, compared with the new
        # loop's first MONITORING_WAIT, was reported as a second trip at every reset after an FRI loss
        self.client, self.fault, self._last_session = client, None, 0
        self.thread = threading.Thread(target=self._loop, args=(client, stop), name="fri-loop", daemon=True)
        self.thread.start()
        client.wait_ready()

    def restart_loop(self, stop: threading.Event) -> None:
        """After an FRI fault: a fresh client on the same port (the old loop has ended)."""
        if self.thread is not None and self.thread.is_alive():
            raise CommandRejected("reset", "the FRI loop is still running; stop first")
        if self.client is not None:
            self.client.close()
        self.start_loop(stop)

    def counters(self) -> dict[str, int]:
        return self.client.stats.counters() if self.client is not None else {}

    def _loop(self, client: Any, stop: threading.Event) -> None:
        from spinemotion.drivers.kuka.realtime import apply_realtime, prefer_loop_thread

        rc = self.config.robot
        prefer_loop_thread()
        for note in apply_realtime(rc.realtime_priority, rc.cpu_affinity):
            log.info("robot: %s", note)
        try:
            client.run(stop)
        except DeviceTimeoutError as err:
            self.fault = str(err)
            self.runtime.status, self.runtime.message = "error", self.fault
            self._report_trip("fri_link", self.fault)
            log.error("robot: %s", err)
            with contextlib.suppress(SpinemotionError, OSError):
                self._sunrise().hold()  # the second way to halt the arm

    def _sunrise(self) -> Any:
        from spinemotion.drivers.kuka.sunrise import SunriseChannel

        if self.sunrise is None:
            rc = self.config.robot
            self.sunrise = SunriseChannel(rc.controller_host, rc.sunrise_port, timeout_s=rc.sunrise_timeout_s)
            self.sunrise.connect()
            self.sunrise.hello()
        return self.sunrise

    def open_session(self, stop: threading.Event, wait_s: float = 30.0) -> None:
        """Asks the robot application for the FRI session, retrying until `wait_s` while the
        application is not reachable yet or refuses (an overlay aborted by a burst of late answers
        while the rig starts up): nothing moves before commanding, so a retry is safe."""
        rc = self.config.robot
        deadline = time.monotonic() + wait_s
        attempt = 0
        while not stop.is_set():
            attempt += 1
            try:
                channel = self._sunrise()
                status = channel.status()
                if status.fri != "IDLE":
                    channel.fri_stop()
                self._stop_requested = False
                channel.fri_start(rc.client_host, self.client.port, rc.send_period_s, rc.control_mode)
                self.runtime.status, self.runtime.message = "ok", "FRI COMMANDING_ACTIVE"
                return
            except DeviceUnavailableError as err:
                self.sunrise = None
                if time.monotonic() > deadline:
                    raise
                log.info("robot: waiting for the Sunrise application (%s)", err)
            except CommandRejected as err:
                if time.monotonic() > deadline or self.fault is not None:
                    raise
                log.warning("robot: FRI session attempt %d refused, retrying: %s", attempt, err)
            stop.wait(0.5)

    def close(self) -> None:
        self._stop_requested = True  # the session ends because the node stops: not a trip
        if self.sunrise is not None:
            with contextlib.suppress(SpinemotionError, OSError):
                self.sunrise.fri_stop()
            self.sunrise.close()
        if self.thread is not None:
            self.thread.join(timeout=2.0)
        if self.client is not None:
            self.client.close()

    # -- state ---------------------------------------------------------------------------------

    def _publish_state(self, state: Any, command: Any) -> None:
        m = self._state_msg
        m.stamp_ns = state.stamp_ns
        m.controller_stamp_ns = state.controller_time_ns
        m.sequence = state.sequence
        m.joint_position[:] = state.q_measured.tolist()
        m.commanded_joint_position[:] = command.q.tolist()
        m.joint_torque[:] = state.tau_measured.tolist()
        m.external_torque[:] = state.tau_external.tolist()
        _fill_pose(m.T_R_F, self.estimator.T_R_F)
        f = self.estimator.force.force
        m.probe_force.x, m.probe_force.y, m.probe_force.z = float(f[0]), float(f[1]), float(f[2])
        m.session_state = state.session_state
        m.quality = state.quality
        m.controller = command.source
        stats = self.client.stats
        m.late_replies, m.lost_packets = stats.late_replies, stats.lost_packets
        self._publisher.put(m)
        if state.session_state != self._last_session:
            self._on_session_change(self._last_session, state)
            self._last_session = state.session_state

    def _on_session_change(self, before: int, state: Any) -> None:
        """Commanding that ends without robot/cmd/stop (the controller aborted the overlay: quality, a
        safety stop) is a trip: reported on scan/state and in the node's health until a reset."""
        from spinemotion.drivers.kuka.protocol import Quality, SafetyState, SessionState

        if before != SessionState.COMMANDING_ACTIVE or self._stop_requested:
            return
        session, quality = SessionState(state.session_state).name, Quality(state.quality).name
        reason = f"FRI commanding ended by the controller: session {session}, quality {quality}"
        if state.safety_state != SafetyState.NORMAL_OPERATION:
            reason += f", controller safety state {SafetyState(state.safety_state).name}"
        self.runtime.status = "error"
        self.runtime.message = f"{reason}; the controller holds the arm, send reset"
        self._report_trip("fri_session", reason)

    def _report_trip(self, kind: str, reason: str) -> None:
        """Onto scan/state through the stages' trip log (the robot node's trip publisher drains it)."""
        from spinemotion.control.safety import Trip

        self.stages.trips.add(Trip(time.time_ns(), kind, reason, "hold", time.monotonic()))

    # -- commands ------------------------------------------------------------------------------

    def _require_active(self, verb: str) -> None:
        if self.fault is not None:
            raise CommandRejected(verb, f"{self.fault}; send reset first")
        if self.client is None or not self.client.active:
            from spinemotion.drivers.kuka.protocol import SessionState

            state = SessionState(self.client.state.session_state).name if self.client else "no loop"
            raise CommandRejected(verb, f"robot is not commanding (FRI {state})")

    def joint_target(self, request: Any) -> np.ndarray:
        """The joint target of a MoveToRequest, checked against limits and workspace."""
        from spinemotion.control.kinematics import FLANGE, PROBE, solve_ik

        which = request.WhichOneof("target")
        if which == "joints":
            q = np.array(request.joints.position, dtype=float)
            if q.shape != (self.model.n_joints,) or not np.all(np.isfinite(q)):
                raise CommandRejected("move_to", f"expected {self.model.n_joints} finite joint values, "
                                      f"got {list(request.joints.position)}")
        elif which == "flange":
            seed = self.client.state.q_measured.copy()
            result = solve_ik(self.model, _pose_to_T(request.flange), seed, frame=FLANGE)
            if not result.success:
                raise CommandRejected("move_to", result.reason)
            q = result.q
        else:
            raise CommandRejected("move_to", "no target: set joints or flange")
        reason = self.model.limit_violation(q, self.margin)
        if reason:
            raise CommandRejected("move_to", f"{reason} (margin {np.degrees(self.margin):.1f} deg)")
        p = self.model.fk(q, PROBE)[:3, 3]
        lo, hi = np.array(self.config.safety.workspace_min), np.array(self.config.safety.workspace_max)
        if np.any(p < lo) or np.any(p > hi):
            raise CommandRejected("move_to", f"probe would be at {np.round(p, 3).tolist()} m, outside the "
                                  f"workspace {list(lo)}..{list(hi)} m")
        return q

    def move_to(self, request: Any) -> Any:
        from spinemotion.msgs import CommandReply

        self._require_active("move_to")
        scale = request.velocity_scale or 1.0
        if not 0.0 < scale <= 1.0:
            raise CommandRejected("move_to", f"velocity_scale {scale} outside (0, 1]")
        ticket = self.trajectory.request(self.joint_target(request), scale)
        if not request.wait:
            return CommandReply(stamp_ns=time.time_ns(), accepted=True, done=False)
        ticket.wait(120.0)
        if not ticket.ok:
            raise CommandRejected("move_to", ticket.reason or "motion did not finish within 120 s")
        return CommandReply(stamp_ns=time.time_ns(), accepted=True, done=True)

    def hold(self, request: Any) -> Any:
        """Decelerates smoothly within the limits and keeps commanding the position reached."""
        from spinemotion.msgs import CommandReply

        self._require_active("hold")
        ticket = self.trajectory.request_stop()
        ticket.wait(5.0)
        return CommandReply(stamp_ns=time.time_ns(), accepted=True, done=bool(ticket.ok),
                            reason=ticket.reason)

    def stop(self, request: Any) -> Any:
        """Stops at the full deceleration limits, then ends the FRI overlay (the controller holds)."""
        from spinemotion.msgs import CommandReply

        self._stop_requested = True
        if self.client is not None and self.client.active:
            self.trajectory.request_stop(1.0).wait(5.0)
        with contextlib.suppress(SpinemotionError, OSError):
            self._sunrise().fri_stop()
        self.runtime.status, self.runtime.message = "ok", f"stopped: {request.reason or 'stop requested'}"
        return CommandReply(stamp_ns=time.time_ns(), accepted=True, done=True)


def run(config: RigConfig, name: str, stop: threading.Event) -> None:
    from spinemotion.drivers.kuka.realtime import apply_realtime
    from spinemotion.msgs import CommandReply, MoveToRequest, SimpleRequest
    from spinemotion.node import NodeRuntime

    priority = config.robot.realtime_priority
    if priority > 1:
        # Every thread of this process that takes the interpreter lock (Zenoh callbacks, command
        # handlers, health) is created from here and inherits SCHED_FIFO just below the loop, so a
        # preempted lock holder cannot stall the loop behind other processes (priority inversion).
        for note in apply_realtime(priority - 1):
            log.info("robot (other threads): %s", note)
    holder: list[RobotNode] = []
    # no heap trims here: the FRI loop must never wait on a malloc arena a trim holds
    with NodeRuntime(config, name, counters=lambda: holder[0].counters() if holder else {},
                     heap_trim_s=None) as runtime:
        node = RobotNode(config, runtime)
        holder.append(node)
        node.start_loop(stop)
        bus = runtime.bus
        bus.serve("move_to", MoveToRequest, CommandReply, node.move_to)
        bus.serve("hold", SimpleRequest, CommandReply, node.hold)
        bus.serve("stop", SimpleRequest, CommandReply, node.stop)
        from spinemotion.control.robot_service import serve_stages

        serve_stages(node.stages, bus, stop)  # robot/cmd/sweep|retract|safety_stop, trips on scan/state

        def reset(request: Any) -> Any:
            """Re-opens FRI after a fault or a stop (an operator's decision, never automatic)."""
            if node.fault is None and node.client is not None and node.client.active:
                return CommandReply(stamp_ns=time.time_ns(), accepted=True, done=True,
                                    reason="already commanding")
            if node.fault is not None:
                node.restart_loop(stop)
            node.client.rearm()  # a chain held by a safety trip starts again from the held position
            node.open_session(stop, wait_s=5.0)
            return CommandReply(stamp_ns=time.time_ns(), accepted=True, done=True)

        bus.serve("reset", SimpleRequest, CommandReply, reset)
        try:
            node.open_session(stop)
        except SpinemotionError as err:
            runtime.status, runtime.message = "error", str(err)
            log.error("robot: %s", err)
        stop.wait()
        node.close()
