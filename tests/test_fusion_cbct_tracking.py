"""CBCT model extraction from simulated volumes, bend tracking with the Kalman filter, instability readout."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from spinemotion.errors import ConfigError
from spinemotion.fusion.cbct_model import CbctModelParams, extract_model, read_volume
from spinemotion.fusion.instability import instability_report
from spinemotion.fusion.kinematics import initial_model
from spinemotion.fusion.metrics import point_mesh_distance
from spinemotion.fusion.tracking import BendTracker, InPlaneObserver, KalmanParams, PiecewiseModel
from spinemotion.geometry import from_rotvec, make_T


@pytest.fixture(scope="module")
def cbct_volume(tmp_path_factory):
    from spinemotion.mock_hw import cbct
    from spinemotion.mock_hw.phantom import Phantom, make_anatomy

    phantom = Phantom(make_anatomy("procedural:L3-L5", seed=2), seed=2)
    volume = cbct.simulate(phantom, phantom.neutral(), spacing_m=1.0e-3)
    return volume, volume.write(tmp_path_factory.mktemp("cbct"))


def test_cbct_model_from_nifti_nrrd_and_label_map(cbct_volume) -> None:
    volume, paths = cbct_volume
    _, affine = read_volume(paths["nrrd"])
    np.testing.assert_allclose(affine, volume.affine_mm, atol=1e-6)
    for source, labels in (
        (paths["nifti"], None),
        (paths["nrrd"], None),
        (paths["nifti"], paths["labels_nifti"]),
    ):
        model, report = extract_model(source, labels)
        assert model.levels == ("L3", "L4", "L5") and report["vertebrae"] == 3
        for level in model.levels:
            truth = volume.meshes_C[level]
            d = point_mesh_distance(np.asarray(truth.vertices), model.mesh_C(level))
            assert np.median(d) < 0.2e-3, (source, level, np.median(d))
            assert np.linalg.norm(model.centroid_C(level) - truth.centroid) < 0.5e-3
            # normals point out of the bone, as the true surface's do (registration's visibility and
            # point-to-plane residuals read them; inverted ones once sent the chain correction 8 mm off)
            mesh = model.mesh_C(level)
            _, face = cKDTree(mesh.triangles_center).query(np.asarray(truth.vertices))
            agree = np.einsum("ij,ij->i", mesh.face_normals[face], np.asarray(truth.vertex_normals))
            assert np.median(agree) > 0.9, (source, level, np.median(agree))
        np.testing.assert_allclose(model.axes.anterior, [0, 1, 0], atol=0.05)  # RAS: anterior is +y


def test_cbct_model_errors_are_clear(cbct_volume, tmp_path) -> None:
    _, paths = cbct_volume
    with pytest.raises(ConfigError, match="unknown volume format"):
        read_volume(paths["json"])
    with pytest.raises(ConfigError, match="no bone piece large enough"):
        extract_model(paths["nifti"], params=CbctModelParams(threshold_hu=5000.0))


def test_kalman_tracking_recovers_s_from_noisy_displacements(cbct_volume) -> None:
    _, paths = cbct_volume
    model, _ = extract_model(paths["nifti"])
    kin = initial_model(model, "left_lateral", np.radians(15.0))
    driver = model.driver
    centre = model.centroid_C(driver)
    # a probe above the driver looking anteriorly (+y in RAS), image x to the patient's left
    x_U, y_U = -np.array([1.0, 0, 0]), np.array([0, 1.0, 0])
    R = np.stack([x_U, y_U, np.cross(x_U, y_U)], axis=1)
    T_C_U = make_T(R, centre - 0.04 * y_U - 0.019 * x_U)
    observer = InPlaneObserver(model, kin, T_C_U)
    assert np.linalg.norm(observer.max_displacement) > 5e-3
    tracker = BendTracker(observer, KalmanParams(displacement_sigma=0.2e-3))
    rng = np.random.default_rng(0)
    filtered, raw = [], []
    for k in range(120):
        t = k / 30
        s_true = 0.8 * min(t / 2.0, 1.0)
        estimate = tracker.update(int(t * 1e9), observer.displacement(s_true) + rng.normal(0, 0.2e-3, 2))
        if t > 2.5:  # holding still: the filter must beat the raw s
            filtered.append(estimate.s - s_true)
            raw.append(estimate.s_measured - s_true)
    assert np.sqrt(np.mean(np.square(filtered))) < 0.5 * np.sqrt(np.mean(np.square(raw)))
    assert estimate.s == pytest.approx(0.8, abs=0.04)
    assert 0 < estimate.variance < 1e-3
    tracker.update(int(5e9), np.array([np.nan, 0.0]))  # bad input: counted, only predicts
    assert tracker.rejected == 1
    with pytest.raises(ValueError, match="older"):
        tracker.update(int(1e9), np.zeros(2))

    # the bone lost mid-bend (s rising at 0.4/s): s is held, not carried away at that rate
    tracker = BendTracker(observer, KalmanParams(displacement_sigma=0.2e-3))
    for k in range(45):
        estimate = tracker.update(int(k / 30 * 1e9), observer.displacement(0.4 * k / 30))
    seen = estimate.s
    for k in range(45, 45 + 30 * 30):  # 30 s of frames without a valid displacement
        estimate = tracker.update(int(k / 30 * 1e9), np.array([np.nan, np.nan]))
    assert abs(estimate.s - seen) < 0.4 * KalmanParams().coast_s + 0.05, (seen, estimate.s)
    assert observer.s_table[0] <= estimate.s <= observer.s_table[-1]


def test_piecewise_model_is_continuous_at_its_knots() -> None:
    from spinemotion.fusion.kinematics import KinematicModel

    levels = ("L1", "L2", "L3")
    T0 = {lv: make_T(t=[0, 0, 0.04 * (2 - i)]) for i, lv in enumerate(levels)}
    mid = {
        lv: from_rotvec([0.05 * (2 - i), 0, 0], [0, 0.003 * (2 - i), 0]) @ T0[lv]
        for i, lv in enumerate(levels)
    }
    end = {
        lv: from_rotvec([0.12 * (2 - i), 0, 0], [0, 0.008 * (2 - i), 0]) @ T0[lv]
        for i, lv in enumerate(levels)
    }

    def segment(start, stop, span):
        kin = KinematicModel(
            direction="left_lateral",
            levels=levels,
            T_C_L0=start,
            pivots={lv: start[lv][:3, 3] for lv in levels},
            u=np.array([1.0, 0, 0]),
            v=np.array([0, 1.0, 0]),
            theta_max=0.0,
            d_max=0.0,
            attenuation={"L1": 1.0, "L2": 0.5, "L3": 0.0},
            s_max=span,
        )
        kin.residuals = {lv: stop[lv] @ np.linalg.inv(start[lv]) for lv in levels}
        return kin

    model = PiecewiseModel([0.0, 0.4, 1.0], [segment(T0, mid, 0.4), segment(mid, end, 0.6)])
    for lv in levels:
        np.testing.assert_allclose(model.poses(0.4 - 1e-9)[lv], mid[lv], atol=1e-6)
        np.testing.assert_allclose(model.poses(0.4)[lv], mid[lv], atol=1e-9)
        np.testing.assert_allclose(model.poses(1.0)[lv], end[lv], atol=1e-9)
    with pytest.raises(ConfigError, match="increasing knots"):
        PiecewiseModel([0.0, 0.0, 1.0], model.segments)


def test_instability_flags_a_slipped_segment() -> None:
    levels = ("L3", "L4", "L5")
    neutral = {lv: make_T(t=[0, 0, 0.035 * (2 - i)]) for i, lv in enumerate(levels)}
    tilt = (
        make_T(t=neutral["L4"][:3, 3])
        @ from_rotvec([0, np.radians(4.0), 0])
        @ make_T(t=-neutral["L4"][:3, 3])
    )
    slipped = {
        "L5": neutral["L5"],
        "L4": tilt @ neutral["L4"],  # L4 tilts 4 deg on L5
        "L3": tilt @ neutral["L3"] @ make_T(t=[0.005, 0, 0]),
    }  # L3 rides along, slipping 5 mm
    report = instability_report(neutral, {"flexion": slipped})
    segments = report["directions"]["flexion"]
    assert segments["L3-L4"]["sagittal_translation_mm"] == pytest.approx(5.0, abs=1e-6)
    assert segments["L3-L4"]["angulation_deg"] == pytest.approx(0.0, abs=1e-6)
    assert segments["L3-L4"]["flags"] == {"white_panjabi": True, "dynamic_radiograph": True}
    assert segments["L4-L5"]["flags"] == {"white_panjabi": False, "dynamic_radiograph": False}
    assert segments["L4-L5"]["angulation_deg"] == pytest.approx(4.0, abs=1e-6)
    assert report["flagged"] == ["flexion:L3-L4"]


def test_a_normal_bend_about_the_disc_is_no_translation_and_lateral_bends_are_not_flagged() -> None:
    """Measured at the disc, not the centroid: 12 deg about the joint moves L3's origin ~2 mm, no slip."""
    levels = ("L3", "L4", "L5")
    neutral = {lv: make_T(t=[0, 0, 0.035 * (2 - i)]) for i, lv in enumerate(levels)}
    disc = 0.5 * (neutral["L3"][:3, 3] + neutral["L4"][:3, 3])
    for direction, axis in (("flexion", [0, 1, 0]), ("left_lateral", [1, 0, 0])):
        bend = make_T(t=disc) @ from_rotvec(np.radians(12.0) * np.array(axis)) @ make_T(t=-disc)
        poses = {"L5": neutral["L5"], "L4": neutral["L4"], "L3": bend @ neutral["L3"]}
        segment = instability_report(neutral, {direction: poses})["directions"][direction]["L3-L4"]
        assert segment["translation_mm"] == pytest.approx(0.0, abs=1e-6)
        assert segment["angulation_deg"] == pytest.approx(12.0, abs=1e-6)
        assert segment["criteria_apply"] == (direction == "flexion")
        assert segment["flags"] == {"white_panjabi": False, "dynamic_radiograph": direction == "flexion"}


def test_body_cores_stack_along_the_spine_axis() -> None:
    """A fragment at a body's height (a pedicle, a thin body's waist) is no vertebra of its own: at
    1 mm the first threshold with five cores once gave L1 two and left L4 and L5 merged."""
    from scipy import ndimage

    from spinemotion.fusion.cbct_model import _stacked

    grid = np.zeros((20, 20, 100), dtype=np.int32)
    grid[2:12, 2:12, 0:40] = 1  # a body
    grid[15:18, 15:18, 10:20] = 2  # a fragment beside it
    grid[2:12, 2:12, 50:90] = 3  # the next body up
    grid[15:18, 15:18, 38:52] = 4  # a small piece between them is a level's worth of height: kept
    sizes = ndimage.sum_labels(np.ones_like(grid), grid, index=np.arange(1, 5))
    assert sorted(_stacked(grid, np.arange(1, 5), sizes, axis=2).tolist()) == [1, 3, 4]
