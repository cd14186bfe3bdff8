"""CBCT simulator: voxelises a phantom state into a Hounsfield-unit volume with its ground truth.

Bone comes from each vertebra's signed-distance grid resampled into the volume (scipy's
affine_transform), so partial volume follows the true surface (the fraction of bone in a voxel is a
ramp of the signed distance across one voxel); a cortical shell is brighter than the trabecular
core; gelatin, water and air fill the rest; then Gaussian blur (the system's resolution) and noise.

The volume frame C has RAS axes (x = patient right = -y_P, y = anterior = +x_P, z = superior = +z_P),
the frame the NIfTI and NRRD files' world coordinates are in (millimetres there, metres here). Its
origin is the isocentre, placed at the centre of the neutral bone; `T_C_O` ties it to the tracker.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from pydantic import BaseModel, ConfigDict, Field
from scipy import ndimage

from spinemotion.geometry import inv, make_T, transform_points
from spinemotion.mock_hw.phantom.phantom import Phantom

# C axes expressed in P (columns): RAS of the patient for the phantom frame's +x anterior, +z superior.
R_P_C = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])


def mock_T_O_R() -> np.ndarray:
    """The mock rig's true tracker pose T_O_R, the same one the tracker emulator reports from
    (`mock_hw.device_world.RigTruth`): one rig, one truth."""
    from spinemotion.mock_hw.device_world import RigTruth

    return RigTruth().T_O_R


class CbctParams(BaseModel):
    """Intensities (HU), resolution and noise of the simulated scan."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    spacing_m: float = Field(0.5e-3, gt=0.05e-3, le=5e-3)
    margin_m: float = Field(0.015, ge=0)  # field of view beyond the bone
    cortical_hu: float = 1200.0
    trabecular_hu: float = 450.0
    cortical_thickness_m: float = Field(1.2e-3, ge=0)
    gelatin_hu: float = 45.0
    water_hu: float = 0.0
    air_hu: float = -1000.0
    blur_fwhm_m: float = Field(0.8e-3, ge=0)  # system resolution
    noise_sigma_hu: float = Field(25.0, ge=0)
    seed: int = 0


@dataclass
class CbctVolume:
    """A simulated scan: HU and label volumes indexed [i, j, k] along C's x, y, z, plus ground truth."""

    hu: np.ndarray  # int16
    labels: np.ndarray  # uint8: 0 none, k = 1-based level index from the top
    levels: tuple[str, ...]
    spacing_m: float
    origin_m: np.ndarray  # C coordinates of voxel (0, 0, 0)'s centre
    T_C_P: np.ndarray
    T_C_O: np.ndarray
    T_C_L: dict[str, np.ndarray]  # ground-truth vertebra poses in C
    meshes_C: dict[str, object] = field(default_factory=dict)  # trimesh in C, metres
    metadata: dict = field(default_factory=dict)

    @property
    def affine_mm(self) -> np.ndarray:
        """Voxel index -> C millimetres, as in the NIfTI sform and NRRD space directions/origin."""
        A = np.diag([self.spacing_m * 1e3] * 3 + [1.0])
        A[:3, 3] = self.origin_m * 1e3
        return A

    def index_to_C(self, ijk: np.ndarray) -> np.ndarray:
        return self.origin_m + np.asarray(ijk, dtype=float) * self.spacing_m

    def C_to_index(self, points_C: np.ndarray) -> np.ndarray:
        return (np.asarray(points_C, dtype=float) - self.origin_m) / self.spacing_m

    def write(self, out_dir: str | Path) -> dict[str, Path]:
        """cbct.nii.gz, cbct.nrrd, labels.nii.gz, labels.nrrd, meshes/<level>.ply (mm in C), cbct.json."""
        import nibabel as nib
        import nrrd

        out = Path(out_dir)
        (out / "meshes").mkdir(parents=True, exist_ok=True)
        paths = {
            "nifti": out / "cbct.nii.gz",
            "nrrd": out / "cbct.nrrd",
            "labels_nifti": out / "labels.nii.gz",
            "labels_nrrd": out / "labels.nrrd",
            "json": out / "cbct.json",
        }
        for key, data in (("nifti", self.hu), ("labels_nifti", self.labels)):
            image = nib.Nifti1Image(data, self.affine_mm)
            image.header.set_xyzt_units("mm")
            image.set_sform(self.affine_mm, code=1)  # scanner-based anatomical coordinates: C
            image.set_qform(self.affine_mm, code=1)
            nib.save(image, paths[key])
        header = {
            "space": "right-anterior-superior",
            "space directions": self.affine_mm[:3, :3].tolist(),
            "space origin": self.affine_mm[:3, 3].tolist(),
            "kinds": ["domain"] * 3,
            "encoding": "gzip",
            "space units": ["mm", "mm", "mm"],
        }
        nrrd.write(str(paths["nrrd"]), self.hu, header, compression_level=1)
        nrrd.write(str(paths["labels_nrrd"]), self.labels, header, compression_level=1)
        for level, mesh in self.meshes_C.items():
            mesh_mm = mesh.copy()
            mesh_mm.apply_scale(1e3)
            path = out / "meshes" / f"{level}.ply"
            mesh_mm.export(path)
            paths[f"mesh_{level}"] = path
        paths["json"].write_text(json.dumps(self.describe(), indent=2) + "\n")
        return paths

    def describe(self) -> dict:
        return {
            "files": {
                "volume": "cbct.nii.gz",
                "volume_nrrd": "cbct.nrrd",
                "labels": "labels.nii.gz",
                "labels_nrrd": "labels.nrrd",
                "meshes": {lv: f"meshes/{lv}.ply" for lv in self.meshes_C},
            },
            "frame": "C: RAS (x patient right, y anterior, z superior); file world coordinates in mm",
            "shape": list(self.hu.shape),
            "levels": list(self.levels),
            "label_values": {lv: i + 1 for i, lv in enumerate(self.levels)},
            "spacing_mm": [self.spacing_m * 1e3] * 3,
            "spacing_m": [self.spacing_m] * 3,
            "origin_mm": (self.origin_m * 1e3).tolist(),
            "origin_m": self.origin_m.tolist(),
            "T_C_O": self.T_C_O.tolist(),
            "T_C_P": self.T_C_P.tolist(),
            "T_C_L": {lv: T.tolist() for lv, T in self.T_C_L.items()},
            **self.metadata,
        }


