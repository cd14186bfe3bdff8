"""The paper's kinematic model, the spine model's frames, and the point-to-mesh metric."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh

from spinemotion.errors import ConfigError
from spinemotion.fusion.kinematics import KinematicModel, direction_axes, initial_model, linear_attenuation
from spinemotion.fusion.metrics import point_mesh_distance, surface_agreement
from spinemotion.fusion.spine_model import load_model, model_from_meshes_C, save_model
from spinemotion.geometry import axis_angle, inv, is_rigid, make_T


def box_spine(levels: int = 4) -> dict[str, trimesh.Trimesh]:
    """Stacked boxes, one per level, 40 mm apart along +z (C frame with +x anterior)."""
    meshes = {}
    for i in range(levels):
        box = trimesh.creation.box(extents=(0.03 + 0.002 * i, 0.05, 0.025))
        box.apply_translation([0.0, 0.0, 0.04 * (levels - 1 - i)])
        meshes[f"L{i + 2 if levels == 4 else i + 1}"] = box
    return meshes


def paper_model(theta: float = 0.2, d: float = 0.01) -> KinematicModel:
    levels = ("L1", "L2", "L3", "L4")
    T0 = {lv: make_T(t=[0.0, 0.0, 0.04 * (3 - i)]) for i, lv in enumerate(levels)}
    return KinematicModel(
        direction="left_lateral",
        levels=levels,
        T_C_L0=T0,
        pivots={lv: T0[lv][:3, 3] for lv in levels},
        u=np.array([-1.0, 0, 0]),
        v=np.array([0, 1.0, 0]),
        theta_max=theta,
        d_max=d,
        attenuation={"L1": 1.0, "L2": 0.6, "L3": 0.3, "L4": 0.0},
        s_max=2.0,
    )


def test_driver_transform_is_the_papers_equation() -> None:
    kin = paper_model()
    s = 1.3
    theta, d = s / kin.s_max * kin.theta_max, s / kin.s_max * kin.d_max
    p = kin.pivots["L1"]
    R = axis_angle(kin.u, theta)
    expected = make_T(t=d * kin.v) @ make_T(R, (np.eye(3) - R) @ p)
    np.testing.assert_allclose(kin.H("L1", s), expected, atol=1e-12)
    # the pivot does not move under the rotation; it moves by d v only
    np.testing.assert_allclose((kin.H("L1", s) @ np.append(p, 1))[:3], p + d * kin.v, atol=1e-12)


def test_descendants_are_attenuated_and_the_bottom_is_fixed() -> None:
    kin = paper_model()
    s = kin.s_max
    for level, a in kin.attenuation.items():
        D = kin.pose(level, s) @ inv(kin.T_C_L0[level])
        angle = (
            np.linalg.norm(trimesh.transformations.rotation_from_matrix(D)[0])
            and trimesh.transformations.rotation_from_matrix(D)[0]
        )
        assert abs(abs(angle) - a * kin.theta_max) < 1e-9
        centre_shift = np.linalg.norm(D[:3, :3] @ kin.pivots[level] + D[:3, 3] - kin.pivots[level])
        assert centre_shift == pytest.approx(a * kin.d_max, abs=1e-12)
    np.testing.assert_allclose(kin.pose("L4", 0.7), kin.T_C_L0["L4"], atol=1e-12)
    for level in kin.levels:  # s = 0 is the neutral pose
        np.testing.assert_allclose(kin.pose(level, 0.0), kin.T_C_L0[level], atol=1e-12)
    assert is_rigid(kin.pose("L2", -1.7))


def test_residual_reproduces_the_end_pose_and_scales_with_s() -> None:
    kin = paper_model()
    target = (
        make_T(axis_angle([0, 0, 1], 0.05), [0.001, -0.002, 0.0005])
        @ kin.H("L2", kin.s_max)
        @ kin.T_C_L0["L2"]
    )
    kin.residuals["L2"] = target @ inv(kin.H("L2", kin.s_max) @ kin.T_C_L0["L2"])
    np.testing.assert_allclose(kin.pose("L2", kin.s_max), target, atol=1e-10)
    np.testing.assert_allclose(kin.residual_at("L2", 0.0), np.eye(4), atol=1e-12)


def test_bad_parameters_are_refused_with_their_name() -> None:
    with pytest.raises(ConfigError, match="attenuation of L2"):
        paper_model().with_attenuation({"L1": 1.0, "L2": 1.5, "L3": 0.2, "L4": 0.0})
    with pytest.raises(ConfigError, match="axis u"):
        KinematicModel(
            direction="flexion",
            levels=("L1",),
            T_C_L0={"L1": np.eye(4)},
            pivots={"L1": np.zeros(3)},
            u=np.zeros(3),
            v=np.array([1.0, 0, 0]),
            theta_max=0.1,
            d_max=0.0,
            attenuation={"L1": 1.0},
        )


def test_model_frames_axes_and_round_trip(tmp_path) -> None:
    model = model_from_meshes_C(box_spine(), np.array([1.0, 0.0, 0.0]))
    assert model.levels == ("L2", "L3", "L4", "L5") and model.driver == "L2" and model.fixed == "L5"
    np.testing.assert_allclose(model.axes.superior, [0, 0, 1], atol=1e-9)
    np.testing.assert_allclose(model.axes.left, [0, 1, 0], atol=1e-9)
    for level in model.levels:  # box axes are the anatomical ones: frames are aligned
        np.testing.assert_allclose(model.T_C_L0[level][:3, :3], np.eye(3), atol=1e-6)
    save_model(model, tmp_path / "model")
    again = load_model(tmp_path / "model")
    assert again.levels == model.levels
    for level in model.levels:
        np.testing.assert_allclose(again.T_C_L0[level], model.T_C_L0[level], atol=1e-9)
        np.testing.assert_allclose(again.mesh_C(level).bounds, model.mesh_C(level).bounds, atol=1e-6)
    assert linear_attenuation(model.levels) == {"L2": 1.0, "L3": 2 / 3, "L4": 1 / 3, "L5": 0.0}


def test_initial_model_bends_towards_the_named_side() -> None:
    model = model_from_meshes_C(box_spine(), np.array([1.0, 0.0, 0.0]))
    for direction, towards in (
        ("left_lateral", model.axes.left),
        ("right_lateral", -model.axes.left),
        ("flexion", model.axes.anterior),
    ):
        kin = initial_model(model, direction, np.radians(20.0))
        u, _ = direction_axes(model, direction)
        assert np.linalg.norm(u) == pytest.approx(1.0)
        moved = kin.pose(model.driver, 1.0)[:3, 3] - model.centroid_C(model.driver)
        assert moved @ towards > 0.01, direction
        np.testing.assert_allclose(kin.pose(model.fixed, 1.0), model.T_C_L0[model.fixed])


def test_point_mesh_distance_is_exact_on_a_box() -> None:
    box = trimesh.creation.box(extents=(2.0, 2.0, 2.0)).subdivide()
    rng = np.random.default_rng(0)
    points = rng.uniform(-3, 3, (500, 3))
    outside = np.linalg.norm(np.maximum(np.abs(points) - 1.0, 0.0), axis=1)
    inside = np.all(np.abs(points) < 1.0, axis=1)
    expected = np.where(inside, 1.0 - np.max(np.abs(points), axis=1), outside)
    np.testing.assert_allclose(point_mesh_distance(points, box), expected, atol=1e-9)


def test_surface_agreement_ignores_the_unseen_side() -> None:
    sphere = trimesh.creation.icosphere(5, radius=0.02)
    samples, faces = trimesh.sample.sample_surface_even(sphere, 20000, seed=0)
    normals = sphere.face_normals[faces]
    view = np.array([1.0, 0.0, 0.0])
    seen = samples[samples[:, 0] < -0.01]  # the half facing a probe at -x
    good = surface_agreement(seen, samples, normals, view)
    assert good.chamfer < 0.5e-3 and good.hd95 < 2e-3  # the rim of the cut counts a little
    shifted = surface_agreement(seen + np.array([0.0, 0.0, 0.003]), samples, normals, view)
    assert shifted.chamfer > 2 * good.chamfer
