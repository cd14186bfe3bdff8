"""The paper's two experiments on the simulated phantom, scored against the ground truth.

Registration: register the neutral model to a sweep at the maximal bend of each direction; the error
is the nearest-point distance from every vertex of the ground-truth bent surface to the registered
mesh, per vertebra (the fixed bottom one excluded) and overall. Motion: after registering the
extreme (and, in the paper's variant, an intermediate bend), bend the phantom to an intermediate
fraction while the probe holds on the driver, track s from its in-plane displacement, and score the
interpolated poses the same way. The ground truth enters only the simulated measurements
(`fusion.simulated`) and the score.
"""

from __future__ import annotations

import functools
import math
import time
from dataclasses import dataclass, field

import numpy as np
from pydantic import BaseModel, ConfigDict, Field

from spinemotion.config import BEND_DIRECTIONS
from spinemotion.errors import ConfigError
from spinemotion.geometry import inv, transform_points

from . import simulated as sim
from .cloud import LabelledCloud
from .kinematics import KinematicModel
from .metrics import MeshDistance
from .model_fit import fit_kinematic_model
from .registration import RegistrationParams, RegistrationResult, register, split_by_level, visible_target
from .spine_model import SpineModel, model_from_meshes_C
from .tracking import BendTracker, InPlaneObserver, KalmanParams, PiecewiseModel

# The paper's Tables 1 and 2 (mm), per vertebra from the top, and its overall figures.
PAPER = {
    "registration": {
        "mean": [2.04, 1.75, 1.69, 1.59],
        "median": [1.74, 1.51, 1.42, 1.35],
        "overall": {"mean_mm": 2.67, "median_mm": 1.94},
    },
    "motion": {
        "mean": [2.78, 2.47, 2.27, 1.73],
        "median": [2.28, 2.19, 1.98, 1.42],
        "overall": {"mean_mm": 3.17, "median_mm": 2.24},
        "overall_intermediate": {"mean_mm": 2.64, "median_mm": 2.01},
    },
}
SUCCESS_MEDIAN_MM = 2.0


class EvalSettings(BaseModel):
    model_config = ConfigDict(extra="forbid")

    anatomy: str = "procedural"
    seeds: list[int] = Field(default_factory=lambda: [0, 1, 2, 3, 4])
    max_bend_deg: float | None = None  # None: the phantom's defaults (20 lateral, 15 flexion)
    directions: list[str] = Field(default_factory=lambda: list(BEND_DIRECTIONS))
    noise: str = "realistic"
    path: str = Field("direct", pattern="^(direct|e2e)$")
    segmenter: str = Field("unet", pattern="^(unet|classical)$")  # e2e path only
    flow: str = Field("dis", pattern="^(raft|dis)$")  # e2e path only; perception's configured default
    model_source: str = Field("mesh", pattern="^(cbct|mesh)$")  # the phantom's meshes, or a simulated CBCT
    cbct_spacing_m: float = Field(1.0e-3, gt=0)
    sweep_frame_spacing_m: float = Field(1.0e-3, gt=0)  # e2e path: B-mode frames every this much
    fractions: list[float] = Field(default_factory=lambda: [0.3, 0.6, 0.85])  # motion: intermediate bends
    intermediate_fraction: float = Field(0.5, gt=0, lt=1)  # the paper's variant
    flow_noise_m: float = Field(0.05e-3, ge=0)  # white noise of the integrated displacement per frame
    flow_drift_m: float = Field(0.02e-3, ge=0)  # random-walk step of its drift per frame
    frame_rate_hz: float = Field(30.0, gt=0)
    bend_duration_s: float = Field(2.0, gt=0)


@dataclass
class Trial:
    seed: int
    direction: str
    errors: dict[str, np.ndarray]  # per level, metres
    fraction: float = 1.0
    extra: dict = field(default_factory=dict)

    def summary(self) -> dict:
        pooled = np.concatenate(list(self.errors.values()))
        out = {
            "seed": self.seed,
            "direction": self.direction,
            "overall": {"mean_mm": float(pooled.mean() * 1e3), "median_mm": float(np.median(pooled) * 1e3)},
            "per_vertebra": {
                lv: {"mean_mm": float(e.mean() * 1e3), "median_mm": float(np.median(e) * 1e3)}
                for lv, e in self.errors.items()
            },
        }
        if self.fraction != 1.0:
            out["fraction"] = self.fraction
        return {**out, **self.extra}


