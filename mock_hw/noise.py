"""Error models of the evaluation: the noise levels of DESIGN.md's table, drawn per trial.

A `NoiseLevel` says how large each error is; `draw(level, rng)` turns it into one trial's concrete
perturbations, each "in a random direction" (uniform on the sphere) with exactly the table's size.
Convention: a believed transform is the true one times the error, `T_believed = T_true @ E`.
The per-axis sigma of an isotropic 3D noise of RMS r is r / sqrt(3) (trackers quote 3D RMS).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from spinemotion.errors import ConfigError
from spinemotion.geometry import from_rotvec


class NoiseLevel(BaseModel):
    """Sizes of the injected errors (metres, radians, seconds, fractions)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    name: str = "custom"
    probe_calibration_m: float = Field(0.0, ge=0)  # T_F_U error, translation
    probe_calibration_rad: float = Field(0.0, ge=0)  # T_F_U error, rotation
    hand_eye_m: float = Field(0.0, ge=0)  # T_O_R error
    hand_eye_rad: float = Field(0.0, ge=0)
    tracker_noise_rms_m: float = Field(0.0, ge=0)  # 3D RMS per sample
    robot_noise_rms_m: float = Field(0.0, ge=0)
    frame_latency_s: float = Field(0.0, ge=0)  # residual, of either sign
    spurious_echo_frame_fraction: float = Field(0.0, ge=0, le=1)  # B-mode frames with false bright echoes
    outlier_point_fraction: float = Field(0.0, ge=0, le=1)  # compounded bone points that are wrong
    outlier_spread_m: float = Field(0.01, ge=0)  # how far outlier points fall from the bone
    coarse_offset_m: float = Field(0.0, ge=0)  # initial offset for the coarse alignment
    coarse_offset_rad: float = Field(0.0, ge=0)


_MM, _DEG = 1e-3, math.pi / 180.0

# DESIGN.md, "How accuracy is judged": the noise table. The table lists artefacts for `harsh` as
# outlier points only; its frames keep the realistic rate of spurious echoes so harsh is never cleaner.
NOISE_LEVELS: dict[str, NoiseLevel] = {
    "none": NoiseLevel(name="none", coarse_offset_m=2 * _MM, coarse_offset_rad=2 * _DEG),
    "realistic": NoiseLevel(
        name="realistic",
        probe_calibration_m=1.0 * _MM,
        probe_calibration_rad=1.0 * _DEG,
        hand_eye_m=0.5 * _MM,
        hand_eye_rad=0.3 * _DEG,
        tracker_noise_rms_m=0.15 * _MM,
        robot_noise_rms_m=0.15 * _MM,
        frame_latency_s=5e-3,
        spurious_echo_frame_fraction=0.03,
        coarse_offset_m=5 * _MM,
        coarse_offset_rad=5 * _DEG,
    ),
    "harsh": NoiseLevel(
        name="harsh",
        probe_calibration_m=2.0 * _MM,
        probe_calibration_rad=2.0 * _DEG,
        hand_eye_m=1.0 * _MM,
        hand_eye_rad=0.6 * _DEG,
        tracker_noise_rms_m=0.3 * _MM,
        robot_noise_rms_m=0.3 * _MM,
        frame_latency_s=20e-3,
        spurious_echo_frame_fraction=0.03,
        outlier_point_fraction=0.10,
        coarse_offset_m=10 * _MM,
        coarse_offset_rad=10 * _DEG,
    ),
}


def noise_level(name_or_level: str | NoiseLevel) -> NoiseLevel:
    """A preset by name (`none`, `realistic`, `harsh`), or the level itself."""
    if isinstance(name_or_level, NoiseLevel):
        return name_or_level
    try:
        return NOISE_LEVELS[name_or_level]
    except KeyError:
        raise ConfigError(
            f"unknown noise level {name_or_level!r}; expected one of {list(NOISE_LEVELS)}"
        ) from None


@dataclass(frozen=True)
class Perturbation:
    """One trial's errors. Apply as `T_believed = T_true @ E` for the transforms."""

    level: NoiseLevel
    T_F_U_error: np.ndarray
    T_O_R_error: np.ndarray
    T_coarse_offset: np.ndarray
    tracker_sigma_m: float  # per axis
    robot_sigma_m: float  # per axis
    latency_s: float  # signed: frames are stamped this much later than acquired
    spurious_echo_frame_fraction: float
    outlier_point_fraction: float
    outlier_spread_m: float


def random_unit(rng: np.random.Generator) -> np.ndarray:
    v = rng.standard_normal(3)
    return v / np.linalg.norm(v)


def random_transform(translation_m: float, rotation_rad: float, rng: np.random.Generator) -> np.ndarray:
    """A rigid error of exactly the given sizes, translation and rotation axis in random directions."""
    return from_rotvec(random_unit(rng) * rotation_rad, random_unit(rng) * translation_m)


def draw(level: str | NoiseLevel, rng: np.random.Generator) -> Perturbation:
    """This trial's concrete errors for a noise level."""
    lv = noise_level(level)
    return Perturbation(
        level=lv,
        T_F_U_error=random_transform(lv.probe_calibration_m, lv.probe_calibration_rad, rng),
        T_O_R_error=random_transform(lv.hand_eye_m, lv.hand_eye_rad, rng),
        T_coarse_offset=random_transform(lv.coarse_offset_m, lv.coarse_offset_rad, rng),
        tracker_sigma_m=lv.tracker_noise_rms_m / math.sqrt(3.0),
        robot_sigma_m=lv.robot_noise_rms_m / math.sqrt(3.0),
        latency_s=float(lv.frame_latency_s * rng.choice([-1.0, 1.0])),
        spurious_echo_frame_fraction=lv.spurious_echo_frame_fraction,
        outlier_point_fraction=lv.outlier_point_fraction,
        outlier_spread_m=lv.outlier_spread_m,
    )


def jitter_pose(T: np.ndarray, sigma_m: float, rng: np.random.Generator) -> np.ndarray:
    """A measured pose: the true one with isotropic Gaussian position noise (per-axis sigma)."""
    out = np.array(T, dtype=float)
    if sigma_m > 0:
        out[:3, 3] += rng.normal(0.0, sigma_m, 3)
    return out


def inject_outlier_points(
    points: np.ndarray, fraction: float, spread_m: float, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray]:
    """Replaces `fraction` of bone points with false ones near the bone (segmentation artefacts).

    Outliers are moved by 0.3-1 x `spread_m` in a random direction, like spurious structures above or
    beside the true surface. Returns the points and the mask of which ones are outliers.
    """
    points = np.array(points, dtype=float)
    n = len(points)
    mask = np.zeros(n, dtype=bool)
    count = round(fraction * n)
    if count == 0:
        return points, mask
    chosen = rng.choice(n, size=count, replace=False)
    directions = rng.standard_normal((count, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    points[chosen] += directions * rng.uniform(0.3, 1.0, (count, 1)) * spread_m
    mask[chosen] = True
    return points, mask
