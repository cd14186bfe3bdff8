"""The neutral spine model from CBCT: one mesh per vertebra, its local frame Lk, and surface samples.

A model folder (written by `spinemotion cbct-model`, read by `spinemotion register`) holds one mesh
per level in the CBCT frame C in millimetres (`L1.ply` ...; the mesh-file convention of the project)
and `frames.json` with each vertebra's neutral pose `T_C_L` in metres plus the anatomical axes of
the spine in C. Levels are ordered top (the driver of the kinematic model) to bottom (fixed).
"""

from __future__ import annotations

import json
import logging
import re
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import trimesh

from spinemotion.errors import ConfigError
from spinemotion.geometry import inv, is_rigid, make_T, transform_points, transform_vectors

MESH_SUFFIXES = (".ply", ".stl", ".obj")
_LEVEL = re.compile(r"^([CTLS])(\d{1,2})$", re.IGNORECASE)
_REGION = {"C": 0, "T": 1, "L": 2, "S": 3}
FRAMES_FILE = "frames.json"


def level_key(level: str) -> tuple[int, int]:
    """Sort key along the spine from the skull down; ValueError for a name that is no level."""
    match = _LEVEL.match(level)
    if not match:
        raise ValueError(f"{level!r} is not a vertebra level name like L1, T12 or S1")
    return _REGION[match.group(1).upper()], int(match.group(2))


@dataclass(frozen=True)
class SpineAxes:
    """Anatomical directions of the spine in C (unit vectors): superior, anterior, left = sup x ant."""

    superior: np.ndarray
    anterior: np.ndarray

    @property
    def left(self) -> np.ndarray:
        return np.cross(self.superior, self.anterior)

    def as_dict(self) -> dict[str, list[float]]:
        return {"superior": self.superior.tolist(), "anterior": self.anterior.tolist()}


def spine_axes(centroids_C: np.ndarray, anterior_hint: np.ndarray) -> SpineAxes:
    """Superior from the line through the centroids (top minus bottom); anterior = hint made orthogonal.

    The volume's own orientation (patient axes of the scan) gives the anterior hint; the centroid line
    fixes the superior axis, which a scan's tilt would otherwise get wrong.
    """
    centroids_C = np.asarray(centroids_C, dtype=float)
    sup = centroids_C[0] - centroids_C[-1]
    sup /= np.linalg.norm(sup)
    ant = np.asarray(anterior_hint, dtype=float) - np.dot(anterior_hint, sup) * sup
    norm = np.linalg.norm(ant)
    if norm < 1e-6:
        raise ConfigError("anterior direction is parallel to the spine axis; check the volume orientation")
    return SpineAxes(superior=sup, anterior=ant / norm)


def local_frame(mesh_C: trimesh.Trimesh, axes: SpineAxes) -> np.ndarray:
    """T_C_L of a vertebra: origin at the mesh centroid, principal axes matched to the anatomical ones.

    Principal axes alone are ambiguous (a lumbar vertebra is about as wide as it is deep), so each
    principal axis is assigned to the anatomical axis it is closest to and signed like it; the frame
    is then x anterior, y left, z superior, as the anatomy's common frame.
    """
    from scipy.optimize import linear_sum_assignment

    centroid = np.asarray(mesh_C.centroid, dtype=float)
    if mesh_C.is_watertight:  # exact axes of the solid's inertia
        Vt = np.asarray(mesh_C.principal_inertia_vectors, dtype=float)
    else:
        samples = np.asarray(mesh_C.sample(20000, seed=0)) - centroid
        _, _, Vt = np.linalg.svd(samples, full_matrices=False)
    anatomical = np.stack([axes.anterior, axes.left, axes.superior])
    score = -np.abs(anatomical @ Vt.T)  # rows: anatomical, columns: principal
    rows, cols = linear_sum_assignment(score)
    R = np.zeros((3, 3))
    for r, c in zip(rows, cols, strict=True):
        R[:, r] = Vt[c] * np.sign(anatomical[r] @ Vt[c])
    if np.linalg.det(R) < 0:  # keep it right-handed: recompute y
        R[:, 1] = np.cross(R[:, 2], R[:, 0])
    U, _, Wt = np.linalg.svd(R)
    return make_T(U @ Wt, centroid)


