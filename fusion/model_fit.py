"""Optimising the kinematic model from a registration: the driver's motion and the attenuation a_l.

The driver's registered motion D_1 = T_1(reg) @ inv(T_1(0)) is a rigid motion; its rotation gives
u and Theta_max, and the pivot p_1 plus the translation d_1 v reproduce its translation exactly.
`pivot="centroid"` is the paper's choice (p = mesh centroid, so D_max is the centroid's travel);
`pivot="screw"` (default) puts p on D_1's screw axis, nearest the centroid, so that intermediate poses
follow the screw motion (an arc) instead of a straight chord, closer to what vertebrae on joints do.

The descendants' attenuation a_l follows the paper's exponentially smoothed rule

    a_l <- eta a_l + (1 - eta) [a_l + alpha w_l sigma(d_C, d_H95)]

where sigma says whether the model is too tight (its vertebra should move more: sigma > 0) or too
loose, from the sign of the Chamfer distance's slope in a_l, with a magnitude that falls to zero as the
model's d_C and d_H95 approach those of the ICP-registered vertebra. Each level's pivot is solved
in closed form for its a_l. Optionally each level keeps the residual between the model and its
registered pose (applied in proportion to s), so that the model reproduces the registration exactly.
"""

from __future__ import annotations

import numpy as np
from pydantic import BaseModel, ConfigDict, Field
from scipy.spatial import cKDTree

from spinemotion.geometry import axis_angle, inv, make_T, transform_points

from .icp import SurfaceTarget
from .kinematics import KinematicModel, screw_of
from .metrics import visible_samples


class FitParams(BaseModel):
    model_config = ConfigDict(extra="forbid")

    pivot: str = Field("screw", pattern="^(screw|centroid)$")
    residuals: bool = True
    eta: float = Field(0.5, ge=0, lt=1)  # smoothing constant
    alpha: float = Field(0.3, gt=0)  # learning rate
    level_weights: dict[str, float] = Field(default_factory=dict)  # w_l (default 1)
    iterations: int = Field(25, ge=0, le=500)
    epsilon: float = Field(0.02, gt=0)  # finite difference in a_l for the sign
    d_ref: float = Field(0.5e-3, gt=0)  # excess d_C + d_H95 / 2 that gives |sigma| ~ 0.76
    tol: float = Field(1e-3, gt=0)
    min_points: int = Field(30, ge=1)
    max_points: int = Field(300, ge=10)  # per level in the update loop (speed)


def pivot_for(R: np.ndarray, t: np.ndarray, centre: np.ndarray, min_angle: float = 1e-3) -> np.ndarray:
    """The point p nearest `centre` with (I - R) p = the part of t across the rotation axis."""
    axis, angle = screw_of(make_T(R, t))
    if abs(angle) < min_angle:
        return centre.copy()
    A = np.eye(3) - R
    t_perp = t - (t @ axis) * axis
    delta, *_ = np.linalg.lstsq(A, t_perp - A @ centre, rcond=1e-6)
    return centre + delta


