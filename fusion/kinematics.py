"""The paper's hierarchical kinematic spine model, one per bending direction.

A bend parameter s in [-S_max, S_max] drives the top vertebra (the driver, L1 on a lumbar spine):

    theta_1 = s / S_max * Theta_max,   d_1 = s / S_max * D_max
    H_1(s)  = [I, d_1 v; 0, 1] @ [R(u, theta_1), (I - R(u, theta_1)) p_1; 0, 1]

and each descendant at depth l inherits attenuated motion, theta_l = a_l theta_1, d_l = a_l d_1, about
its own pivot p_l (the mesh centroid in the paper), so that T_l(s) = H_l(s) @ T_l(0). The bottom vertebra
has a = 0 (fixed). Everything is in the CBCT frame C, metres and radians.

Beyond the paper, a level may carry a residual transform, fitted after registration so that the model
reproduces the registered extreme pose exactly; it is applied as a fraction s / S_max of its screw
motion about the pivot (`residual_at`). With no residuals the model is exactly the paper's.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from spinemotion.config import BEND_DIRECTIONS
from spinemotion.errors import ConfigError
from spinemotion.geometry import exp_se3, log_se3, make_T, rotation_about

from .spine_model import SpineModel


def translation(t: np.ndarray) -> np.ndarray:
    return make_T(t=t)


@dataclass
class KinematicModel:
    """Parameters of one direction's model; `poses(s)` gives T_C_L(s) of every level."""

    direction: str
    levels: tuple[str, ...]
    T_C_L0: dict[str, np.ndarray]
    pivots: dict[str, np.ndarray]  # p_l in C
    u: np.ndarray  # rotation axis (unit, C)
    v: np.ndarray  # translation axis (unit, C)
    theta_max: float  # rad, rotation of the driver at s = S_max
    d_max: float  # m, translation of the driver at s = S_max
    attenuation: dict[str, float]  # a_l: 1 for the driver, 0 for the fixed bottom level
    s_max: float = 1.0
    residuals: dict[str, np.ndarray] = field(default_factory=dict)  # level -> 4x4 at s = S_max
    # each residual's twist about its pivot, computed once: live tracking evaluates poses per frame
    _twists: dict[str, tuple[np.ndarray, np.ndarray]] = field(
        default_factory=dict, init=False, repr=False, compare=False
    )

    def __post_init__(self) -> None:
        self.u = _unit(self.u, "u")
        self.v = _unit(self.v, "v")
        if self.s_max <= 0:
            raise ConfigError(f"S_max must be positive, got {self.s_max}")
        for level in self.levels:
            a = self.attenuation.get(level)
            if a is None or not 0.0 <= a <= 1.0:
                raise ConfigError(f"attenuation of {level} must be in [0, 1], got {a}")

    def H(self, level: str, s: float) -> np.ndarray:
        """H_l(s): translation along v after rotation about u through the level's pivot."""
        a = self.attenuation[level]
        fraction = s / self.s_max
        theta, d = a * fraction * self.theta_max, a * fraction * self.d_max
        return translation(d * self.v) @ rotation_about(self.u, theta, self.pivots[level])

    def residual_at(self, level: str, s: float) -> np.ndarray:
        """The fitted residual's share at s: its screw motion about the pivot, scaled by s / S_max."""
        E = self.residuals.get(level)
        if E is None:
            return np.eye(4)
        P = translation(self.pivots[level])
        cached = self._twists.get(level)
        if cached is not None and cached[0] is E:  # (a fit may replace a level's residual later)
            xi = cached[1]
        else:
            xi = log_se3(np.linalg.inv(P) @ E @ P)
            self._twists[level] = (E, xi)
        return P @ exp_se3(xi * (s / self.s_max)) @ np.linalg.inv(P)

    def pose(self, level: str, s: float) -> np.ndarray:
        """T_C_L(s) = residual(s) @ H_l(s) @ T_C_L(0)."""
        return self.residual_at(level, s) @ self.H(level, s) @ self.T_C_L0[level]

    def poses(self, s: float) -> dict[str, np.ndarray]:
        return {level: self.pose(level, s) for level in self.levels}

    def with_attenuation(self, attenuation: dict[str, float]) -> KinematicModel:
        return replace(self, attenuation=dict(attenuation))

    def as_dict(self) -> dict:
        """The parameters, for results files (degrees and millimetres for people, SI alongside)."""
        return {
            "direction": self.direction,
            "levels": list(self.levels),
            "s_max": self.s_max,
            "u": self.u.tolist(),
            "v": self.v.tolist(),
            "theta_max_rad": self.theta_max,
            "theta_max_deg": float(np.degrees(self.theta_max)),
            "d_max_m": self.d_max,
            "d_max_mm": self.d_max * 1e3,
            "attenuation": dict(self.attenuation),
            "pivots_m": {k: p.tolist() for k, p in self.pivots.items()},
            "residuals": {k: E.tolist() for k, E in self.residuals.items()},
        }


