"""Probe–gelatin contact for the robot emulator: a surface and a spring–damper on it.

The surface answers one question, how deep a point of the robot base frame R is below it and along
which outward normal. A plane stands in until the physics issue's phantom is available; then the
phantom's gelatin surface is used through the same interface (`PhantomSurface`).
"""

from __future__ import annotations

import math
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
    """The phantom's gelatin top (`Phantom.surface_height`, z_R over x_R, y_R; NaN off the block).

    The height field is sampled once on a grid and interpolated bilinearly: the phantom's own query
    takes about 0.1 ms, too slow for a 1 kHz contact model, and the gelatin top does not move when the
    spine bends. Off the block (NaN) there is no contact.
    """

    def __init__(self, phantom: object, step_m: float = 1e-3, margin_m: float = 0.02) -> None:
        corners_R = self._block_corners_R(phantom)
        self.x0, self.y0 = corners_R[:, 0].min() - margin_m, corners_R[:, 1].min() - margin_m
        nx = int(np.ceil((corners_R[:, 0].max() + margin_m - self.x0) / step_m)) + 1
        ny = int(np.ceil((corners_R[:, 1].max() + margin_m - self.y0) / step_m)) + 1
        self.step = step_m
        xs, ys = self.x0 + step_m * np.arange(nx), self.y0 + step_m * np.arange(ny)
        X, Y = np.meshgrid(xs, ys, indexing="ij")
        self.heights = np.asarray(phantom.surface_height(X, Y), dtype=float)  # type: ignore[attr-defined]

    @staticmethod
    def _block_corners_R(phantom: object) -> np.ndarray:
        lo, hi = phantom.block_min_P, phantom.block_max_P  # type: ignore[attr-defined]
        corners_P = np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])
                              for z in (lo[2], hi[2])])
        T = phantom.T_R_P  # type: ignore[attr-defined]
        return corners_P @ T[:3, :3].T + T[:3, 3]

    def _height_and_slope(self, x: float, y: float) -> tuple[float, float, float]:
        u, v = (x - self.x0) / self.step, (y - self.y0) / self.step
        i, j = math.floor(u), math.floor(v)
        if not (0 <= i < self.heights.shape[0] - 1 and 0 <= j < self.heights.shape[1] - 1):
            return float("nan"), 0.0, 0.0
        a, b = u - i, v - j
        h00, h10 = self.heights[i, j], self.heights[i + 1, j]
        h01, h11 = self.heights[i, j + 1], self.heights[i + 1, j + 1]
        h = (1 - a) * (1 - b) * h00 + a * (1 - b) * h10 + (1 - a) * b * h01 + a * b * h11
        dhdx = ((1 - b) * (h10 - h00) + b * (h11 - h01)) / self.step
        dhdy = ((1 - a) * (h01 - h00) + a * (h11 - h10)) / self.step
        return float(h), float(dhdx), float(dhdy)

    def depth(self, p_R: np.ndarray) -> tuple[float, np.ndarray]:
        h, dhdx, dhdy = self._height_and_slope(float(p_R[0]), float(p_R[1]))
        if not math.isfinite(h):
            return -1.0, np.array([0.0, 0.0, 1.0])
        # the unit normal on floats: np.linalg.norm of a 3-vector cost more than the rest of the query
        norm = math.sqrt(dhdx * dhdx + dhdy * dhdy + 1.0)
        n = np.array([-dhdx / norm, -dhdy / norm, 1.0 / norm])
        return float((h - p_R[2]) * n[2]), n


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
