"""Distances between clouds and meshes: the paper's error metric, Chamfer distance and HD95.

`point_mesh_distance` is the nearest-point distance from points to a triangle mesh, exact per
candidate triangle. trimesh's `closest_point` needs rtree, which the project does not depend on, so
candidates come from a scipy KD-tree over the vertices (the triangles around the k nearest vertices)
and the point-triangle distance is the closed form of Ericson, "Real-Time Collision Detection" 5.1.5,
vectorised here.

Definitions used for registration quality (the paper does not state its own):
- d_C, Chamfer distance: the mean of the two directed mean nearest-neighbour distances, cloud -> mesh
  and visible mesh -> cloud;
- d_H95, symmetric 95th-percentile Hausdorff distance: the larger of the two directed 95th percentiles.
The "visible mesh" is the part an ultrasound probe could see: model surface samples facing the probe
side, in the cloud's footprint, and the first surface along the view direction (`visible_samples`).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh
from scipy.spatial import cKDTree


def _closest_on_triangles(p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Closest points on triangles (a, b, c) to points p; all arrays (..., 3)."""
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = np.einsum("...i,...i", ab, ap), np.einsum("...i,...i", ac, ap)
    bp = p - b
    d3, d4 = np.einsum("...i,...i", ab, bp), np.einsum("...i,...i", ac, bp)
    cp = p - c
    d5, d6 = np.einsum("...i,...i", ab, cp), np.einsum("...i,...i", ac, cp)
    va, vb, vc = d3 * d6 - d5 * d4, d5 * d2 - d1 * d6, d1 * d4 - d3 * d2
    with np.errstate(divide="ignore", invalid="ignore"):
        denom = va + vb + vc
        v_in, w_in = vb / denom, vc / denom
        t_ab = d1 / (d1 - d3)
        t_ac = d2 / (d2 - d6)
        t_bc = (d4 - d3) / ((d4 - d3) + (d5 - d6))
    out = a + v_in[..., None] * ab + w_in[..., None] * ac  # interior (default)
    regions = [
        ((vc <= 0) & (d1 >= 0) & (d3 <= 0), a + t_ab[..., None] * ab),  # edge ab
        ((vb <= 0) & (d2 >= 0) & (d6 <= 0), a + t_ac[..., None] * ac),  # edge ac
        ((va <= 0) & (d4 - d3 >= 0) & (d5 - d6 >= 0), b + t_bc[..., None] * (c - b)),  # edge bc
        ((d6 >= 0) & (d5 <= d6), c),  # vertex c
        ((d3 >= 0) & (d4 <= d3), b),  # vertex b
        ((d1 <= 0) & (d2 <= 0), a),  # vertex a
    ]
    for mask, value in regions:
        out = np.where(mask[..., None], value, out)
    return out


class MeshDistance:
    """Nearest-point distances to one mesh (its KD-tree and adjacency built once)."""

    def __init__(self, mesh: trimesh.Trimesh, k_vertices: int = 8) -> None:
        self.vertices = np.asarray(mesh.vertices, dtype=float)
        self.faces = np.asarray(mesh.faces)
        self.k = min(k_vertices, len(self.vertices))
        self.tree = cKDTree(self.vertices)
        self.vertex_faces = np.asarray(mesh.vertex_faces)  # padded with -1

    def closest(self, points: np.ndarray, chunk: int = 4096) -> tuple[np.ndarray, np.ndarray]:
        """(distances, closest points) of (N, 3) points."""
        points = np.asarray(points, dtype=float)
        dist = np.empty(len(points))
        nearest = np.empty_like(points)
        for start in range(0, len(points), chunk):
            p = points[start : start + chunk]
            _, vi = self.tree.query(p, k=self.k)
            vi = vi.reshape(len(p), -1)
            cand = self.vertex_faces[vi].reshape(len(p), -1)  # (n, k * max_degree)
            valid = cand >= 0
            cand = np.where(valid, cand, self.vertex_faces[vi[:, 0], 0][:, None])
            tri = self.vertices[self.faces[cand]]  # (n, m, 3, 3)
            q = _closest_on_triangles(p[:, None, :], tri[..., 0, :], tri[..., 1, :], tri[..., 2, :])
            d = np.linalg.norm(q - p[:, None, :], axis=-1)
            best = np.argmin(d, axis=1)
            rows = np.arange(len(p))
            dist[start : start + chunk] = d[rows, best]
            nearest[start : start + chunk] = q[rows, best]
        return dist, nearest


