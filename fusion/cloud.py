"""The labelled bone-surface cloud that registration consumes, and its file formats.

Points are in the CBCT frame C, metres, with a per-point label: the 1-based vertebra index from the
top (as in `BoneMask`), 0 or 255 for bone not assigned to a vertebra. Files: PLY (vertices in mm, an
optional integer vertex property `label`), or NPZ (`points_m` or `points_mm`, optional `labels`).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from spinemotion.errors import ConfigError

UNLABELLED = 0


@dataclass
class LabelledCloud:
    points: np.ndarray  # (N, 3) metres in C
    labels: np.ndarray  # (N,) int: 1-based level index, 0 unassigned

    def __post_init__(self) -> None:
        self.points = np.asarray(self.points, dtype=float).reshape(-1, 3)
        labels = np.asarray(self.labels, dtype=np.int64).reshape(-1)
        if len(labels) != len(self.points):
            raise ConfigError(f"cloud has {len(self.points)} points but {len(labels)} labels")
        labels[(labels < 0) | (labels >= 255)] = UNLABELLED
        self.labels = labels
        finite = np.all(np.isfinite(self.points), axis=1)
        if not finite.all():
            self.points, self.labels = self.points[finite], self.labels[finite]

    def __len__(self) -> int:
        return len(self.points)

    def of_level(self, index: int) -> np.ndarray:
        return self.points[self.labels == index]

    def voxel_downsample(self, voxel: float) -> LabelledCloud:
        """One point per occupied voxel and label (the mean), so dense sweeps do not weigh more."""
        if voxel <= 0 or len(self.points) == 0:
            return self
        keys = np.floor(self.points / voxel).astype(np.int64)
        keys = np.column_stack([keys, self.labels])
        _, inverse, counts = np.unique(keys, axis=0, return_inverse=True, return_counts=True)
        inverse = inverse.reshape(-1)
        sums = np.zeros((len(counts), 3))
        np.add.at(sums, inverse, self.points)
        labels = np.zeros(len(counts), dtype=np.int64)
        labels[inverse] = self.labels
        return LabelledCloud(sums / counts[:, None], labels)

    def transformed(self, T: np.ndarray) -> LabelledCloud:
        return LabelledCloud(self.points @ T[:3, :3].T + T[:3, 3], self.labels.copy())


def save_cloud(cloud: LabelledCloud, path: str | Path) -> Path:
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix.lower() == ".npz":
        np.savez_compressed(path, points_m=cloud.points, labels=cloud.labels)
        return path
    if path.suffix.lower() != ".ply":
        raise ConfigError(f"{path}: cloud files are .ply or .npz")
    header = (
        "ply\nformat binary_little_endian 1.0\ncomment spinemotion bone cloud, mm, frame C\n"
        f"element vertex {len(cloud)}\nproperty float x\nproperty float y\nproperty float z\n"
        "property int label\nend_header\n"
    )
    data = np.zeros(len(cloud), dtype=[("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("label", "<i4")])
    data["x"], data["y"], data["z"] = (cloud.points * 1e3).T
    data["label"] = cloud.labels
    path.write_bytes(header.encode("ascii") + data.tobytes())
    return path


def load_cloud(path: str | Path) -> LabelledCloud:
    """Reads a labelled cloud (PLY in mm with an optional `label` property, or NPZ)."""
    path = Path(path)
    if not path.is_file():
        raise ConfigError(f"cloud file {path} does not exist")
    if path.suffix.lower() == ".npz":
        try:
            with np.load(path) as data:
                points = data["points_m"] if "points_m" in data else data["points_mm"] * 1e-3
                labels = data["labels"] if "labels" in data else np.zeros(len(points), dtype=int)
        except (KeyError, ValueError, OSError) as err:
            raise ConfigError(f"{path}: expected arrays points_m (or points_mm) and labels: {err}") from err
        return LabelledCloud(points, labels)
    if path.suffix.lower() != ".ply":
        raise ConfigError(f"{path}: cloud files are .ply or .npz")
    import trimesh

    try:
        loaded = trimesh.load(path, process=False)
    except Exception as err:  # trimesh raises many kinds
        raise ConfigError(f"{path}: cannot read point cloud: {err}") from err
    points_mm = np.asarray(getattr(loaded, "vertices", np.empty((0, 3))))
    if len(points_mm) == 0:
        raise ConfigError(f"{path}: no vertices in the PLY file")
    raw = loaded.metadata.get("_ply_raw", {}).get("vertex", {}).get("data")
    labels = (
        np.asarray(raw["label"])
        if raw is not None and "label" in raw.dtype.names
        else np.zeros(len(points_mm))
    )
    return LabelledCloud(points_mm * 1e-3, labels)
