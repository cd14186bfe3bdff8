"""Fuzzed CBCT volumes (NIfTI, gzipped NIfTI, NRRD): read_volume raises ConfigError naming the file,
or returns a 3D volume with a finite, non-singular affine in millimetres and finite voxels."""

from __future__ import annotations

import gzip

import nibabel as nib
import nrrd
import numpy as np
import pytest
from fuzzhelp import fuzz_settings, mutated, nasty_floats, run
from hypothesis import given
from hypothesis import strategies as st

from spinemotion import fuzzing
from spinemotion.errors import ConfigError
from spinemotion.fusion.cbct_model import read_volume

SEEDS = fuzzing.seeds("volume")


def _nifti(data: np.ndarray, affine: np.ndarray, units: str = "mm") -> bytes:
    """A NIfTI-1 file whose sform is `affine` as given (written into the header fields directly:
    nibabel's own writer decomposes it, which fails or hangs on the values a fuzzer picks)."""
    image = nib.Nifti1Image(data, np.eye(4))
    header = image.header
    header.set_xyzt_units(units)
    with np.errstate(all="ignore"):
        header["srow_x"], header["srow_y"], header["srow_z"] = affine[0], affine[1], affine[2]
    header["sform_code"], header["qform_code"] = 1, 0
    header.set_data_offset(352)
    return header.binaryblock + b"\0" * 4 + np.asarray(data).tobytes(order="F")


def _nrrd(tmp_path, data: np.ndarray, directions, origin, units=("mm", "mm", "mm"), space="RAS") -> bytes:
    path = tmp_path / "v.nrrd"
    header = {"space": space, "space directions": directions, "space origin": origin, "kinds": ["domain"] * 3}
    if units is not None:
        header["space units"] = list(units)
    nrrd.write(str(path), data, header)
    return path.read_bytes()


@fuzz_settings(150)
@given(st.integers(0, 2), st.binary(max_size=400))
def test_volume_random_bytes(kind: int, data: bytes) -> None:
    run("volume", bytes([kind]) + data)


@fuzz_settings(300)
@given(mutated(SEEDS, keep_prefix=1))
def test_volume_mutated_files(data: bytes) -> None:
    run("volume", data)


@fuzz_settings(150)
@given(st.lists(nasty_floats(), min_size=12, max_size=12),
       st.sampled_from(["mm", "meter", "micron", "unknown"]),
       st.sampled_from([(4, 3, 2), (4, 3), (4, 3, 2, 2), (1, 1, 1)]))
def test_nifti_any_affine_units_and_shape(values: list[float], units: str, shape: tuple[int, ...]) -> None:
    affine = np.eye(4)
    affine[:3] = np.asarray(values).reshape(3, 4)
    data = np.arange(np.prod(shape), dtype=np.float32).reshape(shape)
    run("volume", b"\0" + _nifti(data, affine, units))


@fuzz_settings(100)
@given(st.lists(nasty_floats(), min_size=3, max_size=3))
def test_nifti_any_voxel_values(values: list[float]) -> None:
    data = np.ones((3, 3, 3), np.float32)
    with np.errstate(all="ignore"):
        data.flat[:3] = np.asarray(values, dtype=np.float64).astype(np.float32)
    run("volume", b"\0" + _nifti(data, np.diag([0.5, 0.5, 0.5, 1.0])))


def _volume_file(tmp_path, name: str, content: bytes):
    path = tmp_path / name
    path.write_bytes(content)
    return path


def test_regression_nrrd_with_2d_directions(tmp_path) -> None:
    """Bug: a 2D NRRD (2x2 space directions) raised a numpy ValueError from the affine arithmetic."""
    path = tmp_path / "flat.nrrd"
    nrrd.write(str(path), np.zeros((4, 3), np.int16),
               {"space": "RAS", "space directions": [[0.5, 0], [0, 0.5]], "space origin": [0.0, 0.0]})
    with pytest.raises(ConfigError, match=r"flat\.nrrd.*3D"):
        read_volume(path)


def test_regression_volume_units(tmp_path) -> None:
    """Bug: NIfTI and NRRD units were ignored: a volume in metres read as 1000x too small."""
    data = np.zeros((4, 3, 2), np.int16)
    in_m = _volume_file(tmp_path, "m.nii", _nifti(data, np.diag([0.0005, 0.0005, 0.0005, 1.0]), "meter"))
    np.testing.assert_allclose(np.diag(read_volume(in_m)[1])[:3], 0.5)
    in_m = _volume_file(tmp_path, "m.nrrd", _nrrd(tmp_path, data, np.eye(3) * 0.0005, [0.0, 0.0, 0.0],
                                                    ("m", "m", "m")))
    np.testing.assert_allclose(np.diag(read_volume(in_m)[1])[:3], 0.5)
    odd = _volume_file(tmp_path, "odd.nrrd", _nrrd(tmp_path, data, np.eye(3), [0.0, 0.0, 0.0],
                                                     ("furlong", "mm", "mm")))
    with pytest.raises(ConfigError, match="space units"):
        read_volume(odd)
    unlabelled = _volume_file(tmp_path, "metres.nii", _nifti(data, np.diag([0.0005, 0.0005, 0.0005, 1.0]),
                                                             "unknown"))
    with pytest.raises(ConfigError, match="voxel spacing"):
        read_volume(unlabelled)


def test_regression_non_finite_volume(tmp_path) -> None:
    """Bug: NaN voxels and a NaN or singular affine passed into the model extraction."""
    data = np.ones((3, 3, 3), np.float32)
    data[1, 1, 1] = np.nan
    with pytest.raises(ConfigError, match="non-finite voxels"):
        read_volume(_volume_file(tmp_path, "nan.nii", _nifti(data, np.eye(4))))
    with pytest.raises(ConfigError, match="affine"):
        read_volume(_volume_file(tmp_path, "sing.nii", _nifti(np.ones((3, 3, 3), np.float32),
                                                              np.diag([1.0, 1.0, 0.0, 1.0]))))


def test_huge_volume_header_is_refused_before_reading(tmp_path) -> None:
    """A header claiming 30000^3 voxels is refused from the header, before any allocation."""
    image = nib.Nifti1Image(np.zeros((2, 2, 2), np.int16), np.eye(4))
    image.header.set_data_shape((30000, 30000, 30000))
    raw = image.header.binaryblock + b"\0" * 4 + b"\0" * 64
    with pytest.raises(ConfigError, match="voxels"):
        read_volume(_volume_file(tmp_path, "huge.nii", raw))
    with pytest.raises(ConfigError, match="voxels"):
        read_volume(_volume_file(tmp_path, "huge.nii.gz", gzip.compress(raw)))
