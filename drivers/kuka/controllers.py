"""Stages of the robot loop: the state estimator (every cycle) and the Ruckig joint trajectory controller.

Command threads never touch the loop's arrays: they hand a request to the controller, which takes it
over at its next cycle and plans from the exact state it is commanding (position, velocity and
acceleration of its own output), so a new target blends smoothly into a motion in progress.
Planning (Ruckig `calculate`, some 40 us) happens once per request inside the loop; each cycle only
samples the trajectory.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field

import numpy as np
from ruckig import ControlInterface, InputParameter, Result, Ruckig, Trajectory

from spinemotion.drivers.kuka.base import JointCommand
from spinemotion.drivers.kuka.protocol import MonitoringSample

# Acceleration and jerk limits as multiples of the velocity limit (1/s, 1/s^2): a full-speed
# start takes about 0.6 s, gentle enough for a probe holder.
ACCEL_PER_VELOCITY = 2.0
JERK_PER_VELOCITY = 20.0


@dataclass
class MotionTicket:
    """The outcome of one motion request, completed by the loop."""

    target: np.ndarray | None
    done: threading.Event = field(default_factory=threading.Event)
    ok: bool | None = None
    reason: str = ""
    duration_s: float = 0.0

    def finish(self, ok: bool, reason: str = "") -> None:
        if not self.done.is_set():
            self.ok, self.reason = ok, reason
            self.done.set()

    def wait(self, timeout_s: float | None = None) -> bool:
        return self.done.wait(timeout_s)


class JointTrajectoryController:
    """Jerk-limited joint motion to a target (Ruckig), or a smooth stop; holds where it ends."""

    name = "move_to"

    def __init__(self, v_max: np.ndarray, velocity_scale: float = 1.0) -> None:
        self.n = len(v_max)
        self.v_max = np.asarray(v_max, dtype=float) * velocity_scale
        self._otg = Ruckig(self.n)
        self._inp = InputParameter(self.n)
        self._traj: Trajectory | None = None
        self._ticket: MotionTicket | None = None
        self._pending: tuple[MotionTicket, float] | None = None
        self._t = 0.0
        self._q = np.zeros(self.n)
        self._qd = np.zeros(self.n)
        self._qdd = np.zeros(self.n)
        self._lock = threading.Lock()

    @property
    def moving(self) -> bool:
        return self._traj is not None or self._pending is not None

    def request(self, q_target: np.ndarray, velocity_scale: float = 1.0) -> MotionTicket:
        """Asks for a motion to q_target (rad) at a share of the limits; any earlier one is superseded."""
        return self._submit(MotionTicket(np.array(q_target, dtype=float)), velocity_scale)

    def request_stop(self, velocity_scale: float = 1.0) -> MotionTicket:
        """Decelerates to standstill within the limits and holds there."""
        return self._submit(MotionTicket(None), velocity_scale)

    def _submit(self, ticket: MotionTicket, scale: float) -> MotionTicket:
        with self._lock:
            if self._pending is not None:
                self._pending[0].finish(False, "superseded by a newer command")
            self._pending = (ticket, min(max(scale, 1e-3), 1.0))
        return ticket

    def on_activate(self, state: MonitoringSample, command: JointCommand) -> None:
        self._q[:] = command.q
        self._qd[:] = 0.0
        self._qdd[:] = 0.0
        self._traj = None

    def on_deactivate(self, reason: str) -> None:
        with self._lock:
            pending, self._pending = self._pending, None
        if pending is not None:
            pending[0].finish(False, reason)
        if self._ticket is not None:
            self._ticket.finish(False, reason)
        self._traj, self._ticket = None, None
        self._qd[:] = 0.0
        self._qdd[:] = 0.0

    def update(self, state: MonitoringSample, command: JointCommand, period_s: float) -> None:
        if self._pending is not None:
            self._start_pending(command)
        if self._traj is None:
            self._q[:] = command.q
            self._qd[:] = 0.0
            self._qdd[:] = 0.0
            return
        self._t += period_s
        t = min(self._t, self._traj.duration)
        pos, vel, acc = self._traj.at_time(t)
        self._q[:], self._qd[:], self._qdd[:] = pos, vel, acc
        command.q[:] = self._q
        command.source = self.name
        if self._t >= self._traj.duration:
            self._traj = None
            self._qd[:] = 0.0
            self._qdd[:] = 0.0
            if self._ticket is not None:
                self._ticket.finish(True)
                self._ticket = None

    def _start_pending(self, command: JointCommand) -> None:
        with self._lock:
            ticket, scale = self._pending  # type: ignore[misc]
            self._pending = None
        if self._ticket is not None:
            self._ticket.finish(False, "superseded by a newer command")
        if self._traj is None:  # starting from rest at the command being held
            self._q[:] = command.q
        traj = self._plan(ticket.target, scale)
        if traj is None:
            ticket.finish(False, "no trajectory within the joint limits")
            return
        ticket.duration_s = traj.duration
        self._traj, self._ticket, self._t = traj, ticket, 0.0

    def _plan(self, target: np.ndarray | None, scale: float) -> Trajectory | None:
        inp = self._inp
        v = self.v_max * scale
        inp.current_position = self._q.tolist()
        inp.current_velocity = self._qd.tolist()
        inp.current_acceleration = self._qdd.tolist()
        inp.max_velocity = v.tolist()
        inp.max_acceleration = (v * ACCEL_PER_VELOCITY).tolist()
        inp.max_jerk = (v * JERK_PER_VELOCITY).tolist()
        if target is None:
            inp.control_interface = ControlInterface.Velocity
            inp.target_velocity = [0.0] * self.n
            inp.target_acceleration = [0.0] * self.n
        else:
            inp.control_interface = ControlInterface.Position
            inp.target_position = target.tolist()
            inp.target_velocity = [0.0] * self.n
            inp.target_acceleration = [0.0] * self.n
        traj = Trajectory(self.n)
        try:
            result = self._otg.calculate(inp, traj)
        except RuntimeError:
            return None
        return traj if result in (Result.Working, Result.Finished) else None


class StateEstimator:
    """Per-cycle estimates from the measured state: flange pose and filtered probe wrench.

    Runs on every accepted monitoring message, commanding or not, right after the reply is sent, so
    a force controller or supervisor in the chain reads values one send period old.
    """

    def __init__(self, model: object, force_config: object | None = None) -> None:
        from spinemotion.control.kinematics import FLANGE, PROBE, ProbeForceEstimator

        self.model = model
        self._flange, self._probe = FLANGE, PROBE
        self.force = ProbeForceEstimator(model, PROBE, force_config)  # type: ignore[arg-type]
        self.T_R_F = np.eye(4)
        self.T_R_probe = np.eye(4)
        self.wrench = self.force.wrench

    def __call__(self, state: MonitoringSample, period_s: float) -> None:
        T_R_probe, J = self.model.fk_and_jacobian(state.q_measured, self._probe)  # type: ignore[attr-defined]
        self.T_R_probe[:] = T_R_probe
        self.T_R_F[:] = self.model.placement(self._flange)  # type: ignore[attr-defined]
        self.force.update(state.q_measured, state.tau_external, period_s or 1e-3, J)
