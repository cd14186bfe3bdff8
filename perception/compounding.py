"""3D compounding of segmented frames: a labelled bone point cloud and a voxel volume, in C.

Every pixel p = (col, row) of a frame lies at U = (col * sx, row * sy, 0) and maps into the CBCT frame
through the calibration chain at the frame's own stamp (DESIGN.md):

    T_C_U(t) = T_C_O @ T_O_R @ T_R_F(q(t - latency)) @ T_F_U

with T_R_F interpolated between robot states (SLERP). The cloud keeps every bone pixel with its
vertebra label (what fusion's ICP consumes); the volume inserts every pixel into its nearest voxel
and combines by MEAN or MAX, with optional hole filling, as PLUS's volume reconstructor does.
All of it is array arithmetic over all pixels of a block of frames at once; no loop per pixel.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

from spinemotion.errors import SpinemotionError
from spinemotion.geometry import PoseBuffer, make_T

PLY_UNITS_MM = 1000.0  # PLY has no units; the project's mesh files are in mm (DESIGN.md), so is the cloud


class CompoundingError(SpinemotionError):
    """Frames, masks and poses that do not fit together, or a file that cannot be written."""


@dataclass(frozen=True)
class CalibrationChain:
    """The fixed transforms of the chain and the frame grabber's latency relative to the robot."""

    T_C_O: np.ndarray = field(default_factory=lambda: np.eye(4))
    T_O_R: np.ndarray = field(default_factory=lambda: np.eye(4))
    T_F_U: np.ndarray = field(default_factory=lambda: np.eye(4))
    latency_s: float = 0.0

    def T_C_U(self, T_R_F: np.ndarray) -> np.ndarray:
        return self.T_C_O @ self.T_O_R @ T_R_F @ self.T_F_U


def frame_poses(stamps_ns: Sequence[int], flange: PoseBuffer, chain: CalibrationChain) -> np.ndarray:
    """T_C_U of every frame, the flange pose interpolated at (frame stamp - latency)."""
    shift = round(chain.latency_s * 1e9)
    try:
        return np.array([chain.T_C_U(flange.lookup(int(s) - shift)) for s in stamps_ns]).reshape(-1, 4, 4)
    except LookupError as err:
        raise CompoundingError(f"no robot pose for a frame: {err}") from err


@dataclass
class LabelledCloud:
    """Bone surface points in C (metres) with their vertebra label (1-based; 255 unassigned)."""

    points_m: np.ndarray  # (N, 3) float64
    labels: np.ndarray  # (N,) uint8
    frame_index: np.ndarray | None = None  # (N,) int32: which frame each point came from

    def __len__(self) -> int:
        return len(self.points_m)

    def select(self, keep: np.ndarray) -> LabelledCloud:
        fi = None if self.frame_index is None else self.frame_index[keep]
        return LabelledCloud(self.points_m[keep], self.labels[keep], fi)

    def level(self, index: int) -> np.ndarray:
        """Points of one vertebra (1-based index from the top)."""
        return self.points_m[self.labels == index]


def pixel_grid_U(shape: tuple[int, int], spacing_m: tuple[float, float]) -> np.ndarray:
    """(H*W, 4) homogeneous positions of all pixels of a frame in U."""
    h, w = shape
    rows, cols = np.mgrid[0:h, 0:w]
    return np.stack(
        [cols.ravel() * spacing_m[0], rows.ravel() * spacing_m[1], np.zeros(h * w), np.ones(h * w)], axis=1
    )


def _check(masks: np.ndarray, poses: np.ndarray) -> None:
    if masks.ndim != 3:
        raise CompoundingError(f"masks: expected (frames, H, W), got shape {masks.shape}")
    if poses.shape != (len(masks), 4, 4):
        raise CompoundingError(
            f"poses: expected ({len(masks)}, 4, 4) for {len(masks)} frames, got {poses.shape}"
        )


