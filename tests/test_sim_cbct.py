"""CBCT simulator: files that medical-imaging readers understand, with the geometry they claim."""

from __future__ import annotations

import json

import nibabel as nib
import nrrd
import numpy as np
import pytest
import trimesh

from spinemotion.geometry import inv, is_rigid, transform_points
from spinemotion.mock_hw import cbct
from spinemotion.mock_hw.phantom import Phantom, procedural_anatomy

SPACING = 1.0e-3  # coarse for test speed; the bench runs 0.5 mm


@pytest.fixture(scope="module")
def scan(tmp_path_factory):
    phantom = Phantom(procedural_anatomy(), seed=2)
    poses = phantom.pose_at("flexion", 1.0)
    volume = cbct.simulate(phantom, poses, spacing_m=SPACING, state={"direction": "flexion", "fraction": 1.0})
    out = tmp_path_factory.mktemp("cbct")
    return phantom, poses, volume, volume.write(out)


def test_nifti_round_trip_keeps_spacing_origin_and_data(scan):
    _, _, volume, paths = scan
    image = nib.load(paths["nifti"])
    assert image.header.get_zooms() == pytest.approx((1.0, 1.0, 1.0))
    assert np.allclose(image.affine, volume.affine_mm)
    assert np.allclose(image.affine[:3, 3], volume.origin_m * 1e3)
    assert image.header.get_xyzt_units()[0] == "mm"
    assert np.array_equal(np.asarray(image.dataobj), volume.hu)
    labels = nib.load(paths["labels_nifti"])
    assert np.allclose(labels.affine, image.affine)
    assert np.array_equal(np.asarray(labels.dataobj), volume.labels)


def test_nrrd_header_says_the_same(scan):
    _, _, volume, paths = scan
    data, header = nrrd.read(str(paths["nrrd"]))
    assert header["space"] == "right-anterior-superior"
    assert np.allclose(header["space origin"], volume.origin_m * 1e3)
    assert np.allclose(header["space directions"], np.eye(3) * SPACING * 1e3)
    assert np.array_equal(data, volume.hu)


def test_bone_sits_where_the_ground_truth_puts_it(scan):
    phantom, poses, volume, _ = scan
    motions = phantom.motions(poses)
    for k, level in enumerate(phantom.levels, start=1):
        centre_P = transform_points(motions[level], phantom.body_centres_P[level][None])
        ijk = tuple(np.rint(volume.C_to_index(transform_points(volume.T_C_P, centre_P))[0]).astype(int))
        assert volume.labels[ijk] == k
        assert 300 < volume.hu[ijk] < 1500
    # labelled volume is the bone volume of the meshes (partial volume aside)
    expected = sum(phantom.anatomy.meshes[lv].volume for lv in phantom.levels)
    assert np.count_nonzero(volume.labels) * SPACING**3 == pytest.approx(expected, rel=0.03)


def test_intensities_of_gelatin_and_water(scan):
    phantom, _, volume, _ = scan
    p = cbct.CbctParams()
    gel_P = np.array(
        [[phantom.surface_x_P + 0.004, phantom.bone_max_P[1] + 0.01, phantom.bone_min_P[2] + 0.02]]
    )
    water_P = gel_P - np.array([[0.010, 0.0, 0.0]])  # 6 mm above the gelatin
    for point, expected in ((gel_P, p.gelatin_hu), (water_P, p.water_hu)):
        ijk = np.rint(volume.C_to_index(transform_points(volume.T_C_P, point))[0]).astype(int)
        patch = volume.hu[tuple(slice(i - 2, i + 3) for i in ijk)].astype(float)
        assert patch.mean() == pytest.approx(expected, abs=15.0)
        assert 10 < patch.std() < 50  # the configured noise (25 HU), less the blur's smoothing


def test_json_meshes_and_the_tracker_pose(scan):
    phantom, poses, volume, paths = scan
    meta = json.loads(paths["json"].read_text())
    assert meta["spacing_mm"] == [1.0, 1.0, 1.0] and meta["spacing_m"] == [SPACING] * 3
    assert np.allclose(meta["origin_mm"], np.array(meta["origin_m"]) * 1e3)
    T_C_O = np.array(meta["T_C_O"])
    T_O_P = np.array(meta["T_O_P"])
    assert is_rigid(T_C_O) and np.allclose(T_C_O @ T_O_P, volume.T_C_P)
    assert np.allclose(T_O_P, cbct.mock_T_O_R() @ phantom.T_R_P)
    assert meta["state"] == {"direction": "flexion", "fraction": 1.0}
    level = phantom.levels[0]
    mesh_mm = trimesh.load(paths[f"mesh_{level}"], process=False)
    expected_mm = transform_points(volume.T_C_P @ poses[level], phantom.anatomy.meshes[level].vertices) * 1e3
    assert np.allclose(mesh_mm.vertices, expected_mm, atol=1e-3)
    assert np.allclose(np.array(meta["T_C_L"][level]), volume.T_C_P @ poses[level])
    # the scene point seen by the tracker maps into the volume where the bone is
    centre_O = transform_points(T_O_P, phantom.body_centres_P[phantom.levels[-1]][None])
    ijk = np.rint(volume.C_to_index(transform_points(T_C_O, centre_O))[0]).astype(int)
    assert volume.labels[tuple(ijk)] == len(phantom.levels)
    assert np.allclose(inv(T_C_O) @ volume.T_C_P, T_O_P)
