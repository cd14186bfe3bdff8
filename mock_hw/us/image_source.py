"""Where the emulated ultrasound machine's B-mode images come from, behind one small interface.

`ImageSource.render(probe, phantom)` returns one 8-bit B-mode image (rows along depth) for the probe's
true pose and the phantom's state. `BModeSource` is the physics: `mock_hw.bmode.BModeSimulator`
imaging the phantom from the probe pose through the true probe calibration T_F_U. `PlaneSource`
stands in where the physics is not wanted (device tests, benches): speckle over a flat bone echo
with its acoustic shadow, dark without contact, so frames still depend on the probe pose.
"""

from __future__ import annotations

import logging
from typing import Protocol

import numpy as np

from spinemotion.geometry import inv, transform_points
from spinemotion.mock_hw.device_world import PhantomTruth, ProbeTruth, RigTruth, image_frame_in_flange

log = logging.getLogger(__name__)


class ImageSource(Protocol):
    width: int
    height: int
    spacing: tuple[float, float]       # m per pixel along columns, along depth

    def render(self, probe: ProbeTruth | None, phantom: PhantomTruth | None) -> np.ndarray: ...


class PlaneSource:
    """Speckle with depth attenuation over a bone plane `bone_depth_m` under the gelatin surface
    (z_R = `surface_z_R`); the echo sits where each scan line meets the plane, shadow below it."""

    def __init__(self, truth: RigTruth, width: int = 320, height: int = 240,
                 spacing: tuple[float, float] = (0.15e-3, 0.25e-3), surface_z_R: float = 0.15,
                 bone_depth_m: float = 0.02, seed: int = 0) -> None:
        self.truth = truth
        self.width, self.height, self.spacing = width, height, spacing
        self.bone_z_R = surface_z_R - bone_depth_m
        self._rng = np.random.default_rng(seed)
        rows = np.arange(height, dtype=float)[:, None]
        self._attenuation = np.exp(-rows * spacing[1] / 0.05)     # 1/e at 5 cm

    def render(self, probe: ProbeTruth | None, phantom: PhantomTruth | None) -> np.ndarray:
        if probe is None or not probe.in_contact:
            # no acoustic contact: electronic noise only
            return self._rng.integers(0, 6, (self.height, self.width), dtype=np.uint8)
        speckle = self._rng.rayleigh(38.0, (self.height, self.width)) * self._attenuation
        bone_row = self._bone_rows(probe.T_R_F @ self.truth.T_F_U)
        rows = np.arange(self.height)[:, None]
        echo = np.exp(-0.5 * ((rows - bone_row[None, :]) / 2.0) ** 2) * 230.0
        shadow = np.where(rows > bone_row[None, :] + 3, 0.15, 1.0)
        return np.clip(speckle * shadow + echo, 0, 255).astype(np.uint8)

    def _bone_rows(self, T_R_U: np.ndarray) -> np.ndarray:
        """Row where each column's scan line (along y_U) crosses z_R = bone_z_R; -100 if never."""
        cols = np.arange(self.width) * self.spacing[0]
        start = transform_points(T_R_U, np.stack([cols, np.zeros_like(cols), np.zeros_like(cols)], axis=1))
        down = T_R_U[:3, 1]  # y_U in R
        if abs(down[2]) < 1e-6:
            return np.full(self.width, -100.0)
        depth = (self.bone_z_R - start[:, 2]) / down[2]
        depth = np.where(depth > 0, depth, -1.0)
        return depth / self.spacing[1]


class BModeSource:
    """The physics issue's B-mode simulator imaging the phantom from the true probe pose.

    The phantom is rebuilt from (anatomy, seed) of `sim/phantom`, as every process does; its poses
    follow the published direction and fraction."""

    def __init__(self, truth: RigTruth, anatomy: str = "procedural", seed: int = 0,
                 spacing: tuple[float, float] = (0.15e-3, 0.25e-3),
                 size: tuple[int, int] = (256, 256)) -> None:
        from spinemotion.mock_hw.bmode import BModeSimulator, ProbeParams
        from spinemotion.mock_hw.phantom import Phantom, make_anatomy

        # the machine's imaging settings: the configured spacing is then the true one
        width, height = size
        probe = ProbeParams(columns=width, rows=height, width_m=spacing[0] * width,
                            depth_m=spacing[1] * height)

        self.truth = truth
        self._key = (anatomy, seed)
        self.phantom = Phantom(make_anatomy(anatomy, seed), seed=seed)
        self.truth.T_R_P = self.phantom.T_R_P
        self.simulator = BModeSimulator(self.phantom, probe, seed=seed)
        self.height, self.width = self.simulator.probe.rows, self.simulator.probe.columns
        self.spacing = self.simulator.probe.spacing_m
        self.truth.T_F_U = image_frame_in_flange(self.simulator.probe.width_m)

    def render(self, probe: ProbeTruth | None, phantom: PhantomTruth | None) -> np.ndarray:
        if probe is None:
            return np.zeros((self.height, self.width), dtype=np.uint8)
        if phantom is not None and (phantom.anatomy, phantom.seed) != self._key:
            log.warning("sim/phantom names %s seed %d, emulator built %s seed %d",
                        phantom.anatomy, phantom.seed, *self._key)
        poses = (self.phantom.pose_at(phantom.direction, phantom.fraction)
                 if phantom is not None and phantom.direction != "neutral" else self.phantom.neutral())
        T_P_U = inv(self.phantom.T_R_P) @ probe.T_R_F @ self.truth.T_F_U
        return self.simulator.render_image(T_P_U, poses)