def aggregate(trials: list[dict]) -> tuple[dict, dict]:
    """(per_vertebra, overall): mean over trials of the per-trial mean and median, with their SDs."""

    def stats(items: list[dict]) -> dict[str, float]:
        means = np.array([i["mean_mm"] for i in items])
        medians = np.array([i["median_mm"] for i in items])

        def sd(a: np.ndarray) -> float:
            return float(a.std(ddof=1)) if len(a) > 1 else 0.0

        return {
            "mean_mm": float(means.mean()),
            "median_mm": float(medians.mean()),
            "mean_sd_mm": sd(means),
            "median_sd_mm": sd(medians),
        }

    levels = list(trials[0]["per_vertebra"]) if trials else []
    per_vertebra = {
        lv: stats([t["per_vertebra"][lv] for t in trials if lv in t["per_vertebra"]]) for lv in levels
    }
    overall = stats([t["overall"] for t in trials]) if trials else {}
    if trials:
        overall["success_rate"] = float(
            np.mean([t["overall"]["median_mm"] < SUCCESS_MEDIAN_MM for t in trials])
        )
        overall["success_median_below_mm"] = SUCCESS_MEDIAN_MM
    return per_vertebra, overall


# --- the simulated world of one seed ----------------------------------------------------------------


@functools.lru_cache(maxsize=4)
def _anatomy(spec: str, seed: int):
    from spinemotion.mock_hw.phantom import make_anatomy

    return make_anatomy(spec, seed=seed)


def make_phantom(settings: EvalSettings, seed: int):
    from spinemotion.mock_hw.phantom import Phantom, PhantomParams

    params = PhantomParams()
    if settings.max_bend_deg is not None:
        bend = math.radians(settings.max_bend_deg)
        params = params.model_copy(update={"max_lateral_rad": bend, "max_flexion_rad": bend})
    return Phantom(
        _anatomy(settings.anatomy, seed if settings.anatomy.startswith("procedural") else 0),
        params,
        seed=seed,
    )


def neutral_model(phantom, rig: sim.Rig, settings: EvalSettings | None = None) -> SpineModel:
    """The spine model of the neutral phantom in C (RAS: anterior is +y).

    `model_source="mesh"` (default) takes the phantom's neutral meshes as the segmented CBCT model;
    "cbct" scans the neutral phantom with the CBCT simulator and extracts the model from the volume
    as `spinemotion cbct-model` does (cached per anatomy and seed). The automatic separation works
    when neighbours do not touch (the procedural phantom) but not on anatomies whose facet joints
    touch in the neutral pose (the shared lumbar meshes), hence the default.
    """
    if settings is not None and settings.model_source == "cbct":
        seed = phantom.seed if settings.anatomy.startswith("procedural") else 0
        return _cbct_model(settings.anatomy, seed, settings.cbct_spacing_m, phantom)
    meshes_C = {}
    for level in phantom.levels:
        mesh = phantom.anatomy.mesh_in_P(level)
        mesh.apply_transform(rig.T_C_P)
        meshes_C[level] = mesh
    return model_from_meshes_C(
        meshes_C, np.array([0.0, 1.0, 0.0]), source=f"phantom {phantom.anatomy.source}"
    )


_CBCT_MODELS: dict[tuple, SpineModel] = {}


def _cbct_model(anatomy: str, seed: int, spacing: float, phantom) -> SpineModel:
    import tempfile

    from spinemotion.mock_hw import cbct

    from .cbct_model import CbctModelParams, extract_model

    key = (anatomy, seed, spacing)
    if key not in _CBCT_MODELS:
        volume = cbct.simulate(phantom, phantom.neutral(), spacing_m=spacing, with_meshes=False)
        with tempfile.TemporaryDirectory() as folder:
            paths = volume.write(folder)
            model, _ = extract_model(paths["nifti"], params=CbctModelParams(level_names=list(phantom.levels)))
        if len(_CBCT_MODELS) > 8:
            _CBCT_MODELS.clear()
        _CBCT_MODELS[key] = model
    return _CBCT_MODELS[key]


