"""Contact-force control along the probe axis: an admittance law, and the force sources it reads.

The probe presses into the gelatin along its own axis `a` (unit, pointing into the body). The sweep
moves tangentially on a planned line; this law moves the probe along `a` by an offset `d` so that the
contact force f = -F_R . a (F_R: force of the tissue on the probe) stays at the target:

    M d'' + B d' = f_target - f          (admittance: a virtual mass M on a damper B)

With a tissue of stiffness k, f = k d + const, so the closed loop is first order with time constant
B / k once M is small: the law needs no tissue model, and integral action makes the steady force
exact on any stiffness. Gains (defaults below, SI):

- B = 200 N s/m. Crossover k/B: 10 rad/s on the emulator's default gelatin (2000 N/m, time constant
  0.1 s), 25 rad/s at 5000 N/m. Against the 10 Hz low-pass of the torque-based force estimate and
  one loop cycle of delay this keeps more than 45 deg phase margin up to about 8000 N/m, which
  covers soft gelatin (~500 N/m) to firm tissue phantoms; the closed-loop tests step the stiffness.
- M = 2 kg (velocity lag M/B = 10 ms): smooths the noise of the estimate before it becomes motion.
- |d'| <= 20 mm/s and |d''| <= 0.5 m/s^2: bounded, gentle corrections; the offset is bounded too,
  so a lost contact (the probe falls off the phantom's edge) cannot drive the probe far into space.

The law is a plain object stepped once per loop cycle; it allocates nothing per step.
"""

from __future__ import annotations

import math
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np


@dataclass
class AdmittanceParams:
    """Gains and limits of the axial admittance (SI units)."""

    target_force_n: float = 5.0
    damping_n_s_per_m: float = 200.0      # B
    mass_kg: float = 2.0                  # M
    max_speed_m_s: float = 0.02           # |d'| limit in contact
    max_accel_m_s2: float = 0.5           # |d''| limit
    seek_speed_m_s: float = 0.01          # |d'| limit while no contact has been made yet
    min_offset_m: float = -0.05           # d never leaves [min, max] (relative to the planned surface)
    max_offset_m: float = 0.03
    contact_threshold_n: float = 1.0      # f above this counts as contact

    def __post_init__(self) -> None:
        if self.damping_n_s_per_m <= 0 or self.mass_kg < 0:
            raise ValueError("admittance needs damping > 0 and mass >= 0")
        if not self.min_offset_m < self.max_offset_m:
            raise ValueError("admittance offset range is empty")


class AxialAdmittance:
    """The admittance state: offset d along the probe axis (m, + into the body) and its rate."""

    def __init__(self, params: AdmittanceParams | None = None) -> None:
        self.params = params or AdmittanceParams()
        self.target_force_n = self.params.target_force_n
        self.offset_m = 0.0
        self.speed_m_s = 0.0
        self.in_contact = False
        self.force_n = 0.0

    def reset(self, offset_m: float = 0.0, speed_m_s: float = 0.0) -> None:
        self.offset_m = float(offset_m)
        self.speed_m_s = float(speed_m_s)
        self.in_contact = False

    def step(self, force_n: float, dt_s: float) -> float:
        """Advances by dt with the measured axial contact force; returns the new offset d."""
        p = self.params
        self.force_n = force_n
        if force_n > p.contact_threshold_n:
            self.in_contact = True
        error = self.target_force_n - force_n
        v_limit = p.max_speed_m_s if self.in_contact else p.seek_speed_m_s
        wanted = min(max(error / p.damping_n_s_per_m, -v_limit), v_limit)
        if p.mass_kg > 0.0:  # first-order lag of the velocity, time constant M / B, then an accel limit
            alpha = 1.0 - math.exp(-dt_s * p.damping_n_s_per_m / p.mass_kg)
            dv = alpha * (wanted - self.speed_m_s)
        else:
            dv = wanted - self.speed_m_s
        max_dv = p.max_accel_m_s2 * dt_s
        self.speed_m_s += min(max(dv, -max_dv), max_dv)
        offset = self.offset_m + self.speed_m_s * dt_s
        if not p.min_offset_m <= offset <= p.max_offset_m:
            offset = min(max(offset, p.min_offset_m), p.max_offset_m)
            self.speed_m_s = 0.0
        self.offset_m = offset
        return offset


def axial_force(force_R: np.ndarray, axis_R: np.ndarray) -> float:
    """Contact force along the probe axis: the tissue pushes back against the axis, so f = -F . a."""
    return -float(force_R[0] * axis_R[0] + force_R[1] * axis_R[1] + force_R[2] * axis_R[2])


class LowPass:
    """First-order low-pass of a vector, for the supervisor's fast look at the raw force estimate."""

    def __init__(self, cutoff_hz: float, size: int = 3) -> None:
        self.cutoff_hz = cutoff_hz
        self.value = np.zeros(size)
        self._primed = False

    def update(self, x: np.ndarray, dt_s: float) -> np.ndarray:
        if not self._primed:
            self.value[:] = x
            self._primed = True
        else:
            self.value += (1.0 - math.exp(-2.0 * math.pi * self.cutoff_hz * dt_s)) * (x - self.value)
        return self.value


class ForceSource(Protocol):
    """Where the controllers read the probe contact force: force of the tissue on the probe, N in R."""

    name: str

    def force_R(self) -> np.ndarray: ...

    def age_s(self) -> float:
        """Seconds since the value was last refreshed (inf when never)."""
        ...


class EstimatorForce:
    """The force from the robot's external-torque estimate (`StateEstimator`), refreshed every cycle."""

    name = "torque_estimate"

    def __init__(self, estimator: object) -> None:
        self._estimator = estimator

    def force_R(self) -> np.ndarray:
        return self._estimator.force.force  # type: ignore[attr-defined]

    def raw_force_R(self) -> np.ndarray:
        return self._estimator.force.raw[:3]  # type: ignore[attr-defined]

    def age_s(self) -> float:
        return 0.0  # the estimator runs after every accepted monitoring message


class StreamForce:
    """The force from the CAN sensor's `ft/wrench` stream, rotated into R by the current flange pose.

    `on_wrench` is the bus callback; the sensor frame S is fixed on the flange (T_F_S from the rig),
    so F_R = R_R_F(q) R_F_S F_S. A sensor that falls silent ages, and the sweep stops on a stale force.
    """

    name = "ft_sensor"

    def __init__(self, R_F_S: np.ndarray, R_R_F: Callable[[], np.ndarray]) -> None:
        self._R_F_S = np.asarray(R_F_S, dtype=float)
        self._R_R_F = R_R_F
        self._force_S = np.zeros(3)
        self._stamp = -math.inf
        self._lock = threading.Lock()
        self._out = np.zeros(3)

    def on_wrench(self, msg: object) -> None:
        if not getattr(msg, "valid", True):
            return
        f = msg.force  # type: ignore[attr-defined]
        with self._lock:
            self._force_S[:] = (f.x, f.y, f.z)  # the tissue's force on the probe, in the sensor frame
            self._stamp = time.monotonic()

    def force_R(self) -> np.ndarray:
        with self._lock:
            self._out[:] = self._R_R_F() @ (self._R_F_S @ self._force_S)
        return self._out

    def age_s(self) -> float:
        return time.monotonic() - self._stamp