def _unit(vector: np.ndarray, name: str) -> np.ndarray:
    vector = np.asarray(vector, dtype=float)
    norm = np.linalg.norm(vector)
    if vector.shape != (3,) or not np.isfinite(norm) or norm < 1e-9:
        raise ConfigError(f"kinematic axis {name} must be a non-zero 3-vector, got {vector}")
    return vector / norm


def direction_axes(model: SpineModel, direction: str) -> tuple[np.ndarray, np.ndarray]:
    """Nominal (u, v) of a bending direction in C: rotation axis and the driver's translation axis.

    Lateral bending rotates about the anterior axis and moves the driver sideways; flexion rotates
    about the left axis and moves it anteriorly. Signs follow the right-hand rule, so that s > 0
    bends towards the named side (left = superior x anterior).
    """
    ant, left = model.axes.anterior, model.axes.left
    if direction == "left_lateral":
        return -ant, left
    if direction == "right_lateral":
        return ant, -left
    if direction == "flexion":
        return left, ant
    raise ConfigError(f"unknown bend direction {direction!r}; expected one of {list(BEND_DIRECTIONS)}")


def linear_attenuation(levels: tuple[str, ...]) -> dict[str, float]:
    """a_l falling linearly from 1 at the driver to 0 at the fixed bottom level."""
    n = len(levels)
    return {level: (n - 1 - i) / (n - 1) for i, level in enumerate(levels)}


def initial_model(model: SpineModel, direction: str, max_bend: float) -> KinematicModel:
    """The model before registration: nominal axes, Theta_max = the expected total bend, linear a_l.

    A bend turns each joint below a vertebra a little, so each level starts with its pivot at the
    middle of the joints below it (the mean of the midpoints between neighbouring centroids) and no
    extra translation (D_max = 0): the rotation alone carries the vertebra along its arc. Registration
    then fits the paper's parameters from the registered poses (`fusion.model_fit`).
    """
    u, v = direction_axes(model, direction)
    levels = model.levels
    centroids = np.stack([model.centroid_C(level) for level in levels])
    joints = 0.5 * (centroids[:-1] + centroids[1:])  # joint i lies below level i
    pivots = {
        level: (joints[i:].mean(axis=0) if i < len(joints) else centroids[i]).copy()
        for i, level in enumerate(levels)
    }
    return KinematicModel(
        direction=direction,
        levels=levels,
        T_C_L0=dict(model.T_C_L0),
        pivots=pivots,
        u=u,
        v=v,
        theta_max=float(max_bend),
        d_max=0.0,
        attenuation=linear_attenuation(levels),
    )


def screw_of(D: np.ndarray) -> tuple[np.ndarray, float]:
    """(unit axis, angle) of a rigid motion's rotation; axis arbitrary for a pure translation."""
    w = log_se3(D)[3:]
    angle = float(np.linalg.norm(w))
    return (w / angle if angle > 1e-9 else np.array([0.0, 0.0, 1.0])), angle
