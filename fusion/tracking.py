"""Live bend tracking: the driver's in-plane displacement in 2D ultrasound -> s -> every vertebra's pose.

During tracking the probe is held on the driver (L1) in the axial plane, and perception integrates
the optical flow of the driver's bone into a displacement (x along the image, y along depth). The
registered model says how far that same bone moves in that image for any s (`InPlaneObserver`), so
the measured displacement, normalised by the registered maximal one, gives s; a constant-velocity
Kalman filter (filterpy) smooths s and gives its variance; the optimised kinematic model turns the
filtered s into poses. `PiecewiseModel` is the paper's variant through an intermediate registration.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass
from typing import Protocol

import numpy as np
from filterpy.common import Q_discrete_white_noise
from filterpy.kalman import KalmanFilter
from pydantic import BaseModel, ConfigDict, Field

from spinemotion.errors import ConfigError
from spinemotion.geometry import inv, transform_points

from .kinematics import KinematicModel
from .metrics import visible_samples
from .spine_model import SpineModel


class PoseModel(Protocol):
    """What tracking needs of a kinematic model: poses at s, and the range of s it was fitted on."""

    levels: tuple[str, ...]
    s_max: float

    def poses(self, s: float) -> dict[str, np.ndarray]: ...


@dataclass
class PiecewiseModel:
    """Poses through registered intermediate states: segment k runs from knot k to knot k + 1.

    Each segment is a KinematicModel fitted from the poses at its start (its T_C_L0) to those at its
    end; `knots` are the s values of the states (0 = neutral, ..., s_max = the extreme).
    """

    knots: list[float]
    segments: list[KinematicModel]

    def __post_init__(self) -> None:
        if len(self.knots) != len(self.segments) + 1 or any(
            b <= a for a, b in itertools.pairwise(self.knots)
        ):
            raise ConfigError(f"piecewise model needs increasing knots, one more than segments: {self.knots}")

    @property
    def levels(self) -> tuple[str, ...]:
        return self.segments[0].levels

    @property
    def s_max(self) -> float:
        return self.knots[-1]

    def poses(self, s: float) -> dict[str, np.ndarray]:
        k = int(np.clip(np.searchsorted(self.knots, s, side="right") - 1, 0, len(self.segments) - 1))
        return self.segments[k].poses(s - self.knots[k])


class InPlaneObserver:
    """Predicted in-plane displacement of the driver's bone in the held probe's image, for any s.

    The bone the probe sees is the driver's visible surface within `slab` of the image plane; its
    displacement is the median over those points of their motion projected on the image axes
    (x_U, y_U), which is what a robust median of optical flow over the bone mask measures.
    """

    def __init__(
        self,
        spine: SpineModel,
        model: PoseModel,
        T_C_U: np.ndarray,
        slab: float = 1.5e-3,
        s_range: tuple[float, float] | None = None,
        steps: int = 241,
    ) -> None:
        level = model.levels[0]
        view = T_C_U[:3, 1]  # the beam runs along +y_U
        samples, normals = spine.samples_C(level, spine.T_C_L0[level])
        q = transform_points(inv(T_C_U), samples)
        seen = visible_samples(samples, normals, view, samples) & (np.abs(q[:, 2]) < slab)
        if seen.sum() < 10:
            raise ConfigError(
                f"the held probe does not see {level}: {int(seen.sum())} bone points in its plane"
            )
        self.points_C = samples[seen]
        self.T_U_C = inv(T_C_U)
        self.level = level
        self.model = model
        # the neutral pose and the points' neutral image positions, once: the table below needs
        # hundreds of displacements, and the node builds it when tracking starts (time is latency)
        self._T0_inv = inv(model.poses(0.0)[level])
        self._neutral_U = transform_points(self.T_U_C, self.points_C)[:, :2]
        lo, hi = s_range or (-0.25 * model.s_max, 1.5 * model.s_max)
        self.s_table = np.linspace(lo, hi, steps)
        self.d_table = np.stack([self.displacement(s) for s in self.s_table])

    def displacement(self, s: float) -> np.ndarray:
        T = self.model.poses(s)[self.level]
        moved = transform_points(self.T_U_C @ T @ self._T0_inv, self.points_C)
        return np.median(moved[:, :2] - self._neutral_U, axis=0)

    def s_of(self, d_measured: np.ndarray) -> tuple[float, float]:
        """(s, |dd/ds|): the s whose predicted displacement is nearest the measurement (refined)."""
        err = np.sum((self.d_table - np.asarray(d_measured)) ** 2, axis=1)
        i = int(np.argmin(err))
        if 0 < i < len(err) - 1:  # parabola through the three best
            denom = err[i - 1] - 2 * err[i] + err[i + 1]
            shift = 0.5 * (err[i - 1] - err[i + 1]) / denom if denom > 0 else 0.0
        else:
            shift = 0.0
        step = self.s_table[1] - self.s_table[0]
        j = int(np.clip(i, 1, len(err) - 2))
        slope = np.linalg.norm(self.d_table[j + 1] - self.d_table[j - 1]) / (2 * step)
        return float(self.s_table[i] + shift * step), float(slope)

    @property
    def max_displacement(self) -> np.ndarray:
        """The registered maximal displacement (at s = S_max), the normaliser of the paper."""
        return self.displacement(self.model.s_max)


class KalmanParams(BaseModel):
    model_config = ConfigDict(extra="forbid")

    process_accel: float = Field(0.2, gt=0)  # variance of the white-noise acceleration of s, 1/s^4
    displacement_sigma: float = Field(0.3e-3, gt=0)  # measurement noise of the displacement, m
    initial_variance: float = Field(0.05, gt=0)
    # with no valid measurement for this long, s is held instead of extrapolated at its last rate
    coast_s: float = Field(0.5, gt=0)


@dataclass
class BendEstimate:
    stamp_ns: int
    s: float
    s_rate: float
    variance: float
    s_measured: float


class BendTracker:
    """s from each displacement measurement, filtered by a constant-velocity Kalman filter."""

    def __init__(self, observer: InPlaneObserver, params: KalmanParams | None = None) -> None:
        self.observer = observer
        self.params = params or KalmanParams()
        self.kf = KalmanFilter(dim_x=2, dim_z=1)
        self.kf.x = np.zeros((2, 1))
        self.kf.P = np.diag([self.params.initial_variance, self.params.initial_variance])
        self.kf.H = np.array([[1.0, 0.0]])
        self._last_ns: int | None = None
        self._last_valid_ns: int | None = None
        self.rejected = 0

    def update(self, stamp_ns: int, displacement: np.ndarray) -> BendEstimate:
        """One frame: predict to its stamp, correct with its s; a non-finite measurement only predicts."""
        dt = 0.0 if self._last_ns is None else (stamp_ns - self._last_ns) * 1e-9
        if dt < 0:
            raise ValueError(f"displacement stamp {stamp_ns} is older than the previous {self._last_ns}")
        self._last_ns = stamp_ns
        if dt > 0:
            self.kf.F = np.array([[1.0, dt], [0.0, 1.0]])
            self.kf.Q = Q_discrete_white_noise(dim=2, dt=dt, var=self.params.process_accel)
            self.kf.predict()
        displacement = np.asarray(displacement, dtype=float)
        s_meas = float("nan")
        if displacement.shape == (2,) and np.all(np.isfinite(displacement)):
            s_meas, slope = self.observer.s_of(displacement)
            sigma_s = self.params.displacement_sigma / max(slope, 1e-6)
            self.kf.update(np.array([[s_meas]]), R=np.array([[sigma_s**2]]))
            self._last_valid_ns = stamp_ns
        else:
            self.rejected += 1
            if self._last_valid_ns is None or (stamp_ns - self._last_valid_ns) * 1e-9 > self.params.coast_s:
                # nothing seen for a while (the probe lost the bone, the robot stopped holding): a
                # constant-velocity filter would carry s away at its last rate (a soak's went to -700)
                self.kf.x[1, 0] = 0.0
        # s stays within the range the observer's table covers, the model's plausible bends
        self.kf.x[0, 0] = float(np.clip(self.kf.x[0, 0], self.observer.s_table[0], self.observer.s_table[-1]))
        return BendEstimate(
            stamp_ns=stamp_ns,
            s=float(self.kf.x[0, 0]),
            s_rate=float(self.kf.x[1, 0]),
            variance=float(self.kf.P[0, 0]),
            s_measured=s_meas,
        )

    def poses(self, s: float | None = None) -> dict[str, np.ndarray]:
        return self.observer.model.poses(float(self.kf.x[0, 0]) if s is None else s)
