"""The bendable phantom: vertebrae on spherical joints in a gelatin block under water.

Geometry (DESIGN.md frames): P is the anatomy frame in metres, +z superior, +x anterior; the gelatin's
top surface lies `cover_m` above the most posterior bone (towards -x), so a probe on it looks along +x.
Water stands `water_depth_m` above the gelatin; above that is air (no acoustic coupling).
The rig places the phantom in the robot base frame by `T_R_P`: back (-x_P) up (+z_R), spine along +y_R,
in front of the robot.
"""

from __future__ import annotations

import math
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from spinemotion.errors import ConfigError
from spinemotion.geometry import inv, is_rigid, make_T, transform_points
from spinemotion.mock_hw.phantom import bending
from spinemotion.mock_hw.phantom.anatomy import Anatomy

AIR, WATER, GELATIN = 0, 1, 2

# Phantom axes in the robot base frame: x_P = -z_R (back up), y_P = -x_R, z_P = +y_R (spine across).
R_R_P_DEFAULT = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, 1.0], [-1.0, 0.0, 0.0]])


class BendProfile(BaseModel):
    """Continuous bending over time: neutral -> `max_fraction` of `direction` -> back, every period."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    direction: str = "left_lateral"
    period_s: float = Field(8.0, gt=0)
    max_fraction: float = Field(1.0, ge=-1.0, le=1.0)
    shape: Literal["sine", "triangle", "ramp_hold", "swing", "static"] = "sine"
    start_s: float = 0.0

    def fraction_at(self, t_s: float) -> float:
        """Bend fraction at time t (0 before start_s); `swing` goes to both sides (negative = opposite)."""
        if self.shape == "static":
            return self.max_fraction
        tau = t_s - self.start_s
        if tau <= 0.0:
            return 0.0
        phase = (tau / self.period_s) % 1.0
        if self.shape == "sine":
            level = 0.5 * (1.0 - math.cos(2.0 * math.pi * phase))
        elif self.shape == "triangle":
            level = 1.0 - abs(2.0 * phase - 1.0)
        elif self.shape == "swing":
            level = math.sin(2.0 * math.pi * phase)
        else:  # ramp_hold: reach the maximum in half a period and stay
            level = min(tau / (0.5 * self.period_s), 1.0)
        return self.max_fraction * level


class PhantomParams(BaseModel):
    """Gelatin block, bending limits and randomness of one phantom (metres, radians)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    cover_m: float = Field(0.015, gt=0)  # gelatin over the most posterior bone point
    margin_lateral_m: float = Field(0.04, gt=0)  # block beyond the bone, each side (y)
    margin_axial_m: float = Field(0.03, gt=0)  # block beyond the bone, top and bottom (z)
    margin_anterior_m: float = Field(0.02, gt=0)  # block beyond the bone, towards +x
    water_depth_m: float = Field(0.02, ge=0)  # water above the gelatin surface
    surface_crown_m: float = Field(0.0, ge=0)  # surface drop at the block's lateral edges
    max_lateral_rad: float = Field(math.radians(20.0), gt=0, le=math.radians(45.0))
    max_flexion_rad: float = Field(math.radians(15.0), gt=0, le=math.radians(45.0))
    max_extension_rad: float = Field(math.radians(8.0), gt=0, le=math.radians(30.0))
    coupling_ratio: float = Field(0.25, ge=0, le=1.0)  # axial rotation per unit lateral bend
    joint_play_m: float = Field(0.5e-3, ge=0)
    variation: float = Field(1.0, ge=0, le=3.0)  # 0: nominal model, 1: default per-trial spread
    sdf_spacing_m: float = Field(0.5e-3, gt=0, le=2e-3)
    tissue_follow_m: float = Field(0.02, gt=0)  # reach of vertebra motion into the soft tissue
    T_R_P: list[list[float]] | None = None  # None: default placement on the table
    surface_height_R_m: float = 0.15  # gelatin top in R for the default placement
    distance_R_m: float = 0.6  # spine centre in front of the robot base


