"""Force-controlled linear sweeps, planned with Ruckig and executed in the robot's 1 kHz loop through IK.

A sweep is the probe (its tool frame on the probe face, axis `a` = tool z pointing into the body)
moving on a straight line p0 -> p1 on the expected skin surface, with the contact force held by the
axial admittance (`control.force`). Its phases, each a few lines of `SweepController`:

    approach   joint-space Ruckig move to the pre-contact pose, `approach_height` above p0 along -a
    seek       down along a under the admittance (seek speed) until the force passes the threshold
    settle     in contact, until the force stays within tolerance of the target for `settle_time`
    sweep      the line, a jerk-limited phase-synchronised Ruckig profile in (x, y, z), plus d * a
    hold       (a sweep with p0 == p1) stays in contact on p0 until told to retract: live tracking
    retract    up along -a by `retract_height`, jerk-limited, from whatever motion is in progress

Phase synchronisation makes every axis of the Ruckig profile the same function of time up to
scale, so the reference stays on the line at any speed, and a stop re-planned from a motion in
progress (velocity interface, also phase-synchronised) stays on it too. Planning happens in the
command thread (IK of the pre-contact pose and of points along the line, Ruckig); the loop only
samples the profile, steps the admittance and takes one warm-started IK step per cycle.
"""

from __future__ import annotations

import enum
import math
import threading
import time
from dataclasses import dataclass, field

import numpy as np
import pinocchio as pin
from ruckig import InputParameter, Result, Ruckig, Synchronization, Trajectory
from scipy.spatial.transform import Rotation

from spinemotion.control.force import AdmittanceParams, AxialAdmittance, ForceSource, axial_force
from spinemotion.control.kinematics import PROBE, IkConfig, LbrModel, solve_ik
from spinemotion.drivers.kuka.base import JointCommand
from spinemotion.drivers.kuka.protocol import MonitoringSample
from spinemotion.errors import CommandRejected

_EPS = 1e-9


class Phase(enum.IntEnum):
    IDLE = 0
    APPROACH = 1
    SEEK = 2
    SETTLE = 3
    SWEEP = 4
    HOLD = 5
    RETRACT = 6


CONTACT_PHASES = (Phase.SEEK, Phase.SETTLE, Phase.SWEEP, Phase.HOLD)
# `JointCommand.source` per phase (robot/state's `controller`), made once: the loop allocates nothing
SOURCES = {phase: f"sweep/{phase.name.lower()}" for phase in Phase}


@dataclass
class SweepParams:
    """Speeds and distances of a sweep (SI). Defaults suit 3D compounding at 30 frames/s:
    10 mm/s gives a slice every 0.33 mm, finer than the 0.5 mm voxels."""

    speed_m_s: float = 0.01
    accel_m_s2: float = 0.05
    jerk_m_s3: float = 0.5
    approach_height_m: float = 0.03         # pre-contact pose above the expected surface
    approach_speed_m_s: float = 0.05        # Cartesian line from where the probe is to the pre-contact pose
    approach_accel_m_s2: float = 0.2
    approach_jerk_m_s3: float = 2.0
    angular_speed_rad_s: float = 0.3
    angular_accel_rad_s2: float = 1.0
    angular_jerk_rad_s3: float = 10.0
    max_seek_depth_m: float = 0.02          # below the expected surface before "no contact"
    settle_time_s: float = 0.3
    settle_tolerance_n: float = 0.5
    settle_timeout_s: float = 5.0
    retract_height_m: float = 0.03
    retract_speed_m_s: float = 0.03
    retract_accel_m_s2: float = 0.3
    retract_jerk_m_s3: float = 3.0
    emergency_speed_m_s: float = 0.05        # the safety retract: fast, still jerk-limited
    emergency_accel_m_s2: float = 2.0
    emergency_jerk_m_s3: float = 100.0
    max_line_length_m: float = 0.4
    max_ik_residual_m: float = 1e-3          # IK that cannot follow the reference ends the sweep
    joint_limit_margin_rad: float = 0.06     # IK keeps this far from the limits (beyond the supervisor's)
    reach_check_step_m: float = 0.01         # IK checks along the line when planning
    log_capacity: int = 1 << 16              # samples kept of the last sweep (65 s at 1 kHz)
    admittance: AdmittanceParams = field(default_factory=AdmittanceParams)

    def _angular(self) -> tuple[float, float, float]:
        return self.angular_speed_rad_s, self.angular_accel_rad_s2, self.angular_jerk_rad_s3

    def line_limits(self, speed_m_s: float | None = None) -> Limits:
        return Limits(speed_m_s or self.speed_m_s, self.accel_m_s2, self.jerk_m_s3, *self._angular())

    def approach_limits(self) -> Limits:
        return Limits(self.approach_speed_m_s, self.approach_accel_m_s2, self.approach_jerk_m_s3,
                      *self._angular())

    def retract_limits(self, emergency: bool) -> Limits:
        if emergency:
            return Limits(self.emergency_speed_m_s, self.emergency_accel_m_s2, self.emergency_jerk_m_s3)
        return Limits(self.retract_speed_m_s, self.retract_accel_m_s2, self.retract_jerk_m_s3)