def simulate(
    phantom: Phantom,
    poses: dict[str, np.ndarray],
    spacing_m: float | None = None,
    params: CbctParams | None = None,
    T_O_P: np.ndarray | None = None,
    state: dict | None = None,
    with_meshes: bool = True,
) -> CbctVolume:
    """Scans the phantom in the given vertebra poses (T_P_Lk); `T_O_P` defaults to the mock rig's."""
    phantom.check_poses(poses)
    params = params or CbctParams()
    if spacing_m is not None:
        params = params.model_copy(update={"spacing_m": float(spacing_m)})
    h = params.spacing_m
    if T_O_P is None:
        T_O_P = mock_T_O_R() @ phantom.T_R_P
    # isocentre at the neutral bone's centre; the grid covers the bone in this pose and at neutral
    T_P_C = make_T(R_P_C, 0.5 * (phantom.bone_min_P + phantom.bone_max_P))
    T_C_P = inv(T_P_C)
    posed = {lv: phantom.anatomy.mesh_in_P(lv, poses[lv]) for lv in phantom.levels}
    above = phantom.bone_min_P.copy()
    above[0] = phantom.surface_x_P - 0.01 + params.margin_m  # show the gelatin top and 1 cm of water
    corners = [phantom.bone_min_P, phantom.bone_max_P, above] + [m.bounds for m in posed.values()]
    corners_C = transform_points(T_C_P, np.vstack(corners))
    lo = np.floor((corners_C.min(axis=0) - params.margin_m) / h) * h
    hi = corners_C.max(axis=0) + params.margin_m
    shape = tuple(int(n) for n in np.floor((hi - lo) / h) + 1)

    sdf, labels = _bone_sdf(phantom, poses, T_P_C, lo, h, shape)
    background = _background_hu(phantom, T_P_C, lo, h, shape, params)
    hu = _compose(sdf, background, h, params)
    rng = np.random.default_rng(params.seed)
    if params.noise_sigma_hu > 0:
        hu += rng.standard_normal(hu.shape, dtype=np.float32) * np.float32(params.noise_sigma_hu)
    hu = np.clip(np.rint(hu), -1024, 3071).astype(np.int16)

    meshes_C = {}
    if with_meshes:
        for lv, mesh in posed.items():
            mesh.apply_transform(T_C_P)
            meshes_C[lv] = mesh
    return CbctVolume(
        hu=hu,
        labels=labels,
        levels=phantom.levels,
        spacing_m=h,
        origin_m=lo,
        T_C_P=T_C_P,
        T_C_O=T_C_P @ inv(T_O_P),
        T_C_L={lv: T_C_P @ poses[lv] for lv in phantom.levels},
        meshes_C=meshes_C,
        metadata={
            "phantom": phantom.describe(),
            "state": state or {},
            "params": params.model_dump(),
            "T_O_P": np.asarray(T_O_P).tolist(),
        },
    )


