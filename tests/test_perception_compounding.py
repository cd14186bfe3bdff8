"""Compounding: pixels through T_C_U at each frame's stamp into a labelled cloud and a voxel volume."""

from __future__ import annotations

import nibabel as nib
import nrrd
import numpy as np
import pytest

from spinemotion.geometry import PoseBuffer, from_rotvec, inv, make_T, transform_points
from spinemotion.perception.compounding import (
    CalibrationChain,
    CompoundingError,
    compound,
    compound_volume,
    fill_volume_holes,
    frame_poses,
    read_ply,
    statistical_inliers,
    write_nifti,
    write_nrrd,
    write_ply,
)

SPACING = (0.2e-3, 0.3e-3)


def sweep_masks(n: int, shape=(40, 30), row: int = 20) -> np.ndarray:
    masks = np.zeros((n, *shape), np.uint8)
    masks[:, row, 5:25] = 1
    masks[:, row, 15:25] = 2
    return masks


def test_points_land_where_the_chain_puts_them_with_interpolation_and_latency():
    rng = np.random.default_rng(3)
    chain = CalibrationChain(
        T_C_O=from_rotvec(rng.normal(0, 0.3, 3), [0.1, 0.2, 0.3]),
        T_O_R=from_rotvec(rng.normal(0, 0.3, 3), [-0.5, 0.1, 0.0]),
        T_F_U=from_rotvec(rng.normal(0, 0.3, 3), [0.0, 0.01, 0.15]),
        latency_s=0.004,
    )
    flange = PoseBuffer()
    for i in range(11):  # the flange slides 1 cm/s along x and turns slowly: 10 Hz robot samples
        flange.add(i * 100_000_000, from_rotvec([0, 0, 0.05 * i], [0.5 + 0.001 * i, 0.0, 0.3]))
    stamps = np.arange(5, 9) * 100_000_000 + 37_000_000
    poses = frame_poses(stamps, flange, chain)
    masks = sweep_masks(len(stamps))
    cloud = compound(None, masks, poses, SPACING, outlier_std=None)
    assert len(cloud) == int((masks > 0).sum())
    # every point, taken back through the true chain at (stamp - latency), lies on its pixel
    for k, stamp in enumerate(stamps):
        T_R_F = flange.lookup(int(stamp) - 4_000_000)
        T_U_C = inv(chain.T_C_O @ chain.T_O_R @ T_R_F @ chain.T_F_U)
        pts_U = transform_points(T_U_C, cloud.points_m[cloud.frame_index == k])
        assert np.allclose(pts_U[:, 2], 0.0, atol=1e-9)
        assert np.allclose(pts_U[:, 1], 20 * SPACING[1], atol=1e-9)
    assert set(np.unique(cloud.labels)) == {1, 2}
    assert (cloud.labels == 2).sum() == 10 * len(stamps)


def test_frames_outside_the_robot_poses_are_an_error_not_a_guess():
    flange = PoseBuffer()
    flange.add(0, np.eye(4))
    flange.add(1_000_000, np.eye(4))
    with pytest.raises(CompoundingError, match="no robot pose"):
        frame_poses([5_000_000_000], flange, CalibrationChain())


def test_mismatched_inputs_are_named():
    with pytest.raises(CompoundingError, match="poses"):
        compound(None, sweep_masks(3), np.tile(np.eye(4), (2, 1, 1)), SPACING)


def test_statistical_outlier_removal_drops_isolated_points():
    rng = np.random.default_rng(0)
    surface = np.column_stack([rng.uniform(0, 0.02, 2000), rng.uniform(0, 0.02, 2000), np.zeros(2000)])
    outliers = rng.uniform(-0.02, 0.04, (20, 3)) + np.array([0, 0, 0.01])
    keep = statistical_inliers(np.vstack([surface, outliers]), neighbours=8, std_ratio=2.0)
    assert keep[:2000].mean() > 0.97
    assert keep[2000:].mean() < 0.2


def test_volume_mean_max_and_hole_filling():
    # two frames at the same place: MEAN averages them, MAX keeps the brighter
    images = np.stack([np.full((10, 10), 100, np.uint8), np.full((10, 10), 200, np.uint8)])
    poses = np.tile(np.eye(4), (2, 1, 1))
    spacing = (1e-3, 1e-3)
    mean = compound_volume(images, poses, spacing, voxel_m=1e-3, mode="mean", fill_holes=False)
    top = compound_volume(images, poses, spacing, voxel_m=1e-3, mode="max", fill_holes=False)
    assert np.allclose(mean.data[mean.filled], 150.0)
    assert np.allclose(top.data[top.filled], 200.0)
    assert mean.filled.sum() == 100
    # a frame-wide hole of one voxel between two planes is filled; the far empty space is not
    stack = np.stack([np.full((10, 10), 80, np.uint8)] * 2)
    apart = np.stack([np.eye(4), make_T(t=[0, 0, 2e-3])])
    vol = compound_volume(stack, apart, spacing, voxel_m=1e-3, mode="mean", fill_holes=False)
    assert vol.data.shape[2] >= 3 and not vol.filled[:, :, vol.data.shape[2] // 2].any()
    filled = fill_volume_holes(vol)
    assert filled > 0 and np.allclose(vol.data[vol.filled], 80.0, atol=1e-4)


def test_ply_nrrd_nifti_round_trip(tmp_path):
    masks = sweep_masks(3)
    poses = np.stack([make_T(t=[0, 0, 1e-3 * i]) for i in range(3)])
    cloud = compound(None, masks, poses, SPACING, outlier_std=None)
    back = read_ply(write_ply(cloud, tmp_path / "cloud.ply"))
    assert np.allclose(back.points_m, cloud.points_m, atol=1e-7) and np.array_equal(back.labels, cloud.labels)
    import trimesh

    assert len(trimesh.load(tmp_path / "cloud.ply").vertices) == len(cloud)  # a standard PLY too
    vol = compound_volume(masks * 100, poses, SPACING, voxel_m=0.5e-3)
    data, header = nrrd.read(str(write_nrrd(vol, tmp_path / "v.nrrd")))
    assert data.shape == vol.data.shape
    assert np.allclose(np.diag(header["space directions"]), 0.5)  # mm, as the format expects
    nii = nib.load(str(write_nifti(vol, tmp_path / "v.nii.gz")))
    assert np.allclose(nii.affine[:3, 3], vol.origin_m * 1e3)
    assert np.allclose(np.diag(nii.affine)[:3], 0.5)


def test_volume_too_large_is_refused_with_the_size():
    poses = np.stack([np.eye(4), make_T(t=[10.0, 10.0, 10.0])])
    with pytest.raises(CompoundingError, match="voxels"):
        compound_volume(np.zeros((2, 4, 4), np.uint8), poses, (1e-3, 1e-3), voxel_m=1e-4)


def test_a_thick_band_gives_one_surface_point_per_scan_line():
    masks = np.zeros((2, 30, 20), np.uint8)
    masks[:, 10:14, 3:17] = 1  # a 4-row band: the top row is the bone surface the beam met
    poses = np.tile(np.eye(4), (2, 1, 1))
    surface = compound(None, masks, poses, (1e-3, 1e-3), outlier_std=None)
    assert len(surface) == 2 * 14 and np.allclose(surface.points_m[:, 1], 10e-3)
    every = compound(None, masks, poses, (1e-3, 1e-3), outlier_std=None, surface_only=False)
    assert len(every) == 2 * 14 * 4
