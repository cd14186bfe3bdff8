"""The control layer's part of the robot node: the sweep and safety stages and their command handlers.

The robot node (drivers/kuka/node.py) owns the FRI loop; it puts `stages.controllers` at the end of
its chain (after move_to: sweep, then the supervisor last) and serves `robot/cmd/sweep` and
`robot/cmd/retract` with `handle_sweep` / `handle_retract`. Requests carry probe *image* poses T_R_U
(what the protocol plans in); the stages work in the robot model's probe tool frame, so the probe
calibration T_F_U converts: T_R_probe = T_R_U @ inv(T_F_U) @ T_F_probe.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from spinemotion.control.force import AdmittanceParams, EstimatorForce, ForceSource, StreamForce
from spinemotion.control.kinematics import LbrModel
from spinemotion.control.safety import SafetyParams, SafetySupervisor, Trip, TripLog
from spinemotion.control.sweep import Phase, SweepController, SweepParams, SweepTicket, plan_sweep
from spinemotion.errors import CommandRejected
from spinemotion.geometry import from_quat, inv, make_T
from spinemotion.msgs import CommandReply, Pose, ScanState, SimpleRequest, SweepRequest, Wrench

log = logging.getLogger(__name__)


def sweep_params_from_config(scan: object, limits: object | None = None) -> SweepParams:
    """SweepParams from the rig config's `scan` section (and the joint margin of `safety`)."""
    admittance = AdmittanceParams(
        target_force_n=scan.contact_force,  # type: ignore[attr-defined]
        damping_n_s_per_m=scan.force_damping,  # type: ignore[attr-defined]
        mass_kg=scan.force_mass,  # type: ignore[attr-defined]
    )
    return SweepParams(
        speed_m_s=scan.sweep_speed,  # type: ignore[attr-defined]
        accel_m_s2=scan.sweep_acceleration,  # type: ignore[attr-defined]
        jerk_m_s3=scan.sweep_jerk,  # type: ignore[attr-defined]
        approach_height_m=scan.approach_height,  # type: ignore[attr-defined]
        retract_height_m=scan.retract_height,  # type: ignore[attr-defined]
        joint_limit_margin_rad=(limits.joint_limit_margin + 0.01 if limits is not None  # type: ignore[attr-defined]
                                else SweepParams.joint_limit_margin_rad),
        admittance=admittance,
    )


# Image axes on the probe tool frame: columns along the tool's x, depth along its z (into the body),
# out of plane along -y; the origin is the top-left pixel, half an image width to the -x side.
R_PROBE_U = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])


def nominal_T_F_U(T_F_probe: np.ndarray, width_m: float) -> np.ndarray:
    """The probe calibration by design (holder drawing): the image plane through the tool axis."""
    return np.asarray(T_F_probe, dtype=float) @ make_T(R_PROBE_U, [-0.5 * width_m, 0.0, 0.0])


def image_width_m(config: object) -> float:
    """Width of the B-mode image: the ROI's columns (256 without one) times the column spacing."""
    us = config.us  # type: ignore[attr-defined]
    return (us.roi[2] if us.roi else 256) * us.spacing[0]


def probe_calibration(config: object, T_F_probe: np.ndarray) -> np.ndarray:
    """T_F_U from the calibration file of the rig config, else the nominal one (logged)."""
    path = config.calibration.T_F_U  # type: ignore[attr-defined]
    if path is not None:
        from spinemotion.fusion.calibration import load_transform

        return load_transform(path)
    log.warning("calibration.T_F_U not set: sweeps use the nominal probe calibration of the holder")
    return nominal_T_F_U(T_F_probe, image_width_m(config))


def pose_to_T(pose: Pose, what: str) -> np.ndarray:
    """A message Pose as a 4x4; CommandRejected for a missing or non-unit orientation."""
    q = pose.orientation
    quat = np.array([q.x, q.y, q.z, q.w])
    norm = float(np.linalg.norm(quat))
    if not np.isfinite(quat).all() or abs(norm - 1.0) > 1e-3:
        raise CommandRejected("sweep", f"{what} orientation is not a unit quaternion (norm {norm:.4f})")
    p = pose.position
    position = np.array([p.x, p.y, p.z])
    if not np.isfinite(position).all():
        raise CommandRejected("sweep", f"{what} position is not finite")
    return from_quat(quat / norm, position)


@dataclass
class LoopAccess:
    """What the command handlers may see and do of the robot loop (all thread-safe)."""

    current_q: Callable[[], np.ndarray]     # measured joint positions, for planning seeds
    is_active: Callable[[], bool]           # FRI COMMANDING_ACTIVE and the chain commanding
    is_held: Callable[[], bool]             # holding after a safety trip
    rearm: Callable[[], None]               # resume the chain after a trip

    @classmethod
    def of(cls, client: object) -> LoopAccess:
        """For a `drivers.kuka.client.FriClient`."""
        return cls(
            current_q=lambda: client.state.q_measured.copy(),  # type: ignore[attr-defined]
            is_active=lambda: bool(client.active),  # type: ignore[attr-defined]
            is_held=lambda: client.command.source == "tripped",  # type: ignore[attr-defined]
            rearm=client.rearm,  # type: ignore[attr-defined]
        )


