"""The safety supervisor: the last stage of the robot loop, checking every command before it is sent.

It trusts no controller before it: each cycle it checks the command about to go out and the state
that came in against the rig's `safety` limits, and on a violation it either
- *retracts* (contact force above the limit: the safe action with a probe on a body is to leave the
  surface, fast, along the probe axis; the sweep stage runs the lift, jerk-limited), or
- *holds* (every other limit, and a software stop): it raises SafetyTrip, and the FRI client then
  keeps sending the last command, so the arm stands still under the controller's servo, and drops
  every plan in progress; commanding resumes only after an explicit re-arm.
A force that is still above the limit after `retract_timeout_s` of retracting also holds.

Every trip becomes a `Trip` record in a bounded `TripLog`, which the robot node drains from its
own thread onto `scan/state`: nothing in the loop blocks on the bus. All limits are SI and come from
`SafetyLimits` in the rig config (`SafetyParams.from_config`).
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from spinemotion.control.force import ForceSource, LowPass
from spinemotion.control.kinematics import PROBE, LbrModel
from spinemotion.drivers.kuka.base import JointCommand
from spinemotion.drivers.kuka.protocol import MonitoringSample, Quality
from spinemotion.errors import SafetyTrip


@dataclass
class SafetyParams:
    """The supervisor's limits (SI). Build from the rig config with `from_config`."""

    max_contact_force_n: float = 15.0
    workspace_min_m: tuple[float, float, float] = (0.2, -0.5, 0.0)
    workspace_max_m: tuple[float, float, float] = (0.9, 0.5, 0.8)
    joint_limit_margin_rad: float = 0.05
    max_joint_speed_rad_s: Sequence[float] | float = 0.75
    max_cartesian_speed_m_s: float = 0.1      # while the sweep stage is busy (at or near the body)
    max_free_speed_m_s: float = 0.5           # in any other motion (move_to in free space)
    speed_tolerance: float = 1.05             # planners run exactly at their limits: allow rounding
    max_tracking_error_rad: float = 0.05
    min_fri_quality: int = Quality.GOOD
    force_cutoff_hz: float = 40.0          # the supervisor's own low-pass of the raw force estimate
    retract_timeout_s: float = 1.0
    max_force_age_s: float = 0.1           # a force reading older than this, in contact: retract

    @classmethod
    def from_config(cls, limits: object, v_max: np.ndarray) -> SafetyParams:
        """From a `spinemotion.config.SafetyLimits` and the arm's joint velocity limits (rad/s)."""
        return cls(
            max_contact_force_n=limits.max_contact_force,  # type: ignore[attr-defined]
            workspace_min_m=tuple(limits.workspace_min),  # type: ignore[attr-defined]
            workspace_max_m=tuple(limits.workspace_max),  # type: ignore[attr-defined]
            joint_limit_margin_rad=limits.joint_limit_margin,  # type: ignore[attr-defined]
            max_joint_speed_rad_s=tuple(np.asarray(v_max) * limits.velocity_scale),  # type: ignore[attr-defined]
            max_cartesian_speed_m_s=limits.max_cartesian_speed,  # type: ignore[attr-defined]
            max_free_speed_m_s=limits.max_free_space_speed,  # type: ignore[attr-defined]
            max_tracking_error_rad=limits.max_tracking_error,  # type: ignore[attr-defined]
            min_fri_quality=Quality[limits.min_fri_quality],  # type: ignore[attr-defined]
        )


@dataclass(frozen=True)
class Trip:
    stamp_ns: int
    kind: str           # force, stop, fri_quality, tracking, joint_limit, joint_speed, cartesian_speed,
    #                     workspace
    reason: str
    action: str         # "retract" or "hold"
    monotonic_s: float = 0.0


class TripLog:
    """Trips in the order they happened (bounded); the loop appends, another thread takes them."""

    def __init__(self, maxlen: int = 256) -> None:
        self._trips: deque[Trip] = deque(maxlen=maxlen)
        self._ready = threading.Condition()
        self.count = 0
        self.last: Trip | None = None

    def add(self, trip: Trip) -> None:
        with self._ready:
            self._trips.append(trip)
            self.count += 1
            self.last = trip
            self._ready.notify_all()

    def take(self, timeout_s: float | None = None) -> list[Trip]:
        """Every trip not taken yet, waiting up to `timeout_s` for the first."""
        with self._ready:
            self._ready.wait_for(lambda: self._trips, timeout=timeout_s)
            out = list(self._trips)
            self._trips.clear()
            return out


class Retractor(Protocol):
    """The stage that can lift the probe off the surface (the sweep controller)."""

    @property
    def retracting(self) -> bool: ...

    @property
    def in_contact(self) -> bool: ...

    @property
    def busy(self) -> bool: ...

    def emergency_retract(self, reason: str) -> None: ...


