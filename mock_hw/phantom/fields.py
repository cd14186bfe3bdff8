"""Signed-distance grids of vertebra meshes, in each vertebra's local frame Lk.

Every simulator asks the same question many times a second: how far is this point from bone, and on
which side? A grid of signed distances per vertebra, in its own frame, answers it by indexing, so a
bent pose costs only a transform of the query points (DESIGN.md: precompute in local frames, index).

trimesh's inside test and voxeliser need rtree/embree ray casting, which the project does not depend
on, and test one point at a time; a column-parity scan (`occupancy_grid`) is exact for a closed mesh
and vectorises over all columns at once, so it is written here. Distances near the surface come from
a KD-tree (scipy) over dense surface samples, point-to-plane; far ones from scipy's exact EDT.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import ndimage
from scipy.spatial import cKDTree

# Grid origins are shifted by irrational fractions of a voxel so that no column passes exactly
# through a mesh vertex or edge (marching-cubes meshes put vertices on regular lattices).
_ORIGIN_JITTER = np.array([0.3183098862, 0.2718281828, 0.1414213562])


@dataclass(frozen=True, eq=False)
class VertebraField:
    """Signed distance (metres, negative inside) on a regular grid in the vertebra frame Lk."""

    origin_m: np.ndarray  # (3,) Lk coordinates of voxel (0, 0, 0)
    spacing_m: float
    sdf: np.ndarray  # (nx, ny, nz) float32, metres

    @property
    def shape(self) -> tuple[int, int, int]:
        return self.sdf.shape  # type: ignore[return-value]

    @property
    def upper_m(self) -> np.ndarray:
        return self.origin_m + (np.array(self.shape) - 1) * self.spacing_m

    @property
    def corners_m(self) -> np.ndarray:
        """The 8 corners of the grid box in Lk (for culling)."""
        lo, hi = self.origin_m, self.upper_m
        return np.array([[x, y, z] for x in (lo[0], hi[0]) for y in (lo[1], hi[1]) for z in (lo[2], hi[2])])

    def sample_nearest(self, points_L: np.ndarray) -> np.ndarray:
        """SDF at the nearest voxel; points outside the grid get the distance to the grid box."""
        q = (np.asarray(points_L, dtype=np.float32) - self.origin_m.astype(np.float32)) / np.float32(
            self.spacing_m
        )
        idx = np.rint(q).astype(np.int32)
        hi = np.array(self.shape, dtype=np.int32) - 1
        outside = np.any((idx < 0) | (idx > hi), axis=1)
        np.clip(idx, 0, hi, out=idx)
        _nx, ny, nz = self.shape
        values = self.sdf.ravel()[(idx[:, 0] * ny + idx[:, 1]) * nz + idx[:, 2]]
        if outside.any():
            values = values.copy()
            values[outside] = np.maximum(values[outside], self._box_distance(points_L[outside]))
        return values

    def inside(self, points_L: np.ndarray) -> np.ndarray:
        """True where points (float32 is fastest) lie inside the bone, by the nearest voxel."""
        q = (points_L - self.origin_m.astype(np.float32)) * np.float32(1.0 / self.spacing_m) + np.float32(0.5)
        idx = q.astype(np.int32)  # floor for the in-range points (q >= 0)
        nx, ny, nz = self.shape
        ok = (
            (q[:, 0] >= 0)
            & (q[:, 1] >= 0)
            & (q[:, 2] >= 0)
            & (idx[:, 0] < nx)
            & (idx[:, 1] < ny)
            & (idx[:, 2] < nz)
        )
        flat = (idx[:, 0] * ny + idx[:, 1]) * nz + idx[:, 2]
        out = np.zeros(len(q), dtype=bool)
        out[ok] = self.sdf.ravel()[flat[ok]] < 0
        return out

    def sample_linear(self, points_L: np.ndarray) -> np.ndarray:
        """Trilinear SDF (smooth zero crossing, for sub-voxel surface positions and normals)."""
        points_L = np.asarray(points_L, dtype=float)
        q = (points_L - self.origin_m) / self.spacing_m
        values = ndimage.map_coordinates(self.sdf, q.T, order=1, mode="nearest").astype(float)
        hi = np.array(self.shape) - 1
        outside = np.any((q < 0) | (q > hi), axis=1)
        if outside.any():
            values[outside] = np.maximum(values[outside], self._box_distance(points_L[outside]))
        return values

    def gradient(self, points_L: np.ndarray) -> np.ndarray:
        """Unit outward normals (SDF gradient by central differences) at points near the surface."""
        points_L = np.asarray(points_L, dtype=float)
        steps = np.eye(3) * self.spacing_m
        around = np.concatenate([points_L[None] + steps[:, None], points_L[None] - steps[:, None]])
        values = self.sample_linear(around.reshape(-1, 3)).reshape(6, -1)  # one lookup for all six
        grads = (values[:3] - values[3:]).T
        norms = np.linalg.norm(grads, axis=1, keepdims=True)
        return grads / np.maximum(norms, 1e-12)

    def _box_distance(self, points_L: np.ndarray) -> np.ndarray:
        """Euclidean distance from points to the grid box (0 inside it)."""
        d = np.maximum(self.origin_m - points_L, 0.0) + np.maximum(points_L - self.upper_m, 0.0)
        return np.linalg.norm(d, axis=1)


def occupancy_grid(
    vertices: np.ndarray, faces: np.ndarray, origin: np.ndarray, spacing: float, shape: tuple[int, int, int]
) -> np.ndarray:
    """Inside/outside of a closed mesh at voxel centres, by the parity of crossings along +z columns.

    Each triangle is intersected with the columns whose (x, y) falls inside its projection; a crossing
    at height z toggles every voxel above it. One cumulative sum per column gives the parity.
    """
    nx, ny, nz = shape
    tri = vertices[faces][:, :, :2]  # (F, 3, 2) projected to xy
    tri_z = vertices[faces][:, :, 2]
    lo = np.ceil((tri.min(axis=1) - origin[:2]) / spacing).astype(np.int64)
    hi = np.floor((tri.max(axis=1) - origin[:2]) / spacing).astype(np.int64)
    lo = np.maximum(lo, 0)
    hi = np.minimum(hi, [nx - 1, ny - 1])
    counts_x, counts_y = np.maximum(hi[:, 0] - lo[:, 0] + 1, 0), np.maximum(hi[:, 1] - lo[:, 1] + 1, 0)
    counts = counts_x * counts_y
    face_of = np.repeat(np.arange(len(faces)), counts)
    local = np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts)
    ix = lo[face_of, 0] + local % counts_x[face_of]
    iy = lo[face_of, 1] + local // counts_x[face_of]
    px, py = origin[0] + ix * spacing, origin[1] + iy * spacing
    a, b, c = tri[face_of, 0], tri[face_of, 1], tri[face_of, 2]
    # barycentric coordinates of the column centre in the projected triangle
    det = (b[:, 1] - c[:, 1]) * (a[:, 0] - c[:, 0]) + (c[:, 0] - b[:, 0]) * (a[:, 1] - c[:, 1])
    valid = np.abs(det) > 1e-18
    det = np.where(valid, det, 1.0)
    l1 = ((b[:, 1] - c[:, 1]) * (px - c[:, 0]) + (c[:, 0] - b[:, 0]) * (py - c[:, 1])) / det
    l2 = ((c[:, 1] - a[:, 1]) * (px - c[:, 0]) + (a[:, 0] - c[:, 0]) * (py - c[:, 1])) / det
    l3 = 1.0 - l1 - l2
    hit = valid & (l1 >= 0) & (l2 >= 0) & (l3 >= 0)
    z = (l1 * tri_z[face_of, 0] + l2 * tri_z[face_of, 1] + l3 * tri_z[face_of, 2])[hit]
    iz = np.clip(np.ceil((z - origin[2]) / spacing).astype(np.int64), 0, nz)
    toggles = np.zeros((nx, ny, nz + 1), dtype=np.int32)
    np.add.at(toggles, (ix[hit], iy[hit], iz), 1)
    return (np.cumsum(toggles[:, :, :nz], axis=2) % 2).astype(bool)


def cached_field(mesh, spacing_m: float = 0.5e-3) -> VertebraField:
    """`build_field` through the phantom's disk cache (keyed by the mesh, the spacing and this module)."""
    import sys

    from spinemotion.mock_hw.phantom.cache import array_digest, cached_arrays, source_digest

    key = {"mesh": array_digest(np.asarray(mesh.vertices, float), np.asarray(mesh.faces, np.int64)),
           "spacing_m": float(spacing_m), "code": source_digest(sys.modules[__name__])}

    def build() -> dict[str, np.ndarray]:
        built = build_field(mesh, spacing_m)
        return {"origin_m": built.origin_m, "spacing_m": np.float64(built.spacing_m), "sdf": built.sdf}

    arrays = cached_arrays("sdf", key, build)
    return VertebraField(origin_m=np.asarray(arrays["origin_m"], float), spacing_m=float(arrays["spacing_m"]),
                         sdf=np.asarray(arrays["sdf"], np.float32))