class ScanningStages:
    """Sweep controller + safety supervisor for one robot loop, with the node's command handlers.

    Two models: `loop_model` belongs to the loop thread (the stages' per-cycle IK and FK),
    `plan_model` to the command threads (planning IK), as Pinocchio data is not thread-safe.
    """

    def __init__(self, loop_model: LbrModel, plan_model: LbrModel, force: ForceSource,
                 sweep_params: SweepParams, safety_params: SafetyParams, T_F_U: np.ndarray,
                 loop: LoopAccess, trips: TripLog | None = None) -> None:
        self.plan_model = plan_model
        self.sweep_params = sweep_params
        self.T_U_probe = inv(np.asarray(T_F_U, dtype=float)) @ loop_model.T_F_probe
        self.loop = loop
        self.trips = trips or TripLog()
        self.sweep = SweepController(loop_model, force, sweep_params)
        self.supervisor = SafetySupervisor(loop_model, safety_params, force, self.sweep, self.trips)
        self._box = (np.asarray(safety_params.workspace_min_m), np.asarray(safety_params.workspace_max_m))

    @classmethod
    def for_estimator(cls, config: object, estimator: object, T_F_U: np.ndarray, loop: LoopAccess,
                      force: ForceSource | None = None) -> ScanningStages:
        """From a RigConfig, with the torque-based force of the node's StateEstimator by default."""
        loop_model = estimator.model  # type: ignore[attr-defined]
        plan_model = LbrModel(T_F_probe=loop_model.T_F_probe)
        safety = SafetyParams.from_config(config.safety, loop_model.v_max)  # type: ignore[attr-defined]
        params = sweep_params_from_config(config.scan, config.safety)  # type: ignore[attr-defined]
        return cls(loop_model, plan_model, force or EstimatorForce(estimator), params, safety, T_F_U, loop)

    @property
    def controllers(self) -> list[object]:
        """The stages to append to the loop's chain, in order."""
        return [self.sweep, self.supervisor]

    # -- command handlers (command threads) -----------------------------------------------------------

    def start_sweep(self, request: SweepRequest) -> SweepTicket:
        """Checks and plans a sweep request and hands it to the loop; CommandRejected with the reason."""
        if not self.loop.is_active():
            raise CommandRejected("sweep", "the robot is not commanding (FRI not COMMANDING_ACTIVE)")
        if self.loop.is_held():
            raise CommandRejected("sweep", "the robot is held after a safety trip; retract first")
        if self.sweep.busy:
            raise CommandRejected("sweep", f"a sweep is in progress ({self.sweep.phase.name.lower()})")
        T_start = pose_to_T(request.start, "start") @ self.T_U_probe
        T_end = pose_to_T(request.end, "end") @ self.T_U_probe
        for name, T in (("start", T_start), ("end", T_end)):
            self._check_box(name, T[:3, 3])
        force = request.contact_force or self.sweep_params.admittance.target_force_n
        limit = self.supervisor.params.max_contact_force_n
        if not 0.5 <= force <= 0.6 * limit:
            raise CommandRejected("sweep", f"contact force {force:.1f} N outside 0.5..{0.6 * limit:.1f} N "
                                           "(60 % of the safety limit)")
        plan = plan_sweep(self.plan_model, T_start, T_end, self.loop.current_q(), self.sweep_params, force,
                          request.speed or None)
        log.info("sweep: %.0f mm at %.1f mm/s, %.1f N", plan.length_m * 1e3,
                 (request.speed or self.sweep_params.speed_m_s) * 1e3, force)
        ticket = self.sweep.request(plan)
        if not self.loop.is_active():  # commanding ended while planning: nobody would take it over
            ticket.finish(False, "FRI commanding ended while the sweep was planned")
        return ticket

    def handle_sweep(self, request: SweepRequest) -> CommandReply:
        """A sweep replies when it is over (retracted); a hold (start == end) once it holds the contact,
        and goes on holding until `retract` (the caller watches robot/state's controller)."""
        ticket = self.start_sweep(request)
        if not request.wait:
            return CommandReply(stamp_ns=time.time_ns(), accepted=True, done=False)
        timeout = 60.0 + 3.0 * ticket.plan.expected_duration_s()  # type: ignore[union-attr]
        if ticket.plan is not None and ticket.plan.hold:
            deadline = time.monotonic() + timeout
            while ticket.phase != Phase.HOLD and not ticket.done.is_set() and time.monotonic() < deadline:
                ticket.wait(0.02)
            if ticket.phase == Phase.HOLD and not ticket.done.is_set():
                return CommandReply(stamp_ns=time.time_ns(), accepted=True, done=True, reason="holding")
        if not ticket.wait(timeout):
            return CommandReply(stamp_ns=time.time_ns(), accepted=True, done=False,
                                reason=f"sweep not finished after {timeout:.0f} s ({ticket.phase.name})")
        return CommandReply(stamp_ns=time.time_ns(), accepted=True, done=bool(ticket.ok),
                            reason=ticket.reason)

    def handle_retract(self, request: SimpleRequest) -> CommandReply:
        """Ends a sweep or hold with a normal lift; idle or held after a trip, lifts off from here."""
        if not self.loop.is_active():
            raise CommandRejected("retract", "the robot is not commanding (FRI not COMMANDING_ACTIVE)")
        reason = request.reason or "retract requested"
        if self.loop.is_held():
            self.loop.rearm()  # the chain restarts from the held position; the lift comes next
        ticket = self.sweep.request_retract(reason)
        p = self.sweep_params
        if not ticket.wait(5.0 + 3.0 * p.retract_height_m / p.retract_speed_m_s):
            return CommandReply(stamp_ns=time.time_ns(), accepted=True, done=False,
                                reason=f"retract not finished ({self.sweep.phase.name.lower()})")
        return CommandReply(stamp_ns=time.time_ns(), accepted=True, done=True, reason=ticket.reason)

    def handle_stop(self, request: SimpleRequest) -> CommandReply:
        """Software stop: the supervisor holds the arm at its next cycle."""
        self.supervisor.request_stop(request.reason or "stop command")
        return CommandReply(stamp_ns=time.time_ns(), accepted=True, done=True)

    def _check_box(self, name: str, p: np.ndarray) -> None:
        lo, hi = self._box
        if np.any(p < lo) or np.any(p > hi):
            where = ", ".join(f"{v * 1e3:.0f}" for v in p)
            raise CommandRejected("sweep", f"{name} point ({where}) mm in R is outside the workspace box")