def _bone_sdf(
    phantom: Phantom,
    poses: dict[str, np.ndarray],
    T_P_C: np.ndarray,
    origin_C: np.ndarray,
    h: float,
    shape: tuple[int, int, int],
) -> tuple[np.ndarray, np.ndarray]:
    """Union of the vertebrae's signed distances on the volume grid, and which vertebra is nearest."""
    far = np.float32(10 * h)
    sdf = np.full(shape, far, dtype=np.float32)
    labels = np.zeros(shape, dtype=np.uint8)
    for k, (level, fld) in enumerate(phantom.fields().items(), start=1):
        T_L_C = inv(poses[level]) @ T_P_C
        box_C = transform_points(inv(T_L_C), fld.corners_m)
        lo = np.clip(np.floor((box_C.min(axis=0) - origin_C) / h).astype(int), 0, shape)
        hi = np.clip(np.ceil((box_C.max(axis=0) - origin_C) / h).astype(int) + 1, 0, shape)
        if np.any(hi <= lo):
            continue
        # output index n (in the sub-block) -> field index: ((T_L_C @ p_C) - origin_L) / h_L
        start_C = origin_C + lo * h
        matrix = T_L_C[:3, :3] * (h / fld.spacing_m)
        offset = (T_L_C[:3, :3] @ start_C + T_L_C[:3, 3] - fld.origin_m) / fld.spacing_m
        block = ndimage.affine_transform(
            fld.sdf,
            matrix,
            offset=offset,
            output_shape=tuple(hi - lo),
            order=1,
            mode="constant",
            cval=float(far),
            prefilter=False,
        )
        region = (slice(lo[0], hi[0]), slice(lo[1], hi[1]), slice(lo[2], hi[2]))
        closer = block < sdf[region]
        sdf[region] = np.where(closer, block, sdf[region])
        labels[region] = np.where(closer & (block < 0), np.uint8(k), labels[region])
    return sdf, labels


def _ramp(signed: np.ndarray, h: float) -> np.ndarray:
    """Partial-volume fraction of a voxel of size h whose centre is `signed` inside a flat boundary."""
    return np.clip(0.5 + signed / h, 0.0, 1.0).astype(np.float32)


def _background_hu(
    phantom: Phantom,
    T_P_C: np.ndarray,
    origin_C: np.ndarray,
    h: float,
    shape: tuple[int, int, int],
    params: CbctParams,
) -> np.ndarray:
    """Gelatin, water and air with partial volume at the block's faces, built by broadcasting.

    C's axes are a permutation of P's (R_P_C), so each P coordinate varies along one volume axis.
    """
    axes_C = [origin_C[i] + h * np.arange(shape[i]) for i in range(3)]
    # P coordinates along each volume axis: x_P = y_C + t_x, y_P = -x_C + t_y, z_P = z_C + t_z
    t = T_P_C[:3, 3]
    y_P = (-axes_C[0] + t[1])[:, None, None]
    x_P = (axes_C[1] + t[0])[None, :, None]
    z_P = (axes_C[2] + t[2])[None, None, :]
    lo, hi = phantom.block_min_P, phantom.block_max_P
    surface = phantom.surface_x(y_P, 0.0)
    gel = (
        _ramp(x_P - surface, h)
        * _ramp(hi[0] - x_P, h)
        * _ramp(y_P - lo[1], h)
        * _ramp(hi[1] - y_P, h)
        * _ramp(z_P - lo[2], h)
        * _ramp(hi[2] - z_P, h)
    )
    water = _ramp(x_P - phantom.water_x_P, h)
    hu = np.float32(params.air_hu) + np.float32(params.water_hu - params.air_hu) * water
    hu = hu + np.float32(params.gelatin_hu - params.water_hu) * gel
    return np.broadcast_to(hu, shape)


def _compose(sdf: np.ndarray, background: np.ndarray, h: float, params: CbctParams) -> np.ndarray:
    bone = _ramp(-sdf, h)
    cortex = _ramp(sdf + params.cortical_thickness_m, h)  # 1 within the shell, 0 in the core
    bone_hu = (
        np.float32(params.trabecular_hu) + np.float32(params.cortical_hu - params.trabecular_hu) * cortex
    )
    hu = background + bone * (bone_hu - background)
    if params.blur_fwhm_m > 0:
        sigma = params.blur_fwhm_m / (2.0 * math.sqrt(2.0 * math.log(2.0))) / h
        hu = ndimage.gaussian_filter(hu, sigma=sigma, mode="nearest", truncate=3.0)
    return hu.astype(np.float32, copy=False)