def compound(
    frames: np.ndarray | None,
    masks: np.ndarray,
    poses: np.ndarray,
    spacing_m: tuple[float, float],
    outlier_neighbours: int = 8,
    outlier_std: float | None = 2.5,
    surface_only: bool = True,
) -> LabelledCloud:
    """Labelled point cloud in C of the segmented bone of every frame.

    `masks` are label images (0 background, k vertebra, 255 unassigned; any non-zero pixel is bone),
    `poses` the T_C_U of each frame. With `surface_only`, each scan line (column) contributes its
    first bone pixel only: ultrasound sees the first bone surface along a beam, and a segmented band
    is a few pixels thick, so its deeper pixels would sit inside the bone. `frames` (the B-mode
    images) are accepted for symmetry with the volume and not needed here. Statistical outlier
    removal runs when `outlier_std` is set.
    """
    masks, poses = np.asarray(masks), np.asarray(poses, dtype=float)
    _check(masks, poses)
    if surface_only:
        bone = masks > 0
        first = np.argmax(bone, axis=1)                           # (frames, columns)
        f_idx, cols = np.nonzero(bone.any(axis=1))
        rows = first[f_idx, cols]
    else:
        f_idx, rows, cols = np.nonzero(masks)
    points_U = np.stack([cols * spacing_m[0], rows * spacing_m[1], np.zeros(len(rows))], axis=1)
    R, t = poses[f_idx, :3, :3], poses[f_idx, :3, 3]
    points_C = np.einsum("nij,nj->ni", R, points_U) + t
    cloud = LabelledCloud(points_C, masks[f_idx, rows, cols].astype(np.uint8), f_idx.astype(np.int32))
    if outlier_std is not None and len(cloud) > outlier_neighbours + 1:
        cloud = cloud.select(statistical_inliers(cloud.points_m, outlier_neighbours, outlier_std))
    return cloud


def statistical_inliers(points: np.ndarray, neighbours: int = 8, std_ratio: float = 2.5) -> np.ndarray:
    """Keeps points whose mean distance to their k nearest neighbours is within mean + n std (PCL's
    StatisticalOutlierRemoval): isolated spurious echoes far from the surface go."""
    if len(points) <= neighbours:
        return np.ones(len(points), dtype=bool)
    dist, _ = cKDTree(points).query(points, k=neighbours + 1)
    mean = dist[:, 1:].mean(axis=1)
    return mean <= mean.mean() + std_ratio * mean.std()


# --- voxel volume ------------------------------------------------------------------------------------


@dataclass
class Volume:
    """A voxel grid aligned with C: voxel (i, j, k) sits at origin_m + (i, j, k) * voxel_m."""

    data: np.ndarray  # (nx, ny, nz) float32
    filled: np.ndarray  # (nx, ny, nz) bool: a pixel landed there (or a hole was filled)
    origin_m: np.ndarray  # (3,)
    voxel_m: float

    @property
    def T_C_V(self) -> np.ndarray:
        """Voxel indices to C (metres)."""
        return make_T(np.eye(3) * self.voxel_m, self.origin_m)


def volume_bounds(
    shape: tuple[int, int], spacing_m: tuple[float, float], poses: np.ndarray, margin_m: float = 1e-3
) -> tuple[np.ndarray, np.ndarray]:
    h, w = shape
    corners = np.array(
        [
            [0, 0, 0, 1],
            [(w - 1) * spacing_m[0], 0, 0, 1],
            [0, (h - 1) * spacing_m[1], 0, 1],
            [(w - 1) * spacing_m[0], (h - 1) * spacing_m[1], 0, 1],
        ],
        dtype=float,
    )
    pts = np.einsum("nij,cj->nci", poses[:, :3], corners).reshape(-1, 3)
    return pts.min(axis=0) - margin_m, pts.max(axis=0) + margin_m


def compound_volume(
    images: np.ndarray,
    poses: np.ndarray,
    spacing_m: tuple[float, float],
    voxel_m: float = 0.5e-3,
    mode: Literal["mean", "max"] = "max",
    fill_holes: bool = True,
    block_frames: int = 16,
    max_voxels: int = 200_000_000,
) -> Volume:
    """Pixel-nearest-neighbour insertion of every pixel of `images` (frames or masks) into a grid."""
    images, poses = np.asarray(images), np.asarray(poses, dtype=float)
    _check(images, poses)
    lo, hi = volume_bounds(images.shape[1:], spacing_m, poses)
    dims = np.ceil((hi - lo) / voxel_m).astype(int) + 1
    if int(np.prod(dims)) > max_voxels:
        raise CompoundingError(
            f"volume of {dims.tolist()} voxels at {voxel_m * 1e3:g} mm exceeds {max_voxels}; "
            "use a larger voxel size"
        )
    n_vox = int(np.prod(dims))
    total = np.zeros(n_vox, np.float64)
    count = np.zeros(n_vox, np.int64)
    grid = pixel_grid_U(images.shape[1:], spacing_m)
    for start in range(0, len(images), block_frames):
        block = slice(start, start + block_frames)
        pts = np.einsum("nij,pj->npi", poses[block, :3], grid).reshape(-1, 3)
        idx = np.rint((pts - lo) / voxel_m).astype(np.int64)
        flat = np.ravel_multi_index(idx.T, dims, mode="clip")
        values = images[block].reshape(-1).astype(np.float64)
        count += np.bincount(flat, minlength=n_vox)
        if mode == "mean":
            total += np.bincount(flat, weights=values, minlength=n_vox)
        else:
            np.maximum.at(total, flat, values)
    filled = count > 0
    data = np.where(filled, total / np.maximum(count, 1), 0.0) if mode == "mean" else total
    vol = Volume(data.reshape(dims).astype(np.float32), filled.reshape(dims), lo, float(voxel_m))
    if fill_holes:
        fill_volume_holes(vol)
    return vol