# -- wiring into the robot node (drivers/kuka/node.py) ----------------------------------------------------

def node_stages(node: object) -> ScanningStages:
    """The stages of a `drivers.kuka.node.RobotNode`: its config, its loop's estimator and model, and
    its FRI client looked up at call time (the node replaces the client after a fault)."""
    config = node.config  # type: ignore[attr-defined]

    def client():
        if node.client is None:  # type: ignore[attr-defined]
            raise CommandRejected("sweep", "the FRI loop is not running")
        return node.client  # type: ignore[attr-defined]

    loop = LoopAccess(
        current_q=lambda: client().state.q_measured.copy(),
        is_active=lambda: node.fault is None and node.client is not None and node.client.active,  # type: ignore[attr-defined]
        is_held=lambda: client().command.source == "tripped",
        rearm=lambda: client().rearm(),
    )
    estimator = node.estimator  # type: ignore[attr-defined]
    force: ForceSource | None = None
    if config.scan.force_source == "ft":
        force = StreamForce(np.eye(3), lambda: estimator.T_R_F[:3, :3])
    T_F_U = probe_calibration(config, node.T_F_probe)  # type: ignore[attr-defined]
    return ScanningStages.for_estimator(config, estimator, T_F_U, loop, force)


def serve_stages(stages: ScanningStages, bus: object, stop: threading.Event) -> threading.Thread:
    """Serves `robot/cmd/sweep|retract|safety_stop`, subscribes `ft/wrench` when that is the force
    source, and publishes every supervisor trip on `scan/state` from a thread of its own."""
    bus.serve("sweep", SweepRequest, CommandReply, stages.handle_sweep)  # type: ignore[attr-defined]
    bus.serve("retract", SimpleRequest, CommandReply, stages.handle_retract)  # type: ignore[attr-defined]
    bus.serve("safety_stop", SimpleRequest, CommandReply, stages.handle_stop)  # type: ignore[attr-defined]
    if isinstance(stages.sweep.force, StreamForce):
        bus.subscriber("ft/wrench", Wrench, stages.sweep.force.on_wrench, maxlen=1)  # type: ignore[attr-defined]
    publisher = bus.publisher("state", ScanState, node="scan")  # type: ignore[attr-defined]

    def publish_trips() -> None:
        while not stop.is_set():
            for trip in stages.trips.take(timeout_s=0.2):
                try:
                    publisher.put(trip_message(trip, stages))
                except Exception as err:  # zenoh's own error when the node's bus closes under us
                    if stop.is_set():
                        return
                    log.error("robot: trip %s not published: %s", trip.kind, err)

    thread = threading.Thread(target=publish_trips, name="safety-trips", daemon=True)
    thread.start()
    return thread


def trip_message(trip: Trip, stages: ScanningStages) -> ScanState:
    """A trip as the scan state operators and the protocol see (status names the robot's end state)."""
    status = "retracted" if trip.action == "retract" else "held"
    return ScanState(stamp_ns=trip.stamp_ns, step="robot", status=f"safety_{status}",
                     trip_reason=f"{trip.kind}: {trip.reason}",
                     message=f"safety supervisor: {trip.reason}; robot {status}",
                     progress=stages.sweep.ticket.progress if stages.sweep.ticket is not None else 0.0)
