"""`spinemotion bench registration`: how fast and how accurate, against Open3D's plain ICP.

Both methods get the same clouds (the sweep after chain correction and relabelling, one per
vertebra) and start from the same coarse poses; Open3D runs point-to-point `registration_icp` per
vertebra from the model's surface samples to that vertebra's points, as a plain ICP baseline.
Open3D is a dev/bench-only dependency: without it the Open3D figures are null and say why.
"""

from __future__ import annotations

import time

import numpy as np

from spinemotion.geometry import transform_points

from .evaluation import EvalSettings, make_phantom, neutral_model, score, sweep_cloud, trial_rng
from .registration import RegistrationParams, register, split_by_level


def _median_mm(errors: dict[str, np.ndarray]) -> float:
    return float(np.median(np.concatenate(list(errors.values()))) * 1e3)


def import_open3d():
    """Open3D, whose wheel links libusb-1.0.so.0: machines without it (this project's CI image) get
    the copy of the libusb-package wheel, loaded first so that the dynamic linker finds it by name."""
    try:
        import open3d
    except ImportError as err:
        if "libusb" not in str(err):
            raise
        import ctypes

        import libusb_package

        ctypes.CDLL(str(libusb_package.get_library_path()), mode=ctypes.RTLD_GLOBAL)
        import open3d
    return open3d


def open3d_icp(
    model, cloud, start: dict[str, np.ndarray], max_distance: float, iterations: int = 50
) -> tuple[dict[str, np.ndarray], float]:
    """Per-vertebra point-to-point ICP with Open3D from `start`; (poses, seconds)."""
    o3d = import_open3d()

    by_level = split_by_level(cloud, model.levels)
    poses = {model.fixed: model.T_C_L0[model.fixed].copy()}
    clouds = {}
    for level in model.levels[:-1]:
        src = o3d.geometry.PointCloud(
            o3d.utility.Vector3dVector(transform_points(start[level], model.surface_samples(level)[0]))
        )
        dst = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(by_level[level]))
        clouds[level] = (src, dst)
    criteria = o3d.pipelines.registration.ICPConvergenceCriteria(max_iteration=iterations)
    estimation = o3d.pipelines.registration.TransformationEstimationPointToPoint()
    clock = time.perf_counter()
    for level, (src, dst) in clouds.items():
        fit = o3d.pipelines.registration.registration_icp(
            src, dst, max_distance, np.eye(4), estimation, criteria
        )
        poses[level] = np.asarray(fit.transformation) @ start[level]
    return poses, time.perf_counter() - clock


def bench_registration(
    anatomy: str = "procedural",
    seed: int = 0,
    direction: str = "left_lateral",
    noise: str = "realistic",
    repeats: int = 3,
) -> dict:
    from spinemotion.mock_hw.noise import draw

    from . import simulated as sim

    settings = EvalSettings(anatomy=anatomy, seeds=[seed], directions=[direction], noise=noise)
    rng = trial_rng(seed, direction)
    phantom = make_phantom(settings, seed)
    perturbation = draw(noise, rng)
    rig = sim.make_rig(phantom, perturbation)
    model = neutral_model(phantom, rig, settings)
    poses_P = phantom.pose_at(direction, 1.0)
    cloud, _ = sweep_cloud(settings, phantom, poses_P, rig, perturbation, rng, model)
    params = RegistrationParams()
    clock = time.perf_counter()
    result = register(model, cloud, direction, params, initial_offset=perturbation.T_coarse_offset)
    first_run_s = time.perf_counter() - clock
    cpu_start = time.process_time()
    runs = [
        register(model, cloud, direction, params, initial_offset=perturbation.T_coarse_offset)
        for _ in range(repeats)
    ]
    cpu_per_run = (time.process_time() - cpu_start) / repeats
    pick = lambda key: float(np.median([r.timings_s[key] for r in runs]))  # noqa: E731
    out = {
        "anatomy": anatomy,
        "seed": seed,
        "direction": direction,
        "noise": noise,
        "repeats": repeats,
        "cloud_points": len(cloud),
        "cloud_points_downsampled": len(result.cloud),
        "prepare_s": result.timings_s["prepare"],
        "first_run_s": first_run_s,
        "chain_s": pick("chain"),
        "coarse_s": pick("coarse"),
        "icp_s": pick("icp"),
        "fit_s": pick("fit"),
        "quality_s": pick("quality"),
        "registration_s": float(np.median([r.timings_s["total"] - r.timings_s["prepare"] for r in runs])),
        "registration_cpu_s": cpu_per_run,
        "accuracy_mm": _median_mm(score(phantom, rig, poses_P, model, result.poses)),
        "coarse_accuracy_mm": _median_mm(score(phantom, rig, poses_P, model, result.coarse_poses)),
        "notes": "registration_s excludes prepare_s (model surface sampling, once per CBCT model); "
        "timings are medians over the repeats, taken on a shared 2-core machine; registration_cpu_s is "
        "this process's CPU time per run (all threads), which other users' load does not inflate",
    }
    try:
        o3d_poses, o3d_s = open3d_icp(model, result.cloud, result.coarse_poses, params.icp.max_distance)
        out.update(
            open3d_icp_s=o3d_s, open3d_accuracy_mm=_median_mm(score(phantom, rig, poses_P, model, o3d_poses))
        )
    except ImportError as err:
        out.update(open3d_icp_s=None, open3d_accuracy_mm=None, open3d_error=f"Open3D not importable: {err}")
    return out