def score(
    phantom, rig: sim.Rig, poses_P: dict[str, np.ndarray], model: SpineModel, poses_C: dict[str, np.ndarray]
) -> dict[str, np.ndarray]:
    """Distance from every ground-truth bent-surface vertex to the estimated mesh, per moving level."""
    errors = {}
    for level in phantom.levels[:-1]:
        truth = transform_points(rig.T_C_P, phantom.anatomy.mesh_in_P(level, poses_P[level]).vertices)
        errors[level] = MeshDistance(model.mesh_C(level, poses_C[level])).closest(truth)[0]
    return errors


def trial_rng(seed: int, direction: str, salt: int = 0) -> np.random.Generator:
    return np.random.default_rng([seed, BEND_DIRECTIONS.index(direction), salt])


def sweep_cloud(
    settings: EvalSettings, phantom, poses_P, rig, perturbation, rng, model: SpineModel | None = None
) -> tuple[LabelledCloud, dict]:
    """The labelled sweep cloud in C: sampled surface (direct) or B-mode -> segmentation -> compounding."""
    if settings.path == "e2e":
        if model is None:
            raise ConfigError("the end-to-end path labels vertebrae from the neutral model; pass it")
        return sim.e2e_sweep_cloud(
            phantom,
            poses_P,
            rig,
            perturbation,
            rng,
            model.T_C_L0,
            segmenter=settings.segmenter,
            frame_spacing=settings.sweep_frame_spacing_m,
            seed=phantom.seed,
        )
    return sim.simulate_sweep(phantom, poses_P, rig, perturbation, rng), {"path": "direct"}


# --- registration experiment ---------------------------------------------------------------------------


def registration_trial(
    settings: EvalSettings, seed: int, direction: str, params: RegistrationParams | None = None
) -> tuple[Trial, RegistrationResult, dict]:
    from spinemotion.mock_hw.noise import draw

    rng = trial_rng(seed, direction)
    phantom = make_phantom(settings, seed)
    perturbation = draw(settings.noise, rng)
    rig = sim.make_rig(phantom, perturbation)
    model = neutral_model(phantom, rig, settings)
    poses_P = phantom.pose_at(direction, 1.0)
    cloud, sweep_report = sweep_cloud(settings, phantom, poses_P, rig, perturbation, rng, model)
    result = register(model, cloud, direction, params, initial_offset=perturbation.T_coarse_offset)
    errors = score(phantom, rig, poses_P, model, result.poses)
    trial = Trial(
        seed,
        direction,
        errors,
        extra={"registration_s": result.timings_s["total"], "points": len(cloud), "sweep": sweep_report},
    )
    return (
        trial,
        result,
        {"phantom": phantom, "rig": rig, "model": model, "perturbation": perturbation, "poses_P": poses_P},
    )


def run_registration(settings: EvalSettings, params: RegistrationParams | None = None) -> dict:
    started = time.perf_counter()
    trials = []
    for seed in settings.seeds:
        for direction in settings.directions:
            trial, _, _ = registration_trial(settings, seed, direction, params)
            trials.append(trial.summary())
    per_vertebra, overall = aggregate(trials)
    return {
        "experiment": "registration",
        "anatomy": settings.anatomy,
        "path": settings.path,
        "noise": settings.noise,
        "per_vertebra": per_vertebra,
        "overall": overall,
        "trials": trials,
        "settings": settings.model_dump(),
        "runtime_s": time.perf_counter() - started,
    }


# --- motion experiment ---------------------------------------------------------------------------------


def segment_model(
    template: KinematicModel,
    start: dict[str, np.ndarray],
    end: dict[str, np.ndarray],
    spine: SpineModel,
    result: RegistrationResult,
    s_span: float,
    view: np.ndarray,
    params: RegistrationParams,
) -> KinematicModel:
    """The kinematic model from one registered state to the next (the paper's interpolation segment)."""
    kin0 = KinematicModel(
        direction=template.direction,
        levels=template.levels,
        T_C_L0=dict(start),
        pivots={lv: start[lv][:3, 3].copy() for lv in template.levels},
        u=template.u,
        v=template.v,
        theta_max=template.theta_max,
        d_max=0.0,
        attenuation=dict(template.attenuation),
        s_max=s_span,
    )
    targets = {lv: visible_target(spine, lv, view, params.sample_spacing) for lv in spine.levels}
    kin, _ = fit_kinematic_model(
        kin0, end, targets, split_by_level(result.cloud, spine.levels), view, params.fit
    )
    return kin


