"""Damped-least-squares inverse kinematics with joint limits.

Pinocchio gives kinematics but no IK solver; this is the textbook DLS iteration (Wampler/Nakamura)
on the SE(3) log error in the tool's local frame, with a step clamp, joint limits enforced by
projection, and a small null-space pull towards the seed so the redundant elbow stays where it was.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin

from spinemotion.control.kinematics.model import PROBE, LbrModel


@dataclass
class IkConfig:
    max_iterations: int = 200
    damping: float = 1e-2          # lambda of DLS (m, rad scale)
    max_step_rad: float = 0.2      # per-iteration joint step clamp
    tol_position_m: float = 1e-5
    tol_rotation_rad: float = 1e-4
    limit_margin_rad: float = 0.02  # stay this far inside the joint limits
    nullspace_gain: float = 0.05   # pull towards the seed in the Jacobian's null space


@dataclass
class IkResult:
    q: np.ndarray
    success: bool
    position_error_m: float
    rotation_error_rad: float
    iterations: int
    reason: str = ""


def solve_ik(
    model: LbrModel,
    T_R_target: np.ndarray,
    q_seed: np.ndarray,
    frame: str = PROBE,
    config: IkConfig | None = None,
) -> IkResult:
    """Joint positions putting `frame` at T_R_target, starting from (and staying near) q_seed."""
    cfg = config or IkConfig()
    fid = model.frame_id(frame)
    target = pin.SE3(T_R_target[:3, :3], T_R_target[:3, 3])
    lo, hi = model.q_min + cfg.limit_margin_rad, model.q_max - cfg.limit_margin_rad
    q = np.clip(np.asarray(q_seed, dtype=float), lo, hi)
    q_rest = q.copy()
    eye6 = np.eye(6)
    err = np.zeros(6)
    for it in range(1, cfg.max_iterations + 1):
        pin.forwardKinematics(model.model, model.data, q)
        current = pin.updateFramePlacement(model.model, model.data, fid)
        err = pin.log6(current.actInv(target)).vector  # (v, w) in the tool's local frame
        if np.linalg.norm(err[:3]) < cfg.tol_position_m and np.linalg.norm(err[3:]) < cfg.tol_rotation_rad:
            return IkResult(q, True, float(np.linalg.norm(err[:3])), float(np.linalg.norm(err[3:])), it)
        J = pin.computeFrameJacobian(model.model, model.data, q, fid, pin.LOCAL)
        JJt = J @ J.T + cfg.damping**2 * eye6
        J_pinv = J.T @ np.linalg.solve(JJt, eye6)
        # The damped inverse leaks a little of the null-space pull into the task; fading the pull
        # with the error keeps it from stalling the last micrometres.
        pull = cfg.nullspace_gain * min(1.0, float(np.linalg.norm(err)) / 0.01)
        dq = J_pinv @ err + pull * (np.eye(model.n_joints) - J_pinv @ J) @ (q_rest - q)
        scale = np.max(np.abs(dq)) / cfg.max_step_rad
        if scale > 1.0:
            dq /= scale
        q = np.clip(q + dq, lo, hi)
    pos, rot = float(np.linalg.norm(err[:3])), float(np.linalg.norm(err[3:]))
    return IkResult(q, False, pos, rot, cfg.max_iterations,
                    f"no IK solution within limits: residual {pos * 1e3:.2f} mm, {np.degrees(rot):.2f} deg")
