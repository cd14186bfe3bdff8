"""Vertebra geometry: an `Anatomy` is one closed mesh per level, each in its own local frame Lk.

Frames (DESIGN.md; the anatomy README): the phantom frame P is the anatomy's common frame in metres,
+z superior, +x anterior, posterior towards -x. The local frame Lk of a vertebra has its origin at the
mesh's (area-weighted surface) centroid in the neutral pose and axes parallel to P, so the neutral
pose `T_P_L0[level]` is a pure translation and a bent pose is `T_P_Lk = M_k @ T_P_L0[level]`.
"""

from __future__ import annotations

import functools
import itertools
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from spinemotion.errors import ConfigError
from spinemotion.geometry import make_T

if TYPE_CHECKING:
    import trimesh

    from spinemotion.mock_hw.phantom.fields import VertebraField

MESH_SUFFIXES = (".ply", ".stl", ".obj")
_LEVEL_RE = re.compile(r"^([CTLS])(\d{1,2})$", re.IGNORECASE)
_REGION_ORDER = {"C": 0, "T": 1, "L": 2, "S": 3}
_REGION_SIZE = {"C": 7, "T": 12, "L": 6, "S": 5}


def level_rank(level: str) -> int:
    """Position along the spine from the skull down (C1 = 0 ... S5); ValueError for a bad name."""
    match = _LEVEL_RE.match(level)
    if not match:
        raise ValueError(f"{level!r} is not a vertebra level name like L1, T12, C7 or S1")
    region, number = match.group(1).upper(), int(match.group(2))
    if not 1 <= number <= _REGION_SIZE[region]:
        raise ValueError(f"{level!r}: no such vertebra (region {region} has {_REGION_SIZE[region]})")
    offset = sum(size for r, size in _REGION_SIZE.items() if _REGION_ORDER[r] < _REGION_ORDER[region])
    return offset + number - 1


def normalise_level(level: str) -> str:
    match = _LEVEL_RE.match(level)
    if not match:
        raise ValueError(f"{level!r} is not a vertebra level name like L1, T12, C7 or S1")
    return f"{match.group(1).upper()}{int(match.group(2))}"


@dataclass(frozen=True, eq=False)
class Anatomy:
    """Vertebrae sorted superior to inferior; meshes in metres in their local frames Lk."""

    levels: tuple[str, ...]
    meshes: dict[str, trimesh.Trimesh]
    T_P_L0: dict[str, np.ndarray]
    source: str = "procedural"
    _fields: dict[float, dict[str, VertebraField]] = field(default_factory=dict, repr=False)

    def __post_init__(self) -> None:
        if len(self.levels) < 3:
            raise ConfigError(
                f"{self.source}: an anatomy needs at least three vertebrae, got {list(self.levels)}"
            )
        ranks = [level_rank(level) for level in self.levels]
        if ranks != sorted(ranks) or any(b - a != 1 for a, b in itertools.pairwise(ranks)):
            raise ConfigError(
                f"{self.source}: levels must be contiguous and sorted top to bottom, got {list(self.levels)}"
            )

    def index(self, level: str) -> int:
        """1-based index from the top, as used in label images and volumes."""
        return self.levels.index(level) + 1

    def mesh_in_P(self, level: str, T_P_Lk: np.ndarray | None = None) -> trimesh.Trimesh:
        """A copy of the vertebra's mesh placed in P (neutral when no pose is given)."""
        mesh = self.meshes[level].copy()
        mesh.apply_transform(self.T_P_L0[level] if T_P_Lk is None else T_P_Lk)
        return mesh

    def fields(self, spacing_m: float = 0.5e-3) -> dict[str, VertebraField]:
        """Signed-distance grids of every vertebra in its Lk frame, built once per spacing and cached."""
        from spinemotion.mock_hw.phantom.fields import cached_field

        key = round(float(spacing_m), 9)
        if key not in self._fields:
            self._fields[key] = {level: cached_field(self.meshes[level], spacing_m) for level in self.levels}
        return self._fields[key]

    def write(self, folder: str | Path, suffix: str = ".ply") -> Path:
        """Writes the neutral anatomy as an anatomy folder (meshes in mm, P frame), like ../shared/anatomy."""
        folder = Path(folder)
        folder.mkdir(parents=True, exist_ok=True)
        for level in self.levels:
            mesh = self.mesh_in_P(level)
            mesh.apply_scale(1000.0)
            mesh.export(folder / f"{level}{suffix}")
        return folder