def point_mesh_distance(points: np.ndarray, mesh: trimesh.Trimesh) -> np.ndarray:
    """Nearest-point distance from each point to the mesh surface (units of the inputs)."""
    return MeshDistance(mesh).closest(points)[0]


def visible_samples(
    samples: np.ndarray,
    normals: np.ndarray,
    view_dir: np.ndarray,
    cloud: np.ndarray,
    cell: float = 2e-3,
    depth_tolerance: float = 3e-3,
) -> np.ndarray:
    """Mask of model samples an ultrasound probe looking along `view_dir` could have seen.

    A sample counts when it faces the probe (normal against the view direction), lies in a cell of
    the cloud's footprint (a grid across the view direction), and is within `depth_tolerance` of the
    first model surface of that cell, since bone shadows everything below its first echo.
    """
    view = np.asarray(view_dir, dtype=float) / np.linalg.norm(view_dir)
    helper = np.array([1.0, 0.0, 0.0]) if abs(view[0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    e1 = np.cross(view, helper)
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(view, e1)
    basis = np.stack([e1, e2])

    def cells(points: np.ndarray) -> np.ndarray:
        ij = np.floor(points @ basis.T / cell).astype(np.int64)
        return ij[:, 0] * 1_000_003 + ij[:, 1]

    sample_cells = cells(samples)
    depth = samples @ view
    order = np.argsort(sample_cells, kind="stable")
    unique, start = np.unique(sample_cells[order], return_index=True)
    first_depth = np.minimum.reduceat(depth[order], start)
    first = first_depth[np.searchsorted(unique, sample_cells)]
    covered = np.isin(sample_cells, np.unique(cells(cloud)))
    facing = normals @ view < -0.1
    return covered & facing & (depth <= first + depth_tolerance)


@dataclass(frozen=True)
class SurfaceAgreement:
    """How well a cloud and a mesh agree (metres)."""

    chamfer: float
    hd95: float
    cloud_to_mesh_mean: float
    mesh_to_cloud_mean: float
    n_cloud: int
    n_visible: int

    def as_dict_mm(self) -> dict[str, float]:
        return {
            "chamfer_mm": self.chamfer * 1e3,
            "hd95_mm": self.hd95 * 1e3,
            "cloud_to_mesh_mean_mm": self.cloud_to_mesh_mean * 1e3,
            "mesh_to_cloud_mean_mm": self.mesh_to_cloud_mean * 1e3,
            "n_cloud": self.n_cloud,
            "n_visible": self.n_visible,
        }


def surface_agreement(
    cloud: np.ndarray,
    samples: np.ndarray,
    normals: np.ndarray,
    view_dir: np.ndarray,
    tree: cKDTree | None = None,
) -> SurfaceAgreement:
    """Chamfer distance and symmetric HD95 between a cloud and the visible part of a sampled mesh.

    Cloud -> mesh uses the samples (dense, so close to the surface distance); mesh -> cloud uses only
    the visible samples, so the unseen side of a vertebra does not count against a good fit.
    `tree`, a KD-tree of `samples` built once, saves building it again.
    """
    if len(cloud) == 0:
        return SurfaceAgreement(np.inf, np.inf, np.inf, np.inf, 0, 0)
    d_cloud, _ = (tree if tree is not None else cKDTree(samples)).query(cloud)
    visible = visible_samples(samples, normals, view_dir, cloud)
    if visible.any():
        d_mesh, _ = cKDTree(cloud).query(samples[visible])
    else:
        d_mesh = np.array([np.inf])
    return SurfaceAgreement(
        chamfer=0.5 * (float(d_cloud.mean()) + float(d_mesh.mean())),
        hd95=max(float(np.percentile(d_cloud, 95)), float(np.percentile(d_mesh, 95))),
        cloud_to_mesh_mean=float(d_cloud.mean()),
        mesh_to_cloud_mean=float(d_mesh.mean()),
        n_cloud=len(cloud),
        n_visible=int(visible.sum()),
    )


def summarise_mm(distances: np.ndarray) -> dict[str, float]:
    """mean and median of distances in metres, as millimetres."""
    distances = np.asarray(distances, dtype=float)
    return {"mean_mm": float(distances.mean() * 1e3), "median_mm": float(np.median(distances) * 1e3)}
