"""Probe–gelatin contact for the robot emulator: a surface and a spring–damper on it.

The surface answers one question, how deep a point of the robot base frame R is below it and along
which outward normal. A plane stands in until the physics issue's phantom is available; then the
phantom's gelatin surface is used through the same interface (`PhantomSurface`).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np


class Contact(Protocol):
    def force(self, p_R: np.ndarray, v_R: np.ndarray) -> tuple[np.ndarray, bool]:
        """(force on the probe in R, in contact) at probe position p_R moving at v_R."""
        ...


class Surface(Protocol):
    def depth(self, p_R: np.ndarray) -> tuple[float, np.ndarray]:
        """(penetration depth in m, positive below the surface; outward unit normal in R)."""
        ...


@dataclass
class PlaneSurface:
    """A flat gelatin top: `point_R` on the surface, `normal_R` pointing out of the gelatin."""

    point_R: np.ndarray
    normal_R: np.ndarray

    def __post_init__(self) -> None:
        self.point_R = np.asarray(self.point_R, dtype=float)
        n = np.asarray(self.normal_R, dtype=float)
        self.normal_R = n / np.linalg.norm(n)

    def depth(self, p_R: np.ndarray) -> tuple[float, np.ndarray]:
        return float(self.normal_R @ (self.point_R - p_R)), self.normal_R


class PhantomSurface:
    """The phantom's gelatin top surface, placed in R by T_R_P (uses `Phantom.surface_height`)."""

    def __init__(self, phantom: object, T_R_P: np.ndarray, step_m: float = 1e-3) -> None:
        self.phantom = phantom
        self.T_R_P = np.asarray(T_R_P, dtype=float)
        self.T_P_R = np.linalg.inv(self.T_R_P)
        self.step_m = step_m

    def _height(self, x: float, y: float) -> float:
        return float(self.phantom.surface_height(x, y))  # type: ignore[attr-defined]

    def depth(self, p_R: np.ndarray) -> tuple[float, np.ndarray]:
        p_P = self.T_P_R[:3, :3] @ p_R + self.T_P_R[:3, 3]
        h = self._height(p_P[0], p_P[1])
        s = self.step_m  # normal from central differences of the height field
        dhdx = (self._height(p_P[0] + s, p_P[1]) - self._height(p_P[0] - s, p_P[1])) / (2 * s)
        dhdy = (self._height(p_P[0], p_P[1] + s) - self._height(p_P[0], p_P[1] - s)) / (2 * s)
        n_P = np.array([-dhdx, -dhdy, 1.0])
        n_P /= np.linalg.norm(n_P)
        return float((h - p_P[2]) * n_P[2]), self.T_R_P[:3, :3] @ n_P


@dataclass
class GelatinContact:
    """Spring–damper normal force with optional viscous-Coulomb friction, on a Surface.

    Stiffness and damping can be changed while running (a stiffness step is a test case of the
    force controller). The force is what the gelatin applies to the probe, in R.
    """

    surface: Surface
    stiffness_n_per_m: float = 2000.0
    damping_n_s_per_m: float = 30.0
    friction: float = 0.0           # tangential force per newton of normal force
    friction_speed_m_s: float = 1e-3  # speed at which friction saturates (smooth Coulomb)

    def force(self, p_R: np.ndarray, v_R: np.ndarray) -> tuple[np.ndarray, bool]:
        depth, n = self.surface.depth(p_R)
        if depth <= 0.0:
            return np.zeros(3), False
        v_n = float(n @ v_R)
        f_n = max(0.0, self.stiffness_n_per_m * depth - self.damping_n_s_per_m * v_n)
        force = f_n * n
        if self.friction > 0.0 and f_n > 0.0:
            v_t = v_R - v_n * n
            speed = float(np.linalg.norm(v_t))
            if speed > 1e-9:
                force -= self.friction * f_n * np.tanh(speed / self.friction_speed_m_s) * v_t / speed
        return force, True


@dataclass
class AppliedForce:
    """A known constant force on the probe (a calibration weight, a hand): the force-estimate check."""

    force_R: np.ndarray

    def force(self, p_R: np.ndarray, v_R: np.ndarray) -> tuple[np.ndarray, bool]:
        return np.asarray(self.force_R, dtype=float).copy(), True
