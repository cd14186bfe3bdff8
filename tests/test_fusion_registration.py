"""Registration on simulated sweeps of the mock phantom: accuracy, robustness, and the constrained ICP."""

from __future__ import annotations

import numpy as np
import pytest

from spinemotion.errors import ConfigError
from spinemotion.fusion.cloud import LabelledCloud, load_cloud, save_cloud
from spinemotion.fusion.evaluation import EvalSettings, registration_trial
from spinemotion.fusion.icp import IcpParams, constrain_step
from spinemotion.fusion.registration import RegistrationParams, register

# Four procedural vertebrae (L2-L5): the top one drives, as on a four-vertebra phantom.
ANATOMY = "procedural:L2-L5"


def overall_median_mm(trial) -> float:
    return trial.summary()["overall"]["median_mm"]


@pytest.mark.parametrize(("direction", "noise"), [("left_lateral", "realistic"), ("flexion", "harsh")])
def test_registration_is_accurate_under_calibration_errors(direction: str, noise: str) -> None:
    settings = EvalSettings(anatomy=ANATOMY, seeds=[3], directions=[direction], noise=noise)
    trial, result, world = registration_trial(settings, 3, direction)
    assert overall_median_mm(trial) < 1.0, trial.summary()
    # the chain error was real and was measured on the fixed vertebra
    assert np.linalg.norm(result.chain_correction[:3, 3]) > 0.5e-3
    np.testing.assert_allclose(result.poses["L5"], world["model"].T_C_L0["L5"])
    # the registered bend is the one the phantom made: the driver moved far, the fit reproduces it
    driver_shift = np.linalg.norm(result.poses["L2"][:3, 3] - world["model"].T_C_L0["L2"][:3, 3])
    assert driver_shift > 10e-3
    kin = result.kinematic_model
    np.testing.assert_allclose(kin.pose("L2", kin.s_max), result.poses["L2"], atol=1e-9)
    assert 0 < kin.attenuation["L4"] < kin.attenuation["L3"] <= 1.0
    chamfer_limit = 2.0e-3 if noise == "harsh" else 1.0e-3  # harsh: 10 % outliers count in d_C
    assert all(q.chamfer < chamfer_limit for q in result.quality.values()), result.quality


def test_without_chain_correction_the_error_is_larger() -> None:
    settings = EvalSettings(anatomy=ANATOMY, seeds=[5], directions=["right_lateral"], noise="harsh")
    with_chain, _, _ = registration_trial(settings, 5, "right_lateral")
    params = RegistrationParams()
    params.chain.enabled = False
    without, _, _ = registration_trial(settings, 5, "right_lateral", params)
    assert overall_median_mm(without) > overall_median_mm(with_chain) + 0.3


def test_a_cloud_without_moving_vertebrae_is_refused_clearly() -> None:
    settings = EvalSettings(anatomy="procedural:L3-L5", seeds=[0], directions=["flexion"], noise="none")
    _, result, world = registration_trial(settings, 0, "flexion")
    assert world["model"].levels == ("L3", "L4", "L5")  # three levels work: L3 drives
    only_bottom = LabelledCloud(result.cloud.of_level(3), np.full(len(result.cloud.of_level(3)), 3))
    with pytest.raises(ConfigError, match="no labelled points on any moving vertebra"):
        register(world["model"], only_bottom, "flexion")
    with pytest.raises(ConfigError, match="unknown bend direction"):
        register(world["model"], result.cloud, "sideways")


def test_constrained_step_limits_and_axis_bias() -> None:
    params = IcpParams(
        step_rotation=0.01,
        step_translation=1e-3,
        w_t_parallel=1.0,
        w_t_perp=0.5,
        w_r_parallel=1.0,
        w_r_perp=0.25,
    )
    u, v = np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0])
    R, t = constrain_step(np.array([0.0, 0.0, 0.5]), np.array([0.0, 0.0, 0.01]), u, v, params)
    angle = np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))
    assert angle == pytest.approx(0.25 * 0.01)  # clipped, then the orthogonal weight
    np.testing.assert_allclose(t, [0.0, 0.0, 0.5e-3])  # clipped to 1 mm, then halved
    R, t = constrain_step(np.array([0.004, 0.0, 0.0]), np.array([0.0, 4e-4, 0.0]), u, v, params)
    np.testing.assert_allclose(t, [0.0, 4e-4, 0.0])  # along v: kept whole
    assert np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1)) == pytest.approx(0.004)


def test_cloud_files_round_trip(tmp_path) -> None:
    rng = np.random.default_rng(0)
    cloud = LabelledCloud(rng.normal(0, 0.05, (100, 3)), rng.integers(0, 5, 100))
    for name in ("c.ply", "c.npz"):
        back = load_cloud(save_cloud(cloud, tmp_path / name))
        np.testing.assert_allclose(back.points, cloud.points, atol=1e-6)
        np.testing.assert_array_equal(back.labels, cloud.labels)
    with pytest.raises(ConfigError, match="does not exist"):
        load_cloud(tmp_path / "missing.ply")
    # the perception layer's compounded PLY (mm, uchar labels, 255 = unassigned) reads the same
    from spinemotion.perception.compounding import LabelledCloud as PerceptionCloud
    from spinemotion.perception.compounding import write_ply

    labels = np.where(cloud.labels == 0, 255, cloud.labels).astype(np.uint8)
    back = load_cloud(write_ply(PerceptionCloud(cloud.points, labels), tmp_path / "p.ply"))
    np.testing.assert_allclose(back.points, cloud.points, atol=1e-6)
    np.testing.assert_array_equal(back.labels, cloud.labels)