@dataclass(eq=False)
class SpineModel:
    """Vertebra meshes in their local frames Lk (metres) and the neutral poses T_C_L0, top to bottom."""

    levels: tuple[str, ...]
    meshes_L: dict[str, trimesh.Trimesh]
    T_C_L0: dict[str, np.ndarray]
    axes: SpineAxes
    source: str = ""
    _samples: dict[tuple[str, float], tuple[np.ndarray, np.ndarray]] = field(default_factory=dict, repr=False)
    cache: dict = field(default_factory=dict, repr=False)  # derived data (KD-trees) of users, per key

    def __post_init__(self) -> None:
        if len(self.levels) < 3:
            raise ConfigError(
                f"{self.source or 'spine model'}: needs at least three vertebrae, got {list(self.levels)}"
            )

    @property
    def driver(self) -> str:
        return self.levels[0]

    @property
    def fixed(self) -> str:
        return self.levels[-1]

    def centroid_C(self, level: str) -> np.ndarray:
        return self.T_C_L0[level][:3, 3].copy()

    def mesh_C(self, level: str, T_C_L: np.ndarray | None = None) -> trimesh.Trimesh:
        mesh = self.meshes_L[level].copy()
        mesh.apply_transform(self.T_C_L0[level] if T_C_L is None else T_C_L)
        return mesh

    def surface_samples(self, level: str, spacing: float = 0.7e-3) -> tuple[np.ndarray, np.ndarray]:
        """Evenly spread surface points and their outward normals in Lk (cached per spacing).

        Registration matches cloud points to these with a KD-tree; their spacing bounds the
        point-to-point error, and point-to-plane residuals remove most of the rest.
        """
        key = (level, round(spacing, 6))
        if key not in self._samples:
            mesh = self.meshes_L[level]
            count = int(np.clip(mesh.area / spacing**2, 2000, 200_000))
            quiet = logging.getLogger("trimesh")
            level, quiet.level = quiet.level, logging.ERROR  # it warns whenever it gets fewer points
            try:
                points, faces = trimesh.sample.sample_surface_even(mesh, count, radius=0.7 * spacing, seed=1)
            finally:
                quiet.setLevel(level)
            if len(points) < 0.5 * count:  # even sampling can stall on odd meshes
                points, faces = trimesh.sample.sample_surface(mesh, count, seed=1)
            self._samples[key] = (np.asarray(points), np.asarray(mesh.face_normals[faces]))
        return self._samples[key]

    def samples_C(
        self, level: str, T_C_L: np.ndarray, spacing: float = 0.7e-3
    ) -> tuple[np.ndarray, np.ndarray]:
        points, normals = self.surface_samples(level, spacing)
        return transform_points(T_C_L, points), transform_vectors(T_C_L, normals)


def model_from_meshes_C(
    meshes_C: dict[str, trimesh.Trimesh], anterior_hint: np.ndarray, source: str = ""
) -> SpineModel:
    """A SpineModel from neutral meshes in C (metres): local frames from centroids and principal axes."""
    levels = tuple(sorted(meshes_C, key=level_key))
    centroids = np.stack([np.asarray(meshes_C[level].centroid) for level in levels])
    axes = spine_axes(centroids, anterior_hint)
    meshes_L, T_C_L0 = {}, {}
    for level in levels:
        T = local_frame(meshes_C[level], axes)
        mesh = meshes_C[level].copy()
        mesh.apply_transform(inv(T))
        meshes_L[level], T_C_L0[level] = mesh, T
    return SpineModel(levels=levels, meshes_L=meshes_L, T_C_L0=T_C_L0, axes=axes, source=source)


