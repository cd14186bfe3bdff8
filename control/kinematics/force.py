"""Contact wrench at the probe from the controller's external joint torques.

tau_ext = J(q)^T w, with J the probe frame's Jacobian in the base frame, so w is recovered by a
damped pseudo-inverse of J^T (damping keeps it bounded near singularities). The raw estimate is
noisy (joint-torque sensor noise and model error), hence a first-order low-pass and then a deadband
that reads small residuals as "no contact". Convention: `tau_ext` is the torque the environment
applies to the joints (KUKA's externalTorque) and the result is the wrench the environment applies
to the probe, in R, about the probe origin: pressing the probe down onto a surface gives +z force.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from spinemotion.control.kinematics.model import PROBE, LbrModel


@dataclass
class ForceEstimatorConfig:
    damping: float = 0.01          # lambda of the damped pseudo-inverse
    cutoff_hz: float = 10.0        # first-order low-pass on the wrench
    force_deadband_n: float = 0.5  # filtered |F| below this reads as 0
    torque_deadband_nm: float = 0.05


def wrench_from_joint_torques(J: np.ndarray, tau_ext: np.ndarray, damping: float) -> np.ndarray:
    """w = (J J^T + lambda^2 I)^-1 J tau: the damped least-squares solution of J^T w = tau."""
    return np.linalg.solve(J @ J.T + damping**2 * np.eye(6), J @ tau_ext)


class ProbeForceEstimator:
    """Filtered probe wrench from (q, tau_ext), one update per loop cycle."""

    def __init__(self, model: LbrModel, frame: str = PROBE,
                 config: ForceEstimatorConfig | None = None) -> None:
        self.model = model
        self.frame = frame
        self.config = config or ForceEstimatorConfig()
        self.raw = np.zeros(6)
        self.filtered = np.zeros(6)
        self.wrench = np.zeros(6)  # filtered with deadband: what controllers use
        self._primed = False

    def reset(self) -> None:
        self.filtered[:] = 0.0
        self.wrench[:] = 0.0
        self._primed = False

    def update(self, q: np.ndarray, tau_ext: np.ndarray, dt_s: float,
               J: np.ndarray | None = None) -> np.ndarray:
        """Returns the wrench (Fx, Fy, Fz, Mx, My, Mz) in R; the array is reused between calls.

        `J` may be passed when the caller already has the probe Jacobian at q (saves a pass).
        """
        cfg = self.config
        if J is None:
            J = self.model.jacobian(q, self.frame)
        self.raw[:] = wrench_from_joint_torques(J, tau_ext, cfg.damping)
        if not self._primed:
            self.filtered[:] = self.raw
            self._primed = True
        else:
            alpha = 1.0 - math.exp(-2.0 * math.pi * cfg.cutoff_hz * dt_s)
            self.filtered += alpha * (self.raw - self.filtered)
        self.wrench[:] = self.filtered
        if np.linalg.norm(self.filtered[:3]) < cfg.force_deadband_n:
            self.wrench[:3] = 0.0
        if np.linalg.norm(self.filtered[3:]) < cfg.torque_deadband_nm:
            self.wrench[3:] = 0.0
        return self.wrench

    @property
    def force(self) -> np.ndarray:
        return self.wrench[:3]
