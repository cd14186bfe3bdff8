"""What every bone segmenter returns, and the interface they share.

A segmenter turns one B-mode frame into a bone-surface mask (the bright first echo of bone along each
scan line, the structure that registration needs) plus the per-pixel probability it thresholded.
Vertebra labels are added afterwards from the frame's pose (see `labelling`), because one axial frame
alone cannot tell L2 from L3.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from spinemotion.errors import ProtocolError


@dataclass(frozen=True)
class BoneSegmentation:
    mask: np.ndarray  # (H, W) bool, bone surface pixels
    probability: np.ndarray  # (H, W) float32 in [0, 1]
    method: str  # "unet", "classical"


class Segmenter(Protocol):
    method: str

    def segment(self, image: np.ndarray, spacing_m: tuple[float, float]) -> BoneSegmentation:
        """Bone surface of one 8-bit frame; spacing is (m per column, m per row)."""
        ...


def check_frame(image: np.ndarray, where: str = "frame") -> np.ndarray:
    """A 2D uint8 image, or ProtocolError naming what is wrong (bad input must never crash a loop)."""
    image = np.asarray(image)
    if image.ndim != 2 or min(image.shape) < 8:
        raise ProtocolError(
            f"{where}: expected a 2D grey image of at least 8x8 pixels, got shape {image.shape}"
        )
    if image.dtype != np.uint8:
        raise ProtocolError(f"{where}: expected uint8 pixels, got {image.dtype}")
    return image


def clean_mask(mask: np.ndarray, min_area_px: int) -> np.ndarray:
    """Drops connected blobs smaller than `min_area_px` (speckle that happened to look like bone)."""
    import cv2

    count, labels, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    keep = np.zeros(count, dtype=bool)
    keep[1:] = stats[1:, cv2.CC_STAT_AREA] >= min_area_px
    return keep[labels]