def save_model(model: SpineModel, folder: str | Path, extra: dict | None = None) -> Path:
    """Writes meshes (C, mm) and frames.json (T_C_L in metres, axes) into a model folder."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    frames = {}
    for level in model.levels:
        mesh = model.mesh_C(level)
        mesh.apply_scale(1000.0)
        mesh.export(folder / f"{level}.ply")
        frames[level] = {
            "T_C_L": model.T_C_L0[level].tolist(),
            "centroid_mm": (model.T_C_L0[level][:3, 3] * 1e3).round(3).tolist(),
        }
    doc = {
        "frame": "C",
        "units": "T_C_L in metres; meshes in mm",
        "levels": list(model.levels),
        "axes": model.axes.as_dict(),
        "vertebrae": frames,
        **(extra or {}),
    }
    (folder / FRAMES_FILE).write_text(json.dumps(doc, indent=2) + "\n")
    return folder


def read_mesh_mm(path: Path) -> trimesh.Trimesh:
    """A triangle mesh file in millimetres, returned in metres."""
    try:
        mesh = trimesh.load(path, force="mesh", process=True)
    except Exception as err:  # trimesh raises many kinds (ValueError, KeyError, struct.error, ...)
        raise ConfigError(f"{path}: cannot read mesh: {err}") from err
    if not isinstance(mesh, trimesh.Trimesh) or len(mesh.faces) < 4:
        raise ConfigError(f"{path}: no triangle mesh in the file")
    if mesh.vertices.ndim != 2 or mesh.vertices.shape[1] != 3 or not np.isfinite(mesh.vertices).all():
        raise ConfigError(f"{path}: vertices are not finite 3D points")
    extent_mm = float(np.max(mesh.extents))
    if not 5.0 <= extent_mm <= 500.0:
        raise ConfigError(f"{path}: extent {extent_mm:g} is not a vertebra in millimetres (expected 5-500)")
    mesh.apply_scale(1e-3)
    return mesh


def load_model(folder: str | Path, anterior_hint: tuple[float, float, float] = (1.0, 0.0, 0.0)) -> SpineModel:
    """Reads a model folder; without frames.json (a plain anatomy folder) the frames are computed.

    `anterior_hint` is used only then: the anatomy folder convention is +x anterior.
    """
    folder = Path(folder)
    if not folder.is_dir():
        raise ConfigError(f"spine model folder {folder} does not exist")
    meshes = {}
    for path in sorted(folder.iterdir()):
        if path.suffix.lower() in MESH_SUFFIXES and _LEVEL.match(path.stem):
            level = path.stem.upper()
            if level in meshes:
                raise ConfigError(f"{folder}: two meshes for level {level}")
            meshes[level] = read_mesh_mm(path)
    if len(meshes) < 3:
        raise ConfigError(f"{folder}: found {len(meshes)} vertebra meshes named by level; need three or more")
    frames_path = folder / FRAMES_FILE
    if not frames_path.exists():
        return model_from_meshes_C(meshes, np.asarray(anterior_hint, dtype=float), source=str(folder))
    try:
        doc = json.loads(frames_path.read_text())
        axes = SpineAxes(
            np.asarray(doc["axes"]["superior"], float), np.asarray(doc["axes"]["anterior"], float)
        )
        T_C_L0 = {level: np.asarray(doc["vertebrae"][level]["T_C_L"], dtype=float) for level in meshes}
    except (KeyError, TypeError, ValueError, OverflowError, RecursionError) as err:
        raise ConfigError(f"{frames_path}: malformed frames file: {err!r}") from err
    for level, T in T_C_L0.items():
        if not is_rigid(T, tol=1e-5) or np.linalg.norm(T[:3, 3]) > 10.0:  # metres: a body is < 10 m
            raise ConfigError(f"{frames_path}: T_C_L of {level} is not a rigid 4x4 transform in metres")
    levels = tuple(sorted(meshes, key=level_key))
    meshes_L = {}
    for level in levels:
        mesh = meshes[level].copy()
        mesh.apply_transform(inv(T_C_L0[level]))
        meshes_L[level] = mesh
    return SpineModel(levels=levels, meshes_L=meshes_L, T_C_L0=T_C_L0, axes=axes, source=str(folder))