def simulate_tracking(
    settings: EvalSettings,
    phantom,
    rig: sim.Rig,
    perturbation,
    direction: str,
    fraction: float,
    tracker: BendTracker,
    T_R_F_hold: np.ndarray,
    rng: np.random.Generator,
) -> tuple[float, float]:
    """Bends the phantom from neutral to `fraction` while the probe holds; returns the final (s, variance)."""
    frames = int(settings.bend_duration_s * settings.frame_rate_hz * 1.5)
    measure = (
        sim.LiveFrames(phantom, rig, T_R_F_hold, settings.segmenter, settings.flow, seed=phantom.seed)
        if settings.path == "e2e"
        else _SimulatedDisplacement(phantom, rig, T_R_F_hold, settings, rng)
    )
    stamp0 = time.time_ns()
    estimate = None
    for k in range(frames + 1):
        t = k / settings.frame_rate_hz
        stamp = stamp0 + int(t * 1e9)
        measured = measure(
            phantom.pose_at(direction, fraction * min(t / settings.bend_duration_s, 1.0)), stamp
        )
        if measured is not None:
            estimate = tracker.update(stamp, measured)
    if estimate is None:
        raise ConfigError("tracking produced no displacement at all (no bone in the held probe's image?)")
    return estimate.s, estimate.variance


class _SimulatedDisplacement:
    """Direct path: the true in-plane motion plus white noise and a random-walk drift (integrated flow)."""

    def __init__(self, phantom, rig, T_R_F_hold, settings: EvalSettings, rng: np.random.Generator) -> None:
        self.truth = sim.TrueDisplacement(phantom, rig, T_R_F_hold, phantom.levels[0])
        self.settings, self.rng, self.drift = settings, rng, np.zeros(2)

    def __call__(self, poses_P: dict[str, np.ndarray], stamp_ns: int) -> np.ndarray:
        self.drift += self.rng.normal(0.0, self.settings.flow_drift_m, 2)
        return self.truth(poses_P) + self.drift + self.rng.normal(0.0, self.settings.flow_noise_m, 2)


def motion_trials(
    settings: EvalSettings, seed: int, direction: str, params: RegistrationParams | None = None
) -> list[dict]:
    """One registration (extreme, plus the intermediate) and one tracked trial per fraction."""
    from spinemotion.mock_hw.noise import jitter_pose

    params = params or RegistrationParams()
    _, result, world = registration_trial(settings, seed, direction, params)
    phantom, rig, model, perturbation = world["phantom"], world["rig"], world["model"], world["perturbation"]
    rng = trial_rng(seed, direction, salt=1)
    mid_P = phantom.pose_at(direction, settings.intermediate_fraction)
    mid_cloud, _ = sweep_cloud(settings, phantom, mid_P, rig, perturbation, rng, model)
    mid = register(model, mid_cloud, direction, params, initial_offset=perturbation.T_coarse_offset)
    view = model.axes.anterior
    direct = result.kinematic_model
    s_mid = _knot(direct, mid.poses)
    piecewise = PiecewiseModel(
        knots=[0.0, s_mid, direct.s_max],
        segments=[
            segment_model(direct, model.T_C_L0, mid.poses, model, mid, s_mid, view, params),
            segment_model(direct, mid.poses, result.poses, model, result, direct.s_max - s_mid, view, params),
        ],
    )
    T_R_F_hold = sim.hold_pose_R(phantom, rig, phantom.levels[0])
    sigma = float(np.hypot(perturbation.robot_sigma_m, perturbation.tracker_sigma_m))
    T_C_U_hold = rig.T_C_U_believed(jitter_pose(T_R_F_hold, sigma, rng))
    kalman = KalmanParams(displacement_sigma=max(settings.flow_noise_m, 0.05e-3))
    out = []
    for fraction in settings.fractions:
        truth_P = phantom.pose_at(direction, fraction)
        row = {}
        for name, kin in (("interpolated", direct), ("intermediate", piecewise)):
            tracker = BendTracker(InPlaneObserver(model, kin, T_C_U_hold), kalman)
            s, variance = simulate_tracking(
                settings,
                phantom,
                rig,
                perturbation,
                direction,
                fraction,
                tracker,
                T_R_F_hold,
                trial_rng(seed, direction, salt=int(fraction * 1000)),
            )
            errors = score(phantom, rig, truth_P, model, kin.poses(s))
            row[name] = Trial(
                seed,
                direction,
                errors,
                fraction=fraction,
                extra={"s": s, "s_variance": variance, "s_intermediate_knot": s_mid},
            ).summary()
        out.append(row)
    return out