class SafetySupervisor:
    """Checks force, FRI quality, tracking, joint limits and speeds, probe speed and workspace."""

    name = "safety"

    def __init__(self, model: LbrModel, params: SafetyParams, force: ForceSource,
                 retractor: Retractor | None = None, trips: TripLog | None = None) -> None:
        self.model = model  # the loop thread's own model
        self.params = params
        self.force = force
        self.retractor = retractor
        self.trips = trips or TripLog()
        n = model.n_joints
        self._q_lo = model.q_min + params.joint_limit_margin_rad
        self._q_hi = model.q_max - params.joint_limit_margin_rad
        qd_max = np.broadcast_to(np.asarray(params.max_joint_speed_rad_s, dtype=float), (n,))
        self._qd_max = qd_max * params.speed_tolerance
        self._box_lo = np.asarray(params.workspace_min_m, dtype=float)
        self._box_hi = np.asarray(params.workspace_max_m, dtype=float)
        self._force_filter = LowPass(params.force_cutoff_hz)
        self._last_q = np.zeros(n)
        self._last_p = np.zeros(3)
        self._stop_reason: str | None = None
        self._retract_started: float | None = None
        self.force_n = 0.0                  # the supervisor's view of |F|, for state messages

    def request_stop(self, reason: str = "operator") -> None:
        """Software stop: the next cycle holds the arm (thread-safe; cleared by a re-arm)."""
        self._stop_reason = reason or "operator"

    # -- Controller interface -------------------------------------------------------------------------

    def on_activate(self, state: MonitoringSample, command: JointCommand) -> None:
        self._last_q[:] = command.q
        self._last_p[:] = self.model.fk(command.q, PROBE)[:3, 3]
        self._stop_reason = None
        self._retract_started = None

    def on_deactivate(self, reason: str) -> None:
        self._retract_started = None

    def update(self, state: MonitoringSample, command: JointCommand, period_s: float) -> None:
        if self._stop_reason is not None:
            self._hold("stop", f"software stop ({self._stop_reason})")
        if state.quality < self.params.min_fri_quality:
            self._hold("fri_quality", f"FRI quality {Quality(state.quality).name} below "
                                      f"{Quality(self.params.min_fri_quality).name}")
        self._check_force(period_s)
        self._check_tracking(state)
        self._check_command(command, max(period_s, 1e-4))

    # -- checks ---------------------------------------------------------------------------------------

    def _check_force(self, dt: float) -> None:
        raw = getattr(self.force, "raw_force_R", None)
        force = self._force_filter.update(raw() if raw is not None else self.force.force_R(), dt)
        self.force_n = float(np.sqrt(force @ force))
        limit = self.params.max_contact_force_n
        retracting = self.retractor is not None and self.retractor.retracting
        if self._retract_started is not None and not retracting:
            self._retract_started = None  # the lift is over
        stale = self.force.age_s() > self.params.max_force_age_s
        if self.force_n <= limit and not (stale and self.retractor is not None and self.retractor.in_contact):
            return
        now = time.monotonic()
        if self._retract_started is None and self.retractor is not None:
            reason = (f"contact force {self.force_n:.1f} N above {limit:.1f} N" if self.force_n > limit else
                      f"no force reading from {self.force.name} for {self.force.age_s():.2f} s in contact")
            self._record("force", reason, "retract")
            self.retractor.emergency_retract(reason)
            self._retract_started = now
        elif self._retract_started is None or now - self._retract_started > self.params.retract_timeout_s:
            self._hold("force", f"contact force {self.force_n:.1f} N above {limit:.1f} N "
                                "and not relieved by retracting")

    def _check_tracking(self, state: MonitoringSample) -> None:
        error = np.abs(state.q_measured - self._last_q)
        j = int(np.argmax(error))
        if error[j] > self.params.max_tracking_error_rad:
            self._hold("tracking", f"A{j + 1} lags its command by {np.degrees(error[j]):.2f} deg "
                                   f"(limit {np.degrees(self.params.max_tracking_error_rad):.2f} deg)")

    def _check_command(self, command: JointCommand, dt: float) -> None:
        q = command.q
        out = (q < self._q_lo) | (q > self._q_hi)
        if out.any():
            j = int(np.argmax(out))
            margin = np.degrees(self.params.joint_limit_margin_rad)
            self._hold("joint_limit", f"A{j + 1} commanded to {np.degrees(q[j]):.2f} deg, within "
                                      f"{margin:.1f} deg of its limit")
        speed = np.abs(q - self._last_q) / dt
        over = speed > self._qd_max
        if over.any():
            j = int(np.argmax(over))
            self._hold("joint_speed", f"A{j + 1} commanded at {np.degrees(speed[j]):.1f} deg/s "
                                      f"(limit {np.degrees(self._qd_max[j]):.1f} deg/s)")
        p = self.model.fk(q, PROBE)[:3, 3]
        v = float(np.linalg.norm(p - self._last_p)) / dt
        near_body = self.retractor is not None and self.retractor.busy
        limit = self.params.max_cartesian_speed_m_s if near_body else self.params.max_free_speed_m_s
        if v > limit * self.params.speed_tolerance:
            where = "in a sweep" if near_body else "in free space"
            self._hold("cartesian_speed", f"probe commanded at {v * 1e3:.0f} mm/s {where} "
                                          f"(limit {limit * 1e3:.0f} mm/s)")
        if np.any(p < self._box_lo) or np.any(p > self._box_hi):
            where = ", ".join(f"{v * 1e3:.0f}" for v in p)
            self._hold("workspace", f"probe commanded to ({where}) mm in R, outside the workspace box")
        self._last_q[:] = q
        self._last_p[:] = p

    def _record(self, kind: str, reason: str, action: str) -> None:
        self.trips.add(Trip(time.time_ns(), kind, reason, action, time.monotonic()))

    def _hold(self, kind: str, reason: str) -> None:
        self._record(kind, reason, "hold")
        raise SafetyTrip(reason)
