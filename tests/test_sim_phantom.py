"""Phantom: anatomy loading, procedural vertebrae, ground-truth bending, bone and media queries."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import trimesh

from spinemotion.errors import ConfigError
from spinemotion.geometry import inv, to_rotvec, transform_points
from spinemotion.mock_hw.phantom import (
    AIR,
    GELATIN,
    WATER,
    BendProfile,
    Phantom,
    PhantomParams,
    load_anatomy,
    procedural_anatomy,
)

REAL = Path(__file__).resolve().parents[1].parent / "shared" / "anatomy" / "lumbar-L1-L5"
DIRECTIONS = ("left_lateral", "right_lateral", "flexion")


@pytest.fixture(scope="module")
def anatomy():
    return procedural_anatomy()


@pytest.fixture(scope="module")
def phantom(anatomy):
    return Phantom(anatomy, seed=3)


@pytest.fixture(scope="module")
def nominal(anatomy):
    """No per-trial randomness, so the bend sizes are exactly the configured ones."""
    return Phantom(anatomy, PhantomParams(variation=0.0), seed=0)


def test_procedural_vertebrae_are_closed_and_lumbar_sized(anatomy):
    assert anatomy.levels == ("L1", "L2", "L3", "L4", "L5")
    for level in anatomy.levels:
        mesh = anatomy.meshes[level]
        assert mesh.is_watertight and mesh.volume > 0
        width_mm, depth_mm = mesh.extents[1] * 1e3, mesh.extents[0] * 1e3
        assert 60 < width_mm < 110 and 60 < depth_mm < 100, (level, mesh.extents)
        assert np.allclose(mesh.centroid, 0.0, atol=1e-6)  # stored in Lk: origin at the centroid
    z = [anatomy.T_P_L0[level][2, 3] for level in anatomy.levels]
    assert all(np.diff(z) < -0.03)  # superior to inferior, about a level apart


def test_procedural_seed_varies_the_patient():
    other = procedural_anatomy(("L3", "L4", "L5"), seed=5)  # three levels: the smallest spine allowed
    assert other.levels == ("L3", "L4", "L5")
    assert abs(other.meshes["L3"].volume - procedural_anatomy().meshes["L3"].volume) > 1e-7


def test_written_anatomy_loads_back_like_a_folder(anatomy, tmp_path):
    anatomy.write(tmp_path)
    loaded = load_anatomy(tmp_path)
    assert loaded.levels == anatomy.levels
    for level in anatomy.levels:
        assert np.allclose(loaded.T_P_L0[level], anatomy.T_P_L0[level], atol=1e-6)
    # four vertebrae (L2-L5) from files
    sub = tmp_path / "l2l5"
    sub.mkdir()
    for level in ("L2", "L3", "L4", "L5"):
        (sub / f"{level}.ply").write_bytes((tmp_path / f"{level}.ply").read_bytes())
    short = load_anatomy(sub)
    assert short.levels == ("L2", "L3", "L4", "L5")
    poses = Phantom(short, seed=1).pose_at("left_lateral", 1.0)
    assert np.allclose(poses["L5"], short.T_P_L0["L5"])
    assert not np.allclose(poses["L2"], short.T_P_L0["L2"])


@pytest.mark.skipif(not REAL.is_dir(), reason="shared anatomy not present")
def test_real_anatomy_loads_sorted_in_metres():
    real = load_anatomy(REAL)
    assert real.levels == ("L1", "L2", "L3", "L4", "L5")
    assert abs(real.T_P_L0["L1"][2, 3] - 0.17728) < 1e-3  # README: L1 centroid at z of about 177 mm
    assert all(real.meshes[level].is_watertight for level in real.levels)


def test_bad_anatomy_folders_raise_clear_errors(tmp_path):
    with pytest.raises(ConfigError, match="does not exist"):
        load_anatomy(tmp_path / "missing")
    with pytest.raises(ConfigError, match=r"at least three"):
        load_anatomy(tmp_path)
    for level in ("L1", "L2", "L3"):
        trimesh.creation.icosphere(radius=20.0).export(tmp_path / f"{level}.stl")
    (tmp_path / "L1.stl").write_bytes(b"solid nonsense\n")
    with pytest.raises(ConfigError, match=r"L1\.stl"):
        load_anatomy(tmp_path)
    box = trimesh.creation.box(extents=(0.04, 0.04, 0.03))  # metres, not mm
    box.export(tmp_path / "L1.stl")
    with pytest.raises(ConfigError, match="millimetres"):
        load_anatomy(tmp_path)
    open_mesh = trimesh.creation.icosphere(radius=20.0)
    open_mesh.update_faces(np.arange(len(open_mesh.faces)) > 3)
    open_mesh.export(tmp_path / "L1.stl")
    (tmp_path / "L1.stl").touch()
    with pytest.raises(ConfigError, match="closed"):
        load_anatomy(tmp_path)


def test_occupancy_volume_matches_the_mesh_volume(anatomy):
    # parity voxelisation vs trimesh's divergence-theorem volume: independent of each other
    for level, field in anatomy.fields().items():
        voxels = np.count_nonzero(field.sdf < 0) * field.spacing_m**3
        assert voxels == pytest.approx(anatomy.meshes[level].volume, rel=0.01)
        on_surface = np.abs(field.sample_linear(anatomy.meshes[level].vertices))
        assert np.percentile(on_surface, 99) < 0.1e-3 and on_surface.max() < 0.5e-3  # metres


def test_neighbouring_procedural_vertebrae_do_not_intersect(anatomy):
    fields = anatomy.fields()
    for upper, lower in zip(anatomy.levels[:-1], anatomy.levels[1:], strict=True):
        inside = np.argwhere(fields[upper].sdf < 0) * fields[upper].spacing_m + fields[upper].origin_m
        in_lower = inside + anatomy.T_P_L0[upper][:3, 3] - anatomy.T_P_L0[lower][:3, 3]
        assert not fields[lower].inside(in_lower.astype(np.float32)).any(), (upper, lower)


def test_bone_occupancy_at_ground_truth_positions(phantom, anatomy):
    for direction in ("neutral", *DIRECTIONS):
        poses = phantom.pose_at(direction, 1.0)
        motions = phantom.motions(poses)
        for level in anatomy.levels:
            # the vertebral body's centre (a vertebra's centroid can fall in its canal) moved by the GT pose
            centre = transform_points(motions[level], phantom.body_centres_P[level][None])
            d, which = phantom.signed_distance(centre, poses, return_level=True)
            assert d[0] < -0.005 and which[0] == anatomy.index(level), (direction, level, d)
        assert not phantom.occupancy(np.array([[phantom.surface_x_P + 0.002, 0.0, 0.1]]), poses)[0]
    bent = phantom.pose_at("left_lateral", 1.0)
    top = phantom.levels[0]
    neutral_centre = phantom.body_centres_P[top][None]
    assert phantom.signed_distance(neutral_centre, phantom.neutral())[0] < 0
    assert phantom.signed_distance(neutral_centre, bent)[0] > 0  # L1 has moved away from there


def _displacement(phantom, poses, level):
    vertices = phantom.anatomy.meshes[level].vertices
    neutral = transform_points(phantom.anatomy.T_P_L0[level], vertices)
    return float(np.mean(np.linalg.norm(transform_points(poses[level], vertices) - neutral, axis=1)))


@pytest.mark.parametrize("direction", DIRECTIONS)
def test_bending_keeps_the_bottom_fixed_and_moves_the_top_most(phantom, direction):
    poses = phantom.pose_at(direction, 1.0)
    moved = [_displacement(phantom, poses, level) for level in phantom.levels]
    assert moved[-1] == 0.0
    assert all(np.diff(moved) < 0), moved
    assert moved[0] > 0.010
    half = [_displacement(phantom, phantom.pose_at(direction, 0.5), level) for level in phantom.levels]
    assert 0.2 * moved[0] < half[0] < 0.8 * moved[0]


def test_bend_directions_and_sizes(nominal):
    top = nominal.levels[0]
    T0 = nominal.anatomy.T_P_L0[top]
    shift = {d: nominal.pose_at(d, 1.0)[top][:3, 3] - T0[:3, 3] for d in DIRECTIONS}
    assert shift["left_lateral"][1] > 0.01 and shift["right_lateral"][1] < -0.01  # +y_P is the left
    assert shift["flexion"][0] > 0.01  # towards anterior
    for direction, axis, maximum in (
        ("left_lateral", [-1, 0, 0], nominal.params.max_lateral_rad),
        ("flexion", [0, 1, 0], nominal.params.max_flexion_rad),
    ):
        rotvec = to_rotvec(nominal.pose_at(direction, 1.0)[top])
        assert float(rotvec @ np.array(axis)) == pytest.approx(maximum, rel=0.02)
    left, mirrored = nominal.pose_at("right_lateral", 0.7), nominal.pose_at("left_lateral", -0.7)
    assert all(np.allclose(left[lv], mirrored[lv]) for lv in nominal.levels)
    with pytest.raises(ConfigError):
        nominal.pose_at("twist", 1.0)
    with pytest.raises(ConfigError):
        nominal.pose_at("flexion", 1.5)


def test_joints_are_spherical_at_the_disc_centres(nominal):
    # both vertebrae of a joint carry its disc centre to the same place: a ball joint, not centroid pivots
    poses = nominal.pose_at("left_lateral", 1.0)
    motions = nominal.motions(poses)
    for j, pivot in enumerate(nominal.disc_centres_P):
        upper, lower = nominal.levels[j], nominal.levels[j + 1]
        assert np.allclose(
            motions[upper][:3, :3] @ pivot + motions[upper][:3, 3],
            motions[lower][:3, :3] @ pivot + motions[lower][:3, 3],
            atol=1e-9,
        )
    top = nominal.levels[0]
    centroid = nominal.anatomy.T_P_L0[top][:3, 3]
    assert np.linalg.norm(motions[top][:3, :3] @ centroid + motions[top][:3, 3] - centroid) > 0.01
    # lateral bending carries coupled axial rotation
    rotvec = to_rotvec(poses[top])
    assert abs(rotvec[2]) > math.radians(1.0)


def test_trials_are_seeded(anatomy):
    a, b, c = (Phantom(anatomy, seed=s).pose_at("flexion", 1.0) for s in (4, 4, 5))
    assert all(np.array_equal(a[lv], b[lv]) for lv in anatomy.levels)
    assert not np.allclose(a["L1"], c["L1"])


def test_continuous_profile(phantom):
    profile = BendProfile(direction="flexion", period_s=4.0, max_fraction=0.8)
    assert profile.fraction_at(0.0) == 0.0 and profile.fraction_at(2.0) == pytest.approx(0.8)
    assert 0.0 < profile.fraction_at(1.0) < 0.8
    at_peak = phantom.poses_at_time(2.0, profile)
    assert np.allclose(at_peak["L1"], phantom.pose_at("flexion", 0.8)["L1"])
    swing = BendProfile(direction="left_lateral", shape="swing", period_s=4.0)
    assert swing.fraction_at(3.0) == pytest.approx(-1.0)


def test_media_and_gelatin_surface(phantom):
    x_s = phantom.surface_x_P
    points = np.array(
        [
            [x_s - phantom.params.water_depth_m - 0.01, 0, 0.1],
            [x_s - 0.005, 0, 0.1],
            [x_s + 0.005, 0, 0.1],
            [x_s + 0.005, 1.0, 0.1],
        ]
    )
    assert list(phantom.medium(points)) == [AIR, WATER, GELATIN, WATER]
    centre_P = np.array(
        [
            x_s,
            0.5 * (phantom.block_min_P[1] + phantom.block_max_P[1]),
            0.5 * (phantom.block_min_P[2] + phantom.block_max_P[2]),
        ]
    )
    centre_R = transform_points(phantom.T_R_P, centre_P[None])[0]
    assert centre_R[2] == pytest.approx(phantom.params.surface_height_R_m)
    assert float(phantom.surface_height(centre_R[0], centre_R[1])) == pytest.approx(centre_R[2])
    assert np.isnan(phantom.surface_height(centre_R[0], centre_R[1] + 1.0))
    # the back faces up in R: the phantom's -x is the robot's +z
    assert np.allclose(phantom.T_R_P[:3, :3] @ [-1, 0, 0], [0, 0, 1])


def test_posterior_surface_points_are_visible_from_the_back(phantom):
    poses = phantom.pose_at("right_lateral", 1.0)
    everything = phantom.bone_surface_points(poses, "L3")["L3"]
    back = phantom.bone_surface_points(poses, "L3", posterior_only=True)["L3"]
    assert 0.05 * len(everything) < len(back) < 0.5 * len(everything)
    assert np.min(back[:, 0]) == pytest.approx(np.min(everything[:, 0]), abs=1e-9)  # the spinous tip
    for offset in (0.004, 0.008):
        above = back - np.array([offset, 0.0, 0.0])
        assert np.mean(phantom.signed_distance(above, poses) > 0) > 0.97
    T_L = inv(poses["L3"])
    on_surface = np.abs(phantom.fields()["L3"].sample_linear(transform_points(T_L, back)))
    assert np.percentile(on_surface, 99) < 0.1e-3