class _LevelCost:
    """d_C and d_H95 of a level's points against the model posed at T (visible part cached)."""

    def __init__(
        self, target: SurfaceTarget, points: np.ndarray, T_reg: np.ndarray, view: np.ndarray
    ) -> None:
        self.target, self.points = target, points
        samples_C = transform_points(T_reg, target.samples)
        normals_C = target.normals @ T_reg[:3, :3].T
        visible = target.samples[visible_samples(samples_C, normals_C, view, points)]
        self.visible_L = visible[:: max(1, len(visible) // 1000)]  # every k-th: ~1000 suffice for a mean
        self.cloud_tree = cKDTree(points)

    def __call__(self, T: np.ndarray) -> tuple[float, float]:
        q = (self.points - T[:3, 3]) @ T[:3, :3]
        d_cloud, _ = self.target.tree.query(q)
        d_mesh = (
            self.cloud_tree.query(transform_points(T, self.visible_L))[0] if len(self.visible_L) else d_cloud
        )
        return (
            0.5 * (d_cloud.mean() + d_mesh.mean()),
            max(np.percentile(d_cloud, 95), np.percentile(d_mesh, 95)),
        )


def _predicted(
    kin: KinematicModel, level: str, a: float, D: np.ndarray, pivot: str
) -> tuple[np.ndarray, np.ndarray]:
    """(pose at S_max with attenuation a, pivot) of a level, the pivot solved for its registered motion."""
    centre = kin.T_C_L0[level][:3, 3]
    R = axis_angle(kin.u, a * kin.theta_max)
    p = pivot_for(R, D[:3, 3] - a * kin.d_max * kin.v, centre) if pivot == "screw" else centre.copy()
    H = make_T(t=a * kin.d_max * kin.v) @ make_T(R, p - R @ p)
    return H @ kin.T_C_L0[level], p


def fit_driver(
    kin0: KinematicModel, T_reg: np.ndarray, pivot: str
) -> tuple[np.ndarray, float, np.ndarray, np.ndarray, float]:
    """(u, Theta_max, pivot, v, D_max) reproducing the driver's registered motion exactly."""
    level = kin0.levels[0]
    centre = kin0.T_C_L0[level][:3, 3]
    D = T_reg @ inv(kin0.T_C_L0[level])
    u, theta = screw_of(D)
    if theta < 1e-6:
        u, theta = kin0.u, 0.0
    elif u @ kin0.u < 0:
        u, theta = -u, -theta
    R = D[:3, :3]
    p = pivot_for(R, D[:3, 3], centre) if pivot == "screw" else centre.copy()
    dv = D[:3, 3] - (np.eye(3) - R) @ p
    d = float(np.linalg.norm(dv))
    v = dv / d if d > 1e-9 else kin0.v
    return u, float(theta), p, v, d


def fit_kinematic_model(
    kin0: KinematicModel,
    poses: dict[str, np.ndarray],
    targets: dict[str, SurfaceTarget],
    by_level: dict[str, np.ndarray],
    view: np.ndarray,
    params: FitParams,
) -> tuple[KinematicModel, dict]:
    """The model from kin0's start poses to the registered `poses` at s = S_max; and a report."""
    levels = kin0.levels
    u, theta, p1, v, d = fit_driver(kin0, poses[levels[0]], params.pivot)
    kin = KinematicModel(
        direction=kin0.direction,
        levels=levels,
        T_C_L0=dict(kin0.T_C_L0),
        pivots={**kin0.pivots, levels[0]: p1},
        u=u,
        v=v,
        theta_max=theta,
        d_max=d,
        attenuation=dict(kin0.attenuation),
        s_max=kin0.s_max,
    )
    history: dict[str, list[float]] = {}
    for level in levels[1:-1]:
        D = poses[level] @ inv(kin.T_C_L0[level])
        a = kin.attenuation[level]
        if len(by_level.get(level, ())) >= params.min_points:
            a, history[level] = _update_attenuation(
                kin, level, a, D, targets[level], by_level[level], poses[level], view, params
            )
        kin.attenuation[level] = a
        kin.pivots[level] = _predicted(kin, level, a, D, params.pivot)[1]
    if params.residuals:
        for level in levels[:-1]:
            kin.residuals[level] = poses[level] @ inv(kin.H(level, kin.s_max) @ kin.T_C_L0[level])
    report = {
        "pivot": params.pivot,
        "attenuation": dict(kin.attenuation),
        "attenuation_iterations": {k: len(h) for k, h in history.items()},
    }
    return kin, report


def _update_attenuation(
    kin: KinematicModel,
    level: str,
    a: float,
    D: np.ndarray,
    target: SurfaceTarget,
    points: np.ndarray,
    T_reg: np.ndarray,
    view: np.ndarray,
    params: FitParams,
) -> tuple[float, list[float]]:
    """The paper's exponentially smoothed update of one level's a_l; returns a_l and its history."""
    if len(points) > params.max_points:
        points = points[np.random.default_rng(0).choice(len(points), params.max_points, replace=False)]
    cost = _LevelCost(target, points, T_reg, view)
    chamfer_reg, hd95_reg = cost(T_reg)
    weight = params.level_weights.get(level, 1.0)
    history = []
    alpha, last_sign = params.alpha, 0.0
    for _ in range(params.iterations):
        chamfer, hd95 = cost(_predicted(kin, level, a, D, params.pivot)[0])
        step = params.epsilon if a + params.epsilon <= 1.0 else -params.epsilon
        slope = (cost(_predicted(kin, level, a + step, D, params.pivot)[0])[0] - chamfer) / step
        excess = max(chamfer - chamfer_reg, 0.0) + 0.5 * max(hd95 - hd95_reg, 0.0)
        sigma = -np.sign(slope) * np.tanh(excess / params.d_ref)
        if sigma * last_sign < 0:  # overshot the optimum: halve the rate (else it oscillates)
            alpha *= 0.5
        last_sign = np.sign(sigma) if sigma != 0 else last_sign
        a_next = float(np.clip(params.eta * a + (1 - params.eta) * (a + alpha * weight * sigma), 0.0, 1.0))
        history.append(a_next)
        if abs(a_next - a) < params.tol:
            a = a_next
            break
        a = a_next
    return a, history