def anatomy_from_meshes_P(meshes_P: dict[str, trimesh.Trimesh], source: str) -> Anatomy:
    """Builds an Anatomy from neutral meshes in P (metres): moves each into its centroid frame Lk."""
    levels = sorted(meshes_P, key=level_rank)
    meshes, T_P_L0 = {}, {}
    for level in levels:
        mesh = meshes_P[level].copy()
        centroid = np.array(mesh.centroid, dtype=float)
        mesh.apply_translation(-centroid)
        meshes[level] = mesh
        T_P_L0[level] = make_T(t=centroid)
    return Anatomy(levels=tuple(levels), meshes=meshes, T_P_L0=T_P_L0, source=source)


def load_anatomy(folder: str | Path) -> Anatomy:
    """Loads an anatomy folder: one closed mesh per level (L1.ply ... L5.ply; PLY, STL or OBJ; mm).

    Cached per folder and file modification times, since the meshes' distance grids take seconds.
    """
    folder = Path(folder).expanduser().resolve()
    if not folder.is_dir():
        raise ConfigError(f"anatomy folder {folder} does not exist or is not a folder")
    files = sorted(p for p in folder.iterdir() if p.suffix.lower() in MESH_SUFFIXES and p.is_file())
    stamp = tuple((p.name, p.stat().st_mtime_ns, p.stat().st_size) for p in files)
    return _load_anatomy_cached(str(folder), stamp)


@functools.lru_cache(maxsize=8)
def _load_anatomy_cached(folder_text: str, stamp: tuple) -> Anatomy:
    folder = Path(folder_text)
    by_level: dict[str, Path] = {}
    for name, _, _ in stamp:
        path = folder / name
        try:
            level = normalise_level(path.stem)
        except ValueError:
            continue  # other files (README, LICENSE, extra meshes) may sit beside the levels
        if level in by_level:
            raise ConfigError(f"{folder}: two meshes for level {level}: {by_level[level].name} and {name}")
        by_level[level] = path
    if len(by_level) < 3:
        raise ConfigError(
            f"{folder}: found {len(by_level)} vertebra mesh(es) named by level "
            f"({', '.join(sorted(by_level)) or 'none'}); need at least three, e.g. L1.ply ... L5.ply"
        )
    meshes_P = {level: _read_mesh_mm(path) for level, path in by_level.items()}
    anatomy = anatomy_from_meshes_P(meshes_P, source=str(folder))
    _check_frame(anatomy)
    return anatomy


def _read_mesh_mm(path: Path) -> trimesh.Trimesh:
    """One closed triangle mesh in millimetres, returned in metres."""
    import trimesh

    try:
        mesh = trimesh.load(path, force="mesh", process=True)
    except Exception as err:  # trimesh raises many kinds (ValueError, KeyError, struct.error, ...)
        raise ConfigError(f"{path}: cannot read mesh: {err}") from err
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) < 4:
        raise ConfigError(f"{path}: no triangle mesh in the file")
    if mesh.vertices.ndim != 2 or mesh.vertices.shape[1] != 3 or not np.isfinite(mesh.vertices).all():
        raise ConfigError(f"{path}: vertices are not finite 3D points")
    if not mesh.is_watertight:
        trimesh.repair.fill_holes(mesh)
        if not mesh.is_watertight:
            raise ConfigError(
                f"{path}: mesh is not closed (watertight); the simulators need a closed surface"
            )
    if mesh.volume < 0:
        mesh.invert()
    extent_mm = float(np.max(mesh.extents))
    if not 5.0 <= extent_mm <= 500.0:
        raise ConfigError(
            f"{path}: mesh extent {extent_mm:g} is not a vertebra in millimetres "
            f"(expected 5-500 mm; metres or inches?)"
        )
    mesh.apply_scale(1e-3)
    return mesh


def _check_frame(anatomy: Anatomy) -> None:
    """The common frame must have +z superior: each level's centroid above the next one's."""
    z = [anatomy.T_P_L0[level][2, 3] for level in anatomy.levels]
    if any(upper <= lower for upper, lower in itertools.pairwise(z)):
        raise ConfigError(
            f"{anatomy.source}: vertebra centroids are not ordered with +z superior "
            f"(z = {', '.join(f'{v * 1e3:.0f}' for v in z)} mm for {', '.join(anatomy.levels)})"
        )