# -- Ruckig profiles ----------------------------------------------------------------------------------

@dataclass(frozen=True)
class Limits:
    """Cartesian limits of one motion: along the path (m, s) and about the rotation axis (rad, s)."""

    speed: float
    accel: float
    jerk: float
    angular_speed: float = 0.3
    angular_accel: float = 1.0
    angular_jerk: float = 10.0


def relative_rotvec(T0: np.ndarray, T1: np.ndarray) -> np.ndarray:
    """Rotation vector taking T0's orientation to T1's, in T0's frame."""
    return Rotation.from_matrix(T0[:3, :3].T @ T1[:3, :3]).as_rotvec()


class PoseLine:
    """A straight rest-to-rest motion between two poses, phase-synchronised in (x, y, z, theta).

    theta turns about the fixed axis of the relative rotation, so the orientation is the SLERP of the
    two ends at the same path fraction as the position. Sampling allocates nothing.
    """

    def __init__(self, T0: np.ndarray, T1: np.ndarray, limits: Limits) -> None:
        self.T0, self.T1 = np.array(T0, dtype=float), np.array(T1, dtype=float)
        self.p0, self.p1 = self.T0[:3, 3].copy(), self.T1[:3, 3].copy()
        self.length = float(np.linalg.norm(self.p1 - self.p0))
        self.u = (self.p1 - self.p0) / self.length if self.length > _EPS else np.array([1.0, 0.0, 0.0])
        rotvec = relative_rotvec(self.T0, self.T1)
        self.angle = float(np.linalg.norm(rotvec))
        k = rotvec / self.angle if self.angle > 1e-9 else np.array([0.0, 0.0, 1.0])
        self._K = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
        self._K2 = self._K @ self._K
        self.traj = self._plan(limits)
        self.duration = self.traj.duration

    def _plan(self, lim: Limits) -> Trajectory:
        inp = InputParameter(4)
        inp.current_position = [*self.p0, 0.0]
        inp.target_position = [*self.p1, self.angle]
        scale = np.abs(self.u)
        inp.max_velocity = [*(scale * lim.speed + _EPS), lim.angular_speed]
        inp.max_acceleration = [*(scale * lim.accel + _EPS), lim.angular_accel]
        inp.max_jerk = [*(scale * lim.jerk + _EPS), lim.angular_jerk]
        inp.synchronization = Synchronization.Phase
        return _calculate(inp, "line")

    def sample(self, t: float, out: np.ndarray, v_out: np.ndarray, a_out: np.ndarray) -> float:
        """Writes the pose at time t into `out` (and the linear velocity, acceleration); returns s."""
        t = min(max(t, 0.0), self.duration)
        pos, vel, acc = self.traj.at_time(t)
        theta = pos[3]
        R = np.eye(3) + math.sin(theta) * self._K + (1.0 - math.cos(theta)) * self._K2
        out[:3, :3] = self.T0[:3, :3] @ R
        out[:3, 3] = pos[:3]
        v_out[:], a_out[:] = vel[:3], acc[:3]
        if self.length > _EPS:
            return float(np.dot(np.asarray(pos[:3]) - self.p0, self.u)) / self.length
        return theta / self.angle if self.angle > 1e-9 else 1.0


def plan_move(p: np.ndarray, v: np.ndarray, a: np.ndarray, target: np.ndarray, lim: Limits) -> Trajectory:
    """Position only, from a motion in progress to `target` at rest (time-synchronised per axis)."""
    inp = InputParameter(3)
    inp.current_position = np.asarray(p, dtype=float).tolist()
    inp.current_velocity = np.asarray(v, dtype=float).tolist()
    inp.current_acceleration = np.asarray(a, dtype=float).tolist()
    inp.target_position = np.asarray(target, dtype=float).tolist()
    inp.max_velocity = [lim.speed] * 3
    inp.max_acceleration = [lim.accel] * 3
    inp.max_jerk = [lim.jerk] * 3
    return _calculate(inp, "retract")