def _knot(kin: KinematicModel, poses: dict[str, np.ndarray]) -> float:
    """The s of a registered intermediate state: its driver travel over the extreme's, along the bend."""
    driver = kin.levels[0]
    end = kin.pose(driver, kin.s_max)[:3, 3] - kin.T_C_L0[driver][:3, 3]
    here = poses[driver][:3, 3] - kin.T_C_L0[driver][:3, 3]
    fraction = float(here @ end / max(end @ end, 1e-12))
    return float(np.clip(fraction, 0.1, 0.9)) * kin.s_max


def run_motion(settings: EvalSettings, params: RegistrationParams | None = None) -> dict:
    started = time.perf_counter()
    rows = []
    for seed in settings.seeds:
        for direction in settings.directions:
            rows.extend(motion_trials(settings, seed, direction, params))
    main = [r["interpolated"] for r in rows]
    inter = [r["intermediate"] for r in rows]
    per_vertebra, overall = aggregate(main)
    per_vertebra_i, overall_i = aggregate(inter)
    return {
        "experiment": "motion",
        "anatomy": settings.anatomy,
        "path": settings.path,
        "noise": settings.noise,
        "variant": "neutral-to-extreme interpolation",
        "per_vertebra": per_vertebra,
        "overall": overall,
        "trials": main,
        "intermediate": {
            "variant": f"through a registration at {settings.intermediate_fraction:g} of the bend",
            "per_vertebra": per_vertebra_i,
            "overall": overall_i,
            "trials": inter,
        },
        "settings": settings.model_dump(),
        "runtime_s": time.perf_counter() - started,
    }


def paper_table(result: dict) -> str:
    """The paper's Table 1 or 2 layout, ours beside the paper's numbers."""
    paper = PAPER[result["experiment"]]
    levels = list(result["per_vertebra"])
    head = f"{'':8}" + "".join(f"{lv:>22}" for lv in levels) + f"{'overall':>22}"
    lines = [
        f"{result['experiment']} error (mm), ours (paper), noise {result['noise']}, path {result['path']}",
        head,
    ]
    for key, name in (("mean", "Mean"), ("median", "Median")):
        cells = []
        for i, lv in enumerate(levels):
            ours = result["per_vertebra"][lv]
            ref = f"{paper[key][i]:.2f}" if i < len(paper[key]) else "-"
            cells.append(f"{ours[key + '_mm']:.2f}±{ours[key + '_sd_mm']:.2f} ({ref})".rjust(22))
        o = result["overall"]
        cells.append(
            f"{o[key + '_mm']:.2f}±{o[key + '_sd_mm']:.2f} ({paper['overall'][key + '_mm']:.2f})".rjust(22)
        )
        lines.append(f"{name:8}" + "".join(cells))
    lines.append(
        f"success rate (overall median < {SUCCESS_MEDIAN_MM:g} mm): "
        f"{result['overall']['success_rate'] * 100:.0f} % of {len(result['trials'])} trials"
    )
    if "intermediate" in result:
        o = result["intermediate"]["overall"]
        ref = paper["overall_intermediate"]
        lines.append(
            f"with an intermediate registration: mean {o['mean_mm']:.2f}±{o['mean_sd_mm']:.2f} "
            f"({ref['mean_mm']:.2f}), median {o['median_mm']:.2f}±{o['median_sd_mm']:.2f} "
            f"({ref['median_mm']:.2f})"
        )
    return "\n".join(lines)


def inv_or_identity(T: np.ndarray | None) -> np.ndarray:
    return np.eye(4) if T is None else inv(T)