def build_field(
    mesh,
    spacing_m: float = 0.5e-3,
    margin_m: float = 4e-3,
    samples_per_voxel_area: float = 4.0,
    band_voxels: float = 2.0,
) -> VertebraField:
    """Signed-distance grid of a closed mesh (metres, in the mesh's own frame)."""
    vertices = np.asarray(mesh.vertices, dtype=float)
    faces = np.asarray(mesh.faces, dtype=np.int64)
    lo, hi = vertices.min(axis=0) - margin_m, vertices.max(axis=0) + margin_m
    origin = lo - _ORIGIN_JITTER * spacing_m
    shape = tuple(int(n) for n in np.ceil((hi - origin) / spacing_m) + 1)
    inside = occupancy_grid(vertices, faces, origin, spacing_m, shape)
    sdf = _far_field(inside, spacing_m, band_voxels)

    # near field: point-to-plane distance to the nearest of dense surface samples, sign from parity
    shell = int(np.ceil(band_voxels))
    band = ndimage.binary_dilation(inside, iterations=shell) & ~ndimage.binary_erosion(
        inside, iterations=shell
    )
    count = int(np.clip(mesh.area / spacing_m**2 * samples_per_voxel_area, 10_000, 2_000_000))
    samples, face_index = _sample_surface(mesh, count)
    normals = np.asarray(mesh.face_normals)[face_index]
    centres = origin + np.argwhere(band) * spacing_m
    reach = (band_voxels + 2.0) * spacing_m
    dist, nearest = cKDTree(samples).query(centres, distance_upper_bound=reach)
    found = np.isfinite(dist)
    nearest = np.where(found, nearest, 0)
    plane = np.abs(np.einsum("ij,ij->i", centres - samples[nearest], normals[nearest]))
    sample_gap = spacing_m / np.sqrt(samples_per_voxel_area)
    magnitude = np.where(found, np.minimum(np.maximum(plane, dist - sample_gap), dist), reach)
    sdf[band] = np.where(inside[band], -magnitude, magnitude).astype(np.float32)
    return VertebraField(origin_m=origin, spacing_m=float(spacing_m), sdf=sdf)