def fill_volume_holes(vol: Volume, kernel: int = 3, min_ratio: float = 0.25) -> int:
    """Fills empty voxels that have enough filled neighbours with their mean (PLUS's hole filling with
    a uniform kernel); returns how many were filled. Large unscanned regions stay empty."""
    weight = ndimage.uniform_filter(vol.filled.astype(np.float32), size=kernel, mode="constant")
    summed = ndimage.uniform_filter(
        np.where(vol.filled, vol.data, 0.0).astype(np.float32), size=kernel, mode="constant"
    )
    holes = ~vol.filled & (weight >= min_ratio)
    vol.data[holes] = summed[holes] / weight[holes]
    vol.filled |= holes
    return int(holes.sum())


# --- files ---------------------------------------------------------------------------------------

_PLY_DTYPE = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("label", "u1")])


def write_ply(cloud: LabelledCloud, path: Path) -> Path:
    """Binary PLY with x, y, z in millimetres and a per-point `label` (uchar).

    Written by hand: trimesh's point-cloud export keeps no custom per-vertex properties.
    """
    path = Path(path)
    rec = np.empty(len(cloud), _PLY_DTYPE)
    mm = cloud.points_m * PLY_UNITS_MM
    rec["x"], rec["y"], rec["z"], rec["label"] = mm[:, 0], mm[:, 1], mm[:, 2], cloud.labels
    header = (
        "ply\nformat binary_little_endian 1.0\ncomment spinemotion bone cloud, frame C, units mm\n"
        f"element vertex {len(cloud)}\nproperty float x\nproperty float y\nproperty float z\n"
        "property uchar label\nend_header\n"
    )
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        with path.open("wb") as out:
            out.write(header.encode("ascii"))
            out.write(rec.tobytes())
    except OSError as err:
        raise CompoundingError(f"{path}: cannot write PLY: {err}") from err
    return path


def read_ply(path: Path) -> LabelledCloud:
    """Reads back a cloud written by write_ply (trimesh reads it too, without labels)."""
    data = Path(path).read_bytes()
    end = data.find(b"end_header\n")
    if not data.startswith(b"ply\n") or end < 0 or b"property uchar label" not in data[:end]:
        raise CompoundingError(f"{path}: not a spinemotion labelled PLY")
    rec = np.frombuffer(data[end + len(b"end_header\n") :], _PLY_DTYPE)
    points = np.stack([rec["x"], rec["y"], rec["z"]], axis=1).astype(float) / PLY_UNITS_MM
    return LabelledCloud(points, rec["label"].copy())


def write_nrrd(vol: Volume, path: Path) -> Path:
    """NRRD volume, spacing and origin in mm (the format's convention), axes those of C."""
    import nrrd

    voxel_mm = vol.voxel_m * 1e3
    header = {
        "space dimension": 3,
        "space directions": np.eye(3) * voxel_mm,
        "space origin": vol.origin_m * 1e3,
        "space units": ["mm", "mm", "mm"],
        "kinds": ["domain"] * 3,
    }
    try:
        nrrd.write(str(path), vol.data, header, compression_level=1)
    except OSError as err:
        raise CompoundingError(f"{path}: cannot write NRRD: {err}") from err
    return Path(path)


def write_nifti(vol: Volume, path: Path) -> Path:
    """NIfTI volume; the affine maps voxel indices to C in mm."""
    import nibabel as nib

    affine = vol.T_C_V.copy()
    affine[:3] *= 1e3
    image = nib.Nifti1Image(vol.data, affine)
    image.header.set_xyzt_units("mm", "sec")
    try:
        nib.save(image, str(path))
    except OSError as err:
        raise CompoundingError(f"{path}: cannot write NIfTI: {err}") from err
    return Path(path)