def _calculate(inp: InputParameter, what: str) -> Trajectory:
    traj = Trajectory(inp.degrees_of_freedom)
    try:
        result = Ruckig(inp.degrees_of_freedom).calculate(inp, traj)
    except RuntimeError as err:
        raise CommandRejected("sweep", f"no {what} profile within the limits: {err}") from err
    if result not in (Result.Working, Result.Finished):
        raise CommandRejected("sweep", f"no {what} profile within the limits ({result.name})")
    return traj


def line_deviation(points: np.ndarray, p0: np.ndarray, p1: np.ndarray,
                   axis: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(lateral, normal, along) of points relative to the line p0 -> p1 (metres).

    lateral: distance from the line within the tangent plane (the path error of the sweep);
    normal: offset along the probe axis (set by the force law, not an error); along: arc length.
    """
    u = (p1 - p0) / max(float(np.linalg.norm(p1 - p0)), _EPS)
    n = axis - (axis @ u) * u
    n /= np.linalg.norm(n)
    side = np.cross(n, u)
    rel = np.asarray(points, dtype=float) - p0
    return np.abs(rel @ side), rel @ n, rel @ u


# -- the plan (built in the command thread) ------------------------------------------------------------

@dataclass
class SweepPlan:
    """Everything the loop needs to run one sweep; built and checked before it is handed over."""

    T_R_start: np.ndarray           # probe tool frame on the expected surface at the line start
    T_R_end: np.ndarray
    T_R_pre: np.ndarray             # pre-contact pose, approach_height above the start
    line: PoseLine | None           # None: a hold on the start point
    contact_force_n: float
    params: SweepParams

    @property
    def axis(self) -> np.ndarray:
        return self.T_R_start[:3, 2]

    @property
    def hold(self) -> bool:
        return self.line is None

    @property
    def length_m(self) -> float:
        return float(np.linalg.norm(self.T_R_end[:3, 3] - self.T_R_start[:3, 3]))

    def expected_duration_s(self) -> float:
        """Rough time of the motion from the pre-contact pose on (for progress and timeouts)."""
        p = self.params
        seek = (p.approach_height_m + 0.005) / p.admittance.seek_speed_m_s
        line = self.line.duration if self.line is not None else 0.0
        return seek + p.settle_time_s + line + p.retract_height_m / p.retract_speed_m_s + 1.0


def plan_sweep(model: LbrModel, T_R_start: np.ndarray, T_R_end: np.ndarray, q_seed: np.ndarray,
               params: SweepParams, contact_force_n: float, speed_m_s: float | None = None) -> SweepPlan:
    """Checks a sweep request and plans it; CommandRejected says why one cannot be done."""
    p0, p1 = T_R_start[:3, 3], T_R_end[:3, 3]
    axis = T_R_start[:3, 2]
    length = float(np.linalg.norm(p1 - p0))
    if length > params.max_line_length_m:
        raise CommandRejected("sweep", f"line of {length * 1e3:.0f} mm exceeds "
                                       f"{params.max_line_length_m * 1e3:.0f} mm")
    if length > 1e-4 and abs(float((p1 - p0) @ axis)) / length > 0.5:
        angle = math.degrees(math.asin(min(1.0, abs(float((p1 - p0) @ axis)) / length)))
        raise CommandRejected("sweep", f"the line climbs {angle:.0f} deg along the probe axis; "
                                       "a sweep must run along the surface")
    tilt = float(np.linalg.norm(relative_rotvec(T_R_start, T_R_end)))
    if tilt > math.radians(30.0):
        raise CommandRejected("sweep", f"start and end orientations differ by {math.degrees(tilt):.0f} deg "
                                       "(at most 30)")
    T_pre = T_R_start.copy()
    T_pre[:3, 3] = p0 - params.approach_height_m * axis
    ik = IkConfig(limit_margin_rad=params.joint_limit_margin_rad)
    q = _check_path(model, model.fk(q_seed, PROBE).copy(), T_pre, q_seed, ik, "approach", (0.0,))
    _check_path(model, T_R_start, T_R_end, q, ik, "line", (0.0, params.admittance.max_offset_m))
    line = None
    if length > 1e-4 or tilt > 1e-4:
        line = PoseLine(T_R_start, T_R_end, params.line_limits(speed_m_s))
    return SweepPlan(T_R_start.copy(), T_R_end.copy(), T_pre, line, contact_force_n, params)


def _check_path(model: LbrModel, T0: np.ndarray, T1: np.ndarray, q: np.ndarray, ik: IkConfig, what: str,
                depths: tuple[float, ...], step_m: float = 0.01, step_rad: float = 0.15) -> np.ndarray:
    """IK at points along the straight path T0 -> T1 (and `depths` along the probe axis); returns
    the joints at T1. CommandRejected names where the path leaves the reachable, limit-safe space."""
    rotvec = relative_rotvec(T0, T1)
    distance = float(np.linalg.norm(T1[:3, 3] - T0[:3, 3]))
    steps = max(1, math.ceil(max(distance / step_m, float(np.linalg.norm(rotvec)) / step_rad)))
    axis = T0[:3, 2]
    q_end = q
    for i in range(steps + 1):
        s = i / steps
        T = T0.copy()
        T[:3, 3] = T0[:3, 3] + s * (T1[:3, 3] - T0[:3, 3])
        T[:3, :3] = T0[:3, :3] @ Rotation.from_rotvec(s * rotvec).as_matrix()
        for j, d in enumerate(depths):
            T_d = T.copy()
            T_d[:3, 3] += d * axis
            result = solve_ik(model, T_d, q, PROBE, ik)
            if not result.success:
                where = f"{s * 100:.0f} % along the {what}" + (f", {d * 1e3:.0f} mm deep" if d else "")
                raise CommandRejected("sweep", f"{what} unreachable at {where}: {result.reason}")
            if j == 0:
                q_end = result.q
        q = q_end
    return q_end


# -- the loop's IK -----------------------------------------------------------------------------------------

class IkStep:
    """One damped-least-squares step per cycle towards the reference, warm-started from the last command.

    The reference moves at most ~0.1 mm per cycle, so one Gauss-Newton step from the previous
    solution lands within micrometres (the error left is second order); a full iterative solve
    (`control.kinematics.solve_ik`) would cost several times more of the 1 ms cycle for nothing.
    Joint limits (with margin) are enforced by projection, as in solve_ik.
    """

    def __init__(self, model: LbrModel, damping: float = 1e-2, margin_rad: float = 0.06) -> None:
        self.model, self.fid = model.model, model.frame_id(PROBE)
        self.data = model.data
        self.lo, self.hi = model.q_min + margin_rad, model.q_max - margin_rad
        self._damp = damping**2 * np.eye(6)

    def __call__(self, T_target: np.ndarray, q: np.ndarray) -> float:
        """Moves q (in place) one step towards T_target; returns the position error before the step."""
        pin.computeJointJacobians(self.model, self.data, q)  # forward kinematics and joint Jacobians
        current = pin.updateFramePlacement(self.model, self.data, self.fid)
        J = pin.getFrameJacobian(self.model, self.data, self.fid, pin.LOCAL)
        err = pin.log6(current.actInv(pin.SE3(T_target[:3, :3], T_target[:3, 3]))).vector
        q += J.T @ np.linalg.solve(J @ J.T + self._damp, err)
        np.clip(q, self.lo, self.hi, out=q)
        return float(np.sqrt(err[0] ** 2 + err[1] ** 2 + err[2] ** 2))


# -- outcome and record ---------------------------------------------------------------------------------

@dataclass
class SweepTicket:
    """The outcome of a sweep request, completed by the loop."""

    plan: SweepPlan | None
    done: threading.Event = field(default_factory=threading.Event)
    ok: bool | None = None
    reason: str = ""
    phase: Phase = Phase.IDLE
    progress: float = 0.0               # of the line, 0..1
    started_ns: int = field(default_factory=time.time_ns)

    def finish(self, ok: bool, reason: str = "") -> None:
        if not self.done.is_set():
            self.ok, self.reason = ok, reason
            self.done.set()

    def wait(self, timeout_s: float | None = None) -> bool:
        return self.done.wait(timeout_s)


class SweepLog:
    """Per-cycle record of the last sweep, preallocated: what the bench and the plot read."""

    FIELDS = ("t_s", "phase", "force_n", "target_n", "offset_m", "ref_x", "ref_y", "ref_z",
              "ik_error_m", "q1", "q2", "q3", "q4", "q5", "q6", "q7")  # q: measured joints

    def __init__(self, capacity: int) -> None:
        # written now, not np.zeros: calloc'd pages would be faulted in by the loop as rows fill (one
        # page per 32 cycles, the 8 MB of 65 536 rows showing as 1.5 MB/min RSS growth at 200 Hz)
        self.data = np.full((capacity, len(self.FIELDS)), np.nan)
        self.n = 0
        self.t0 = time.monotonic()

    def reset(self) -> None:
        self.n = 0
        self.t0 = time.monotonic()

    def append(self, phase: Phase, force_n: float, target_n: float, offset_m: float, p_ref: np.ndarray,
               ik_error_m: float, q_measured: np.ndarray) -> None:
        if self.n < len(self.data):
            row = self.data[self.n]
            row[0], row[1], row[2] = time.monotonic() - self.t0, phase, force_n
            row[3], row[4] = target_n, offset_m
            row[5:8] = p_ref
            row[8] = ik_error_m
            row[9:16] = q_measured
            self.n += 1

    def measured_positions(self, model: LbrModel) -> np.ndarray:
        """Probe positions in R at the logged measured joints (FK off the loop, for scoring)."""
        return np.array([model.fk(q, PROBE)[:3, 3] for q in self.data[: self.n, 9:16]]).reshape(-1, 3)

    def arrays(self) -> dict[str, np.ndarray]:
        rows = self.data[: self.n].copy()
        return {name: rows[:, i] for i, name in enumerate(self.FIELDS)}


# -- the loop stage -------------------------------------------------------------------------------------

class SweepController:
    """The sweep stage of the robot loop's chain (after move_to, before the safety supervisor)."""

    name = "sweep"

    def __init__(self, model: LbrModel, force: ForceSource, params: SweepParams | None = None) -> None:
        self.model = model  # the loop thread's own model (Pinocchio data is not thread-safe)
        self.force = force
        self.params = params or SweepParams()
        self.admittance = AxialAdmittance(self.params.admittance)
        self.log = SweepLog(self.params.log_capacity)
        self._ik = IkStep(model, margin_rad=self.params.joint_limit_margin_rad)
        self._lock = threading.Lock()
        self._pending: SweepTicket | None = None
        self._pending_retract: tuple[str, SweepTicket] | None = None
        self._ticket: SweepTicket | None = None
        self._plan: SweepPlan | None = None
        self.phase = Phase.IDLE
        self._q = np.zeros(model.n_joints)
        self._t = 0.0
        self._settled_s = 0.0
        self._approach: PoseLine | None = None
        self._retract: Trajectory | None = None
        self._retract_outcome: tuple[bool, str] = (True, "")
        self._retract_done = False
        self._T_ref = np.eye(4)             # the reference of this cycle (probe tool frame in R)
        self._T_line = np.eye(4)            # the planned pose without the force offset
        self._v = np.zeros(3)               # reference velocity and acceleration, for re-planning
        self._a = np.zeros(3)
        self._axis = np.array([0.0, 0.0, -1.0])

    # -- command-thread API ---------------------------------------------------------------------------

    @property
    def busy(self) -> bool:
        return self.phase != Phase.IDLE or self._pending is not None

    @property
    def retracting(self) -> bool:
        return self.phase == Phase.RETRACT

    @property
    def in_contact(self) -> bool:
        return self.phase in CONTACT_PHASES

    @property
    def ticket(self) -> SweepTicket | None:
        return self._ticket or self._pending

    def request(self, plan: SweepPlan) -> SweepTicket:
        """Hands a checked plan to the loop; an earlier request not yet started is superseded."""
        ticket = SweepTicket(plan)
        with self._lock:
            if self._pending is not None:
                self._pending.finish(False, "superseded by a newer sweep")
            self._pending = ticket
        return ticket

    def request_retract(self, reason: str = "retract requested") -> SweepTicket:
        """Ends a sweep or hold in progress with a normal retract; when idle, lifts off from here.

        Returns the ticket that completes when the probe is up (the sweep's own, or the lift's).
        """
        with self._lock:
            ticket = self._ticket or self._pending or SweepTicket(None)
            self._pending_retract = (reason, ticket)
        return ticket

    # -- loop-thread API ------------------------------------------------------------------------------

    def emergency_retract(self, reason: str) -> None:
        """The supervisor's stop: leave the surface now, fast, from whatever motion is in progress."""
        if self.phase == Phase.IDLE:
            self._reference_here()
        self._start_retract(reason, emergency=True, failed=True)

    def on_activate(self, state: MonitoringSample, command: JointCommand) -> None:
        self._q[:] = command.q
        self.phase = Phase.IDLE

    def on_deactivate(self, reason: str) -> None:
        with self._lock:
            pending, self._pending = self._pending, None
        for ticket in (pending, self._ticket):
            if ticket is not None:
                ticket.finish(False, reason)
        self._ticket, self._plan, self._retract, self._approach = None, None, None, None
        self.phase = Phase.IDLE

    def update(self, state: MonitoringSample, command: JointCommand, period_s: float) -> None:
        if self._pending is not None:
            self._start(command)
        if self._pending_retract is not None:
            self._take_retract_request(command)
        if self.phase == Phase.IDLE:
            self._q[:] = command.q
            return
        force_n = axial_force(self.force.force_R(), self._axis)
        self._step_phase(force_n, period_s)
        self._command_reference(state, command, force_n)
        if self._retract_done:
            self._finish(*self._retract_outcome)

    # -- phase changes --------------------------------------------------------------------------------

    def _start(self, command: JointCommand) -> None:
        with self._lock:
            ticket, self._pending = self._pending, None
        if self._ticket is not None:
            self._ticket.finish(False, "superseded by a newer sweep")
        plan = ticket.plan  # type: ignore[union-attr]
        self._ticket, self._plan = ticket, plan
        self._q[:] = command.q
        self._reference_here()
        self._axis = plan.axis.copy()
        self.admittance.target_force_n = plan.contact_force_n
        self.log.reset()
        try:
            self._approach = PoseLine(self._T_ref, plan.T_R_pre, plan.params.approach_limits())
        except CommandRejected as err:
            self._finish(False, err.reason)
            return
        self._t = 0.0
        self._set_phase(Phase.APPROACH)

    def _take_retract_request(self, command: JointCommand) -> None:
        with self._lock:
            (reason, ticket), self._pending_retract = self._pending_retract, None  # type: ignore[misc]
        if self.phase == Phase.IDLE:
            self._ticket = ticket if not ticket.done.is_set() else SweepTicket(None)
            self._q[:] = command.q
            self._reference_here()
            self._start_retract(reason, emergency=False, failed=False)
        elif self.phase != Phase.RETRACT:
            ended_hold = self.phase == Phase.HOLD  # a hold ends by a retract: that is its success
            self._start_retract(reason, emergency=False, failed=not ended_hold)

    def _start_retract(self, reason: str, emergency: bool, failed: bool) -> None:
        """Plans the lift along -a from the reference in its current motion (force offset included)."""
        if self.phase == Phase.RETRACT and not emergency:
            return
        params = self.plan_params
        if self.phase in CONTACT_PHASES:
            self._v += self.admittance.speed_m_s * self._axis
        here = self._T_ref[:3, 3].copy()
        target = here - params.retract_height_m * self._axis
        self._retract = plan_move(here, self._v, self._a, target, params.retract_limits(emergency))
        self._T_line[:] = self._T_ref
        self.admittance.reset()
        self._t = 0.0
        self._retract_done = False
        self._retract_outcome = (not failed, f"{reason}; retracted" if reason and failed else reason)
        self._set_phase(Phase.RETRACT)

    def _reference_here(self) -> None:
        """The reference at the commanded pose, at rest (a start from standstill)."""
        self._T_ref[:] = self.model.fk(self._q, PROBE)
        self._T_line[:] = self._T_ref
        self._axis = self._T_ref[:3, 2].copy()
        self._v[:] = 0.0
        self._a[:] = 0.0

    @property
    def plan_params(self) -> SweepParams:
        return self._plan.params if self._plan is not None else self.params

    # -- per-cycle steps ------------------------------------------------------------------------------

    def _step_phase(self, force_n: float, dt: float) -> None:
        """Advances the phase and sets `_T_line` (the planned pose of this cycle, without d * a)."""
        if self.phase == Phase.APPROACH:
            self._approach_step(dt)
        elif self.phase != Phase.RETRACT:
            self._contact_step(force_n, dt)
            if self.phase == Phase.RETRACT:
                return  # a retract began this cycle, from this cycle's reference
        if self.phase == Phase.RETRACT:
            self._retract_step(dt)

    def _approach_step(self, dt: float) -> None:
        line = self._approach
        assert line is not None and self._plan is not None
        self._t += dt
        line.sample(self._t, self._T_line, self._v, self._a)
        if self._t >= line.duration:
            self.admittance.reset(offset_m=-self._plan.params.approach_height_m)
            self._T_line[:] = self._plan.T_R_start
            self._v[:], self._a[:] = 0.0, 0.0
            self._t = 0.0
            self._set_phase(Phase.SEEK)

    def _contact_step(self, force_n: float, dt: float) -> None:
        plan = self._plan
        assert plan is not None
        d = self.admittance.step(force_n, dt)
        if self.phase == Phase.SEEK:
            if self.admittance.in_contact:
                self._settled_s, self._t = 0.0, 0.0
                self._set_phase(Phase.SETTLE)
            elif d >= plan.params.max_seek_depth_m - 1e-6:
                self._start_retract(f"no contact within {plan.params.max_seek_depth_m * 1e3:.0f} mm "
                                    "below the expected surface", emergency=False, failed=True)
        elif self.phase == Phase.SETTLE:
            self._settle_step(force_n, dt, plan)
        elif self.phase == Phase.SWEEP:
            self._sweep_step(dt, plan)

    def _settle_step(self, force_n: float, dt: float, plan: SweepPlan) -> None:
        self._t += dt
        near = abs(force_n - plan.contact_force_n) <= plan.params.settle_tolerance_n
        self._settled_s = self._settled_s + dt if near else 0.0
        if self._settled_s >= plan.params.settle_time_s:
            self._t = 0.0
            self._set_phase(Phase.HOLD if plan.hold else Phase.SWEEP)
            if plan.hold and self._ticket is not None:
                self._ticket.progress = 1.0
        elif self._t > plan.params.settle_timeout_s:
            self._start_retract(f"contact force did not settle at {plan.contact_force_n:.1f} N "
                                f"within {plan.params.settle_timeout_s:.1f} s (last {force_n:.2f} N)",
                                emergency=False, failed=True)

    def _sweep_step(self, dt: float, plan: SweepPlan) -> None:
        line = plan.line
        assert line is not None
        self._t = min(self._t + dt, line.duration)
        s = line.sample(self._t, self._T_line, self._v, self._a)
        if self._ticket is not None:
            self._ticket.progress = min(max(s, 0.0), 1.0)
        if self._t >= line.duration:
            self._T_ref[:3, 3] = self._T_line[:3, 3] + self.admittance.offset_m * self._axis
            self._start_retract("", emergency=False, failed=False)

    def _retract_step(self, dt: float) -> None:
        traj = self._retract
        assert traj is not None
        self._t = min(self._t + dt, traj.duration)
        p, v, a = traj.at_time(self._t)
        self._T_line[:3, 3] = p
        self._v[:], self._a[:] = v, a
        self._retract_done = self._t >= traj.duration

    def _command_reference(self, state: MonitoringSample, command: JointCommand, force_n: float) -> None:
        """Reference = planned pose + d * a (in contact phases); one warm-started IK step to joints."""
        contact = self.phase in CONTACT_PHASES
        d = self.admittance.offset_m if contact else 0.0
        self._T_ref[:] = self._T_line
        if contact:
            self._T_ref[:3, 3] += d * self._axis
        error_m = self._ik(self._T_ref, self._q)
        command.q[:] = self._q
        command.source = SOURCES[self.phase]
        self.log.append(self.phase, force_n, self.admittance.target_force_n, d, self._T_ref[:3, 3], error_m,
                        state.q_measured)
        if error_m > self.params.max_ik_residual_m and self.phase != Phase.RETRACT:
            self._start_retract(f"IK cannot follow the reference ({error_m * 1e3:.1f} mm behind: a joint "
                                "limit or singularity)", emergency=False, failed=True)

    def _set_phase(self, phase: Phase) -> None:
        self.phase = phase
        if self._ticket is not None:
            self._ticket.phase = phase

    def _finish(self, ok: bool, reason: str) -> None:
        self._retract_done = False
        if self._ticket is not None:
            if ok and self._ticket.plan is not None and not self._ticket.plan.hold:
                self._ticket.progress = 1.0
            self._ticket.finish(ok, reason)
        self._ticket, self._retract, self._approach, self._plan = None, None, None, None
        self._set_phase(Phase.IDLE)