def _far_field(inside: np.ndarray, spacing: float, floor_voxels: float) -> np.ndarray:
    """Signed distance away from the surface, from an EDT at twice the spacing (8x cheaper).

    Sign from the fine occupancy; magnitude accurate to about a coarse voxel, at least `floor_voxels`
    voxels (the near band overwrites everything closer).
    """
    coarse = inside[::2, ::2, ::2]
    d = ndimage.distance_transform_edt(~coarse) + ndimage.distance_transform_edt(coarse)
    d = np.repeat(np.repeat(np.repeat(d.astype(np.float32), 2, 0), 2, 1), 2, 2)
    d = d[: inside.shape[0], : inside.shape[1], : inside.shape[2]]
    magnitude = np.maximum((d - 0.5) * np.float32(2 * spacing), np.float32(floor_voxels * spacing))
    return np.where(inside, -magnitude, magnitude)


def _sample_surface(mesh, count: int) -> tuple[np.ndarray, np.ndarray]:
    import trimesh

    points, face_index = trimesh.sample.sample_surface(mesh, count, seed=0)
    vertices = np.asarray(mesh.vertices)
    vertex_faces = np.asarray(mesh.vertex_faces)[:, 0]
    keep = vertex_faces >= 0
    return (np.vstack([points, vertices[keep]]), np.concatenate([face_index, vertex_faces[keep]]))
