"""Vertebra-wise labels for bone pixels, from where the frame lies and the CBCT model's levels.

One axial frame cannot say whether it shows L2 or L3, but its pose can: every bone pixel is mapped
into the CBCT frame C (T_C_U at the frame's stamp) and takes the level of the nearest vertebra of the
CBCT model. With meshes the nearest surface point decides (posterior elements reach far below their
own body centroid); with level centroids only, the nearest centroid along the spine does. Pixels far
from every vertebra, or all of them when no model is known yet, get UNASSIGNED.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
from scipy.spatial import cKDTree

from spinemotion.geometry import transform_points

UNASSIGNED = 255


def pixel_points_U(mask: np.ndarray, spacing_m: tuple[float, float]) -> tuple[np.ndarray, np.ndarray]:
    """Rows, cols of the set pixels and their positions in U (metres; z = 0, the image plane)."""
    rows, cols = np.nonzero(mask)
    points = np.stack([cols * spacing_m[0], rows * spacing_m[1], np.zeros(len(rows))], axis=1)
    return np.stack([rows, cols], axis=1), points


class VertebraLabeller:
    """Nearest-vertebra labels (1-based from the top, as BoneMask and the simulator's labels)."""

    def __init__(self, levels: Sequence[str], samples_C: Sequence[np.ndarray], max_distance_m: float = 0.015):
        if len(levels) != len(samples_C) or not levels:
            raise ValueError(
                f"need one sample set per level, got {len(levels)} levels and {len(samples_C)} sets"
            )
        self.levels = tuple(levels)
        self.max_distance_m = float(max_distance_m)
        points = np.vstack([np.asarray(s, dtype=float).reshape(-1, 3) for s in samples_C])
        self._owner = np.concatenate(
            [np.full(len(np.reshape(s, (-1, 3))), k + 1, np.uint8) for k, s in enumerate(samples_C)]
        )
        self._tree = cKDTree(points)

    @classmethod
    def from_poses(
        cls,
        T_C_L: Mapping[str, np.ndarray],
        vertices_L: Mapping[str, np.ndarray] | None = None,
        max_distance_m: float | None = None,
    ) -> VertebraLabeller:
        """From the model's vertebra poses (top to bottom), with each mesh's vertices in its own frame
        when known; otherwise each level is its local origin (the centroid) and distances are looser."""
        levels = list(T_C_L)
        if vertices_L is None:
            samples = [T_C_L[lv][:3, 3][None] for lv in levels]
            return cls(levels, samples, max_distance_m or 0.05)
        samples = [transform_points(T_C_L[lv], np.asarray(vertices_L[lv])) for lv in levels]
        return cls(levels, samples, max_distance_m or 0.015)

    def label_points(self, points_C: np.ndarray) -> np.ndarray:
        if len(points_C) == 0:
            return np.zeros(0, dtype=np.uint8)
        dist, idx = self._tree.query(points_C, k=1)
        labels = self._owner[idx]
        labels[dist > self.max_distance_m] = UNASSIGNED
        return labels

    def label_mask(self, mask: np.ndarray, T_C_U: np.ndarray, spacing_m: tuple[float, float]) -> np.ndarray:
        """Label image (uint8) of one frame's bone mask at its pose."""
        out = np.zeros(mask.shape, dtype=np.uint8)
        rc, points_U = pixel_points_U(mask, spacing_m)
        out[rc[:, 0], rc[:, 1]] = self.label_points(transform_points(T_C_U, points_U))
        return out


def unlabelled(mask: np.ndarray) -> np.ndarray:
    """Label image with every bone pixel UNASSIGNED (no model, or no pose yet)."""
    return np.where(mask, UNASSIGNED, 0).astype(np.uint8)
