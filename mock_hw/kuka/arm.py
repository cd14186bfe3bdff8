"""The emulated arm: a joint-impedance model of the LBR following its commanded joint positions.

Closed-loop behaviour of the KUKA controller, not its internals: each joint is a mass (effective
inertia) pulled to the command by a spring and damper whose stiffness depends on the control mode
(POSITION: stiff; JOINT_IMP: the configured joint stiffness; CART_IMP: J^T K_x J plus a weak
null-space spring), with velocity and position limits. Gravity is taken as compensated. The probe
contact force enters as external joint torques tau_ext = J^T F, which the controller reports
(with sensor noise) as `externalTorque`, as the real one reports its model-based estimate.
Semi-implicit Euler in sub-steps keeps the stiff springs stable.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from spinemotion.control.kinematics import PROBE, LbrModel
from spinemotion.drivers.kuka.protocol import ControlMode
from spinemotion.mock_hw.kuka.contact import Contact


def _default_inertia() -> np.ndarray:
    # Rough effective link inertias about each axis (kg m^2), large at the base, small at the wrist.
    return np.array([1.2, 1.2, 0.5, 0.5, 0.12, 0.08, 0.04])


@dataclass
class ArmParams:
    inertia: np.ndarray = field(default_factory=_default_inertia)
    position_stiffness: float = 1.0e4        # Nm/rad: POSITION mode (stiff servo)
    position_damping_ratio: float = 1.0
    joint_stiffness: np.ndarray = field(default_factory=lambda: np.full(7, 1000.0))  # JOINT_IMP
    joint_damping_ratio: np.ndarray = field(default_factory=lambda: np.full(7, 0.7))
    cart_stiffness: np.ndarray = field(default_factory=lambda: np.array([2000.0] * 3 + [200.0] * 3))
    cart_damping_ratio: float = 0.7
    nullspace_stiffness: float = 20.0        # Nm/rad in CART_IMP
    substeps: int = 2                        # per controller tick (stable down to 1 at 1 ms)
    torque_noise_nm: float = 0.03            # std of the reported external torque per joint
    torque_bias_nm: np.ndarray = field(default_factory=lambda: np.zeros(7))
    position_noise_rad: float = 0.0          # std of the measured joint position


class ImpedanceArm:
    """State of the emulated arm; `step()` advances it by one controller cycle."""

    def __init__(
        self,
        model: LbrModel,
        q0: np.ndarray,
        params: ArmParams | None = None,
        contact: Contact | None = None,
        seed: int = 0,
    ) -> None:
        self.model = model
        self.params = params or ArmParams()
        self.contact = contact
        self.rng = np.random.default_rng(seed)
        n = model.n_joints
        self.q = np.array(q0, dtype=float)
        self.qd = np.zeros(n)
        self.q_cmd = self.q.copy()
        self.tau_add = np.zeros(n)            # client torque (TORQUE mode) or J^T wrench (WRENCH mode)
        self.tau_ext = np.zeros(n)            # true external torque
        self.force_R = np.zeros(3)            # true contact force on the probe
        self.in_contact = False
        self.control_mode = ControlMode.POSITION
        self.limit_hits = 0
        self._K = np.full(n, self.params.position_stiffness)
        self._D = np.zeros(n)
        self._kin_q: np.ndarray | None = None   # q of the cached probe kinematics (identity)
        self._kin: tuple[np.ndarray, np.ndarray] = (np.eye(4), np.zeros((6, n)))
        self._update_gains()

    def set_control_mode(self, mode: int) -> None:
        self.control_mode = ControlMode(mode)
        self._update_gains()

    def _update_gains(self, J: np.ndarray | None = None) -> None:
        p, M = self.params, self.params.inertia
        if self.control_mode == ControlMode.JOINT_IMP:
            self._K = np.asarray(p.joint_stiffness, dtype=float).copy()
            zeta = np.asarray(p.joint_damping_ratio, dtype=float)
        elif self.control_mode == ControlMode.CART_IMP:
            if J is None:
                J = self.model.jacobian(self.q, PROBE)
            K_q = J.T @ np.diag(p.cart_stiffness) @ J  # diagonal of J^T K_x J: joint-space view
            self._K = np.diag(K_q).copy() + p.nullspace_stiffness
            zeta = np.full_like(self._K, p.cart_damping_ratio)
        else:
            self._K = np.full(self.q.shape, p.position_stiffness)
            zeta = np.full_like(self._K, p.position_damping_ratio)
        self._D = 2.0 * zeta * np.sqrt(self._K * M)

    def _contact_torque(self, p_R: np.ndarray, v_R: np.ndarray, Jv: np.ndarray) -> np.ndarray:
        force, touching = self.contact.force(p_R, v_R)  # type: ignore[union-attr]
        self.force_R[:] = force
        self.in_contact = touching
        self.tau_ext[:] = Jv.T @ force
        return self.tau_ext

    def _probe_kinematics(self) -> tuple[np.ndarray, np.ndarray]:
        """(T_R_probe, J) at the present q, kept until q changes.

        A step ends with the probe's kinematics at its new q and the next step starts from that q;
        `q` is only ever replaced by a new array (never written in place), so identity tells.
        """
        if self._kin_q is not self.q:
            self._kin = self.model.fk_and_jacobian(self.q, PROBE)
            self._kin_q = self.q
        return self._kin

    def step(self, q_cmd: np.ndarray, dt: float) -> None:
        """Advances by dt, with the command ramped linearly from the previous one.

        The probe's kinematics are evaluated once per step and linearised inside it (p = p0 + Jv dq),
        which is exact to second order over a millisecond and keeps the emulator cheap. At 1 kHz this
        is a tenth of a core in numpy calls on 7-vectors, so the loop avoids the slow wrappers
        (np.clip, ndarray.any on two arrays) and reuses the kinematics of the previous step's end.
        """
        p = self.params
        cart = self.control_mode == ControlMode.CART_IMP
        contact = self.contact is not None
        if contact or cart:
            T, J = self._probe_kinematics()
        if cart:
            self._update_gains(J)
        n_sub = p.substeps
        h = dt / n_sub
        q_prev = self.q_cmd
        dq_cmd = q_cmd - q_prev
        M, K, D, tau_add = p.inertia, self._K, self._D, self.tau_add
        v_max, lo, hi = self.model.v_max, self.model.q_min, self.model.q_max
        v_min = -v_max
        if contact:
            p0, Jv, q0 = T[:3, 3], J[:3], self.q
        else:
            self.tau_ext[:] = 0.0
        q, qd = self.q, self.qd
        for i in range(1, n_sub + 1):
            target = q_prev + dq_cmd * (i / n_sub)
            if contact:
                self._contact_torque(p0 + Jv @ (q - q0), Jv @ qd, Jv)
            qdd = (K * (target - q) - D * qd + self.tau_ext + tau_add) / M
            qd = qd + qdd * h
            np.minimum(np.maximum(qd, v_min, out=qd), v_max, out=qd)
            q = q + qd * h
            stopped = q < lo
            stopped |= q > hi
            if stopped.any():
                self.limit_hits += 1
                np.minimum(np.maximum(q, lo, out=q), hi, out=q)
                qd[stopped] = 0.0
        self.q, self.qd = q, qd
        self.q_cmd = np.array(q_cmd, dtype=float)
        if contact:
            T, J = self._probe_kinematics()
            self._contact_torque(T[:3, 3], J[:3] @ qd, J[:3])

    def measured_position(self) -> np.ndarray:
        if self.params.position_noise_rad > 0:
            return self.q + self.rng.normal(0.0, self.params.position_noise_rad, self.q.shape)
        return self.q.copy()

    def reported_external_torque(self) -> np.ndarray:
        """The controller's estimate: true torque plus sensor noise and bias."""
        sigma = self.params.torque_noise_nm
        noise = self.rng.normal(0.0, sigma, self.q.shape) if sigma > 0 else 0.0
        return self.tau_ext + noise + self.params.torque_bias_nm

    def reported_torque(self, tau_external: np.ndarray) -> np.ndarray:
        """Measured joint torque: gravity load plus the external torque (KUKA: ext = measured - model)."""
        return self.model.gravity(self.q) + tau_external

    def hold_here(self) -> None:
        """Stops where the arm is (a safety stop or a hold without a target)."""
        self.q_cmd = self.q.copy()
        self.qd = np.zeros_like(self.qd)