class Phantom:
    """Ground truth for every simulator: vertebra poses, bone distance, media, gelatin surface."""

    def __init__(
        self,
        anatomy: Anatomy,
        params: PhantomParams | None = None,
        seed: int = 0,
        profile: BendProfile | None = None,
    ) -> None:
        self.anatomy = anatomy
        self.params = params or PhantomParams()
        self.seed = int(seed)
        self.profile = profile or BendProfile()
        self.levels = anatomy.levels
        p = self.params
        self.trial = bending.draw_trial(
            anatomy.levels,
            {
                "left_lateral": p.max_lateral_rad,
                "right_lateral": p.max_lateral_rad,
                "flexion": p.max_flexion_rad,
                "extension": p.max_extension_rad,
            },
            p.variation,
            np.random.default_rng(self.seed),
            p.coupling_ratio,
            p.joint_play_m,
        )
        neutral = {lv: anatomy.mesh_in_P(lv).vertices for lv in self.levels}
        self.disc_centres_P = np.array(
            [
                bending.disc_centre(neutral[u], neutral[lo])
                for u, lo in zip(self.levels[:-1], self.levels[1:], strict=True)
            ]
        )
        self.body_centres_P = {lv: bending.body_centre(neutral[lv]) for lv in self.levels}
        bone = np.vstack(list(neutral.values()))
        self.bone_min_P, self.bone_max_P = bone.min(axis=0), bone.max(axis=0)
        self.surface_x_P = float(self.bone_min_P[0] - p.cover_m)  # gelatin top (flat part)
        self.water_x_P = self.surface_x_P - p.water_depth_m
        self.block_min_P = np.array(
            [self.surface_x_P, self.bone_min_P[1] - p.margin_lateral_m, self.bone_min_P[2] - p.margin_axial_m]
        )
        self.block_max_P = np.array(
            [
                self.bone_max_P[0] + p.margin_anterior_m,
                self.bone_max_P[1] + p.margin_lateral_m,
                self.bone_max_P[2] + p.margin_axial_m,
            ]
        )
        self.T_R_P = self._placement()

    # --- poses -----------------------------------------------------------------------------------
    def pose_at(self, direction: str, fraction: float = 1.0) -> dict[str, np.ndarray]:
        """T_P_Lk of every level at `fraction` of the maximal bend (negative: the opposite side)."""
        if direction not in bending.DIRECTIONS:
            raise ConfigError(
                f"unknown bend direction {direction!r}; expected one of {list(bending.DIRECTIONS)}"
            )
        if not -1.0 - 1e-9 <= fraction <= 1.0 + 1e-9:
            raise ConfigError(f"bend fraction {fraction} is outside [-1, 1]")
        motions = bending.chain_motions(direction, float(fraction), self.disc_centres_P, self.trial)
        return {lv: M @ self.anatomy.T_P_L0[lv] for lv, M in zip(self.levels, motions, strict=True)}

    def neutral(self) -> dict[str, np.ndarray]:
        return self.pose_at("neutral", 0.0)

    def poses_at_time(self, t_s: float, profile: BendProfile | None = None) -> dict[str, np.ndarray]:
        """Poses following the continuous bending profile (the phantom's own unless one is given)."""
        profile = profile or self.profile
        return self.pose_at(profile.direction, profile.fraction_at(t_s))

    def check_poses(self, poses: dict[str, np.ndarray]) -> None:
        """ValueError naming what is wrong when `poses` is not a rigid T_P_Lk for every level."""
        missing = [lv for lv in self.levels if lv not in poses]
        if missing:
            raise ValueError(f"poses lack level(s) {missing}; this phantom has {list(self.levels)}")
        bad = [lv for lv in self.levels if not is_rigid(poses[lv], tol=1e-5)]
        if bad:
            raise ValueError(f"poses of {bad} are not rigid 4x4 transforms T_P_Lk")

    def motions(self, poses: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """M_k = T_P_Lk @ inv(T_P_L0): each vertebra's rigid motion from neutral, in P."""
        return {lv: poses[lv] @ inv(self.anatomy.T_P_L0[lv]) for lv in self.levels}

    # --- bone ------------------------------------------------------------------------------------
    def fields(self):
        return self.anatomy.fields(self.params.sdf_spacing_m)

    def signed_distance(
        self, points_P: np.ndarray, poses: dict[str, np.ndarray], return_level: bool = False
    ) -> np.ndarray | tuple[np.ndarray, np.ndarray]:
        """Distance to the nearest bone (metres, negative inside); optionally the 1-based level index.

        Exact to about 0.05 mm within 1 mm of a surface, to about a millimetre farther out.
        """
        points_P = np.asarray(points_P, dtype=float).reshape(-1, 3)
        best = np.full(len(points_P), np.inf)
        which = np.zeros(len(points_P), dtype=np.uint8)
        for k, (level, field) in enumerate(self.fields().items(), start=1):
            d = field.sample_linear(transform_points(inv(poses[level]), points_P))
            closer = d < best
            best[closer], which[closer] = d[closer], k
        return (best, which) if return_level else best

    def occupancy(self, points_P: np.ndarray, poses: dict[str, np.ndarray]) -> np.ndarray:
        """True where a point lies inside bone."""
        return self.signed_distance(points_P, poses) < 0.0

    def bone_surface_points(
        self, poses: dict[str, np.ndarray], level: str | None = None, posterior_only: bool = False
    ) -> dict[str, np.ndarray]:
        """Posed mesh vertices in P per level (the scorer's ground-truth surface).

        `posterior_only` keeps the vertices a probe on the back can see: facing posterior (-x) and with
        no bone between them and the gelatin surface along -x.
        """
        levels = self.levels if level is None else (level,)
        out = {}
        for lv in levels:
            mesh = self.anatomy.mesh_in_P(lv, poses[lv])
            points = np.asarray(mesh.vertices)
            if posterior_only:
                facing = np.asarray(mesh.vertex_normals)[:, 0] < -0.2
                points = points[facing]
                points = points[self._unoccluded_towards_back(points, poses)]
            out[lv] = points
        return out

    def _unoccluded_towards_back(self, points_P: np.ndarray, poses: dict[str, np.ndarray]) -> np.ndarray:
        step = self.params.sdf_spacing_m
        start = 3.0 * step
        free = np.ones(len(points_P), dtype=bool)
        depth = points_P[:, 0] - self.surface_x_P
        for offset in np.arange(start, max(float(depth.max()), start) + step, step):
            alive = free & (offset < depth)
            if not alive.any():
                break
            probe = points_P[alive] - np.array([offset, 0.0, 0.0])
            free[np.flatnonzero(alive)[self.signed_distance(probe, poses) < 0.0]] = False
        return free

    # --- media and surface ------------------------------------------------------------------------
    def surface_x(self, y_P: np.ndarray | float, z_P: np.ndarray | float) -> np.ndarray:
        """x_P of the gelatin's top surface above (y, z); the crown lowers it towards the sides."""
        y = np.asarray(y_P, dtype=float)
        centre = 0.5 * (self.block_min_P[1] + self.block_max_P[1])
        half = 0.5 * (self.block_max_P[1] - self.block_min_P[1])
        return (
            self.surface_x_P
            + self.params.surface_crown_m * ((y - centre) / half) ** 2
            + 0.0 * np.asarray(z_P)
        )

    def medium(self, points_P: np.ndarray) -> np.ndarray:
        """AIR, WATER or GELATIN at each point (bone is asked separately, it moves)."""
        p = np.asarray(points_P, dtype=float).reshape(-1, 3)
        inside_block = (
            np.all(p[:, 1:] >= self.block_min_P[1:], axis=1)
            & np.all(p[:, 1:] <= self.block_max_P[1:], axis=1)
            & (p[:, 0] <= self.block_max_P[0])
            & (p[:, 0] >= self.surface_x(p[:, 1], p[:, 2]))
        )
        out = np.where(p[:, 0] >= self.water_x_P, WATER, AIR).astype(np.uint8)
        out[inside_block] = GELATIN
        return out

    def depth_below_surface(self, points_P: np.ndarray) -> np.ndarray:
        """Signed depth under the gelatin top along +x (negative above it)."""
        p = np.asarray(points_P, dtype=float).reshape(-1, 3)
        return p[:, 0] - self.surface_x(p[:, 1], p[:, 2])

    def surface_height(self, x_R: np.ndarray | float, y_R: np.ndarray | float) -> np.ndarray:
        """z_R of the gelatin's top under (x_R, y_R) in the robot base frame; NaN off the block."""
        x_R, y_R = np.broadcast_arrays(np.asarray(x_R, dtype=float), np.asarray(y_R, dtype=float))
        T_P_R = inv(self.T_R_P)
        base = transform_points(T_P_R, np.stack([x_R.ravel(), y_R.ravel(), np.zeros(x_R.size)], axis=1))
        up = T_P_R[:3, 2]
        if abs(up[0]) < 1e-6:
            return np.full(x_R.shape, np.nan)
        s = (self.surface_x_P - base[:, 0]) / up[0]  # the flat surface first, then refine for the crown
        for _ in range(4):
            point = base + s[:, None] * up
            s = s + (self.surface_x(point[:, 1], point[:, 2]) - point[:, 0]) / up[0]
        point = base + s[:, None] * up
        on_block = np.all(point[:, 1:] >= self.block_min_P[1:], axis=1) & np.all(
            point[:, 1:] <= self.block_max_P[1:], axis=1
        )
        return np.where(on_block, s, np.nan).reshape(x_R.shape)

    def surface_normal_P(self, y_P: float, z_P: float) -> np.ndarray:
        """Unit outward normal (towards -x, out of the gelatin) of the top surface at (y, z)."""
        eps = 1e-4
        dxdy = (self.surface_x(y_P + eps, z_P) - self.surface_x(y_P - eps, z_P)) / (2 * eps)
        n = np.array([-1.0, float(dxdy), 0.0])
        return n / np.linalg.norm(n)

    # --- soft tissue ------------------------------------------------------------------------------
    def tissue_rest_points(self, points_P: np.ndarray, poses: dict[str, np.ndarray]) -> np.ndarray:
        """Where each tissue point sat in the neutral phantom (so speckle moves with the structure).

        The soft tissue near a vertebra follows it, blending to the still block farther away: an
        inverse linear-blend skinning with Gaussian weights of the distance to each body centre.
        """
        p = np.asarray(points_P, dtype=float).reshape(-1, 3)
        motions = self.motions(poses)
        sigma2 = 2.0 * (1.5 * self.params.tissue_follow_m) ** 2
        weights, backs = [], []
        for level in self.levels:
            M = motions[level]
            centre = M[:3, :3] @ self.body_centres_P[level] + M[:3, 3]
            posterior = centre + M[:3, 0] * -0.03  # near the arch, where the probe looks
            d2 = np.sum((p - posterior) ** 2, axis=1)
            weights.append(np.exp(-d2 / sigma2))
            backs.append(transform_points(inv(M), p))
        w = np.array(weights)
        still = 0.15
        total = w.sum(axis=0) + still
        rest = (still / total)[:, None] * p
        for wk, back in zip(w, backs, strict=True):
            rest += (wk / total)[:, None] * back
        return rest

    # --- placement --------------------------------------------------------------------------------
    def _placement(self) -> np.ndarray:
        p = self.params
        if p.T_R_P is not None:
            T = np.asarray(p.T_R_P, dtype=float)
            if T.shape != (4, 4):
                raise ConfigError(f"phantom T_R_P must be 4x4, got shape {T.shape}")
            return T
        centre = 0.5 * (self.bone_min_P + self.bone_max_P)
        top = np.array([self.surface_x_P, centre[1], centre[2]])
        t = np.array([p.distance_R_m, 0.0, p.surface_height_R_m]) - R_R_P_DEFAULT @ top
        return make_T(R_R_P_DEFAULT, t)

    def describe(self) -> dict:
        """JSON-able summary: anatomy, seed, parameters, trial draw, placement (written beside results)."""
        t = self.trial
        return {
            "anatomy": self.anatomy.source,
            "levels": list(self.levels),
            "seed": self.seed,
            "params": self.params.model_dump(),
            "profile": self.profile.model_dump(),
            "T_R_P": self.T_R_P.tolist(),
            "disc_centres_P_m": self.disc_centres_P.tolist(),
            "trial": {
                "max_angle_deg": {k: math.degrees(v) for k, v in t.max_angle_rad.items()},
                "weights": {k: v.tolist() for k, v in t.weights.items()},
                "coupling": {k: v.tolist() for k, v in t.coupling.items()},
            },
        }


def phantom_from_config(phantom_config, anatomy: Anatomy | None = None) -> Phantom:
    """The rig config's `phantom` section as a Phantom (anatomy `procedural[:L2-L5]` or a folder)."""
    from spinemotion.mock_hw.phantom import make_anatomy

    anatomy = anatomy or make_anatomy(phantom_config.anatomy, seed=phantom_config.seed)
    params = PhantomParams(
        max_lateral_rad=math.radians(phantom_config.max_lateral_deg),
        max_flexion_rad=math.radians(phantom_config.max_flexion_deg),
    )
    return Phantom(anatomy, params, seed=phantom_config.seed)
