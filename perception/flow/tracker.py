"""The paper's live tracker: the probe held on L1 in the axial plane; for every frame pair the
in-plane displacement of the vertebra is the robust median of the flow inside its bone region,
and the displacements are integrated over time.

The region is the vertebra's segmented bone surface in the earlier frame of the pair, widened by a
small band (the echo and the tissue right above it move with the bone; the shadow below carries no
texture to follow). The median ignores the part of the region whose flow is wrong (speckle
decorrelation, a spurious echo); a pair with too few region pixels adds nothing and is flagged.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from spinemotion.perception.flow.base import FlowEstimator, check_pair


@dataclass(frozen=True)
class TrackStep:
    stamp_ns: int
    step_m: np.ndarray  # (2,) displacement over this pair in U (x lateral, y depth), metres
    total_m: np.ndarray  # (2,) integrated since reset
    pixels: int  # flow vectors in the region
    valid: bool


def region_of(
    mask: np.ndarray,
    spacing_m: tuple[float, float],
    above_m: float = 1.5e-3,
    below_m: float = 1.0e-3,
    side_m: float = 0.5e-3,
) -> np.ndarray:
    """The bone surface widened by a band above, below and to the sides (boolean image)."""
    sx, sy = spacing_m
    up, down, side = round(above_m / sy), round(below_m / sy), round(side_m / sx)
    kernel = np.ones((up + down + 1, 2 * side + 1), np.uint8)
    # anchor so that the band reaches `up` rows above and `down` rows below each bone pixel
    return cv2.dilate(mask.astype(np.uint8), kernel, anchor=(side, down)).astype(bool)


def region_displacement(
    flow: np.ndarray, region: np.ndarray, min_pixels: int = 20
) -> tuple[np.ndarray, int] | None:
    """Median flow (dx, dy) in pixels inside `region`, or None with fewer than `min_pixels` vectors."""
    vectors = flow[region]
    if len(vectors) < min_pixels:
        return None
    return np.median(vectors, axis=0), len(vectors)


def region_box(
    region: np.ndarray, margin_px: int, min_size_px: int = 32
) -> tuple[slice, slice] | None:
    """Rows and columns of the region's bounding box widened by `margin_px` (at least `min_size_px`
    on a side, within the image); None for an empty region."""
    rows, cols = np.nonzero(region.any(axis=1))[0], np.nonzero(region.any(axis=0))[0]
    if len(rows) == 0:
        return None
    out = []
    for lo, hi, size in ((rows[0], rows[-1] + 1, region.shape[0]), (cols[0], cols[-1] + 1, region.shape[1])):
        grow = max(margin_px, (min_size_px - (hi - lo) + 1) // 2)
        out.append(slice(max(0, lo - grow), min(size, hi + grow)))
    return out[0], out[1]


class DisplacementTracker:
    """Integrates the region's in-plane motion frame by frame; `update` per new frame.

    With `crop_margin_px`, the flow is computed on the region's bounding box widened by that margin
    only (the region is all the median reads): DIS then costs ~1 ms per pair instead of ~10 ms on a
    256x256 frame. The margin is well beyond one frame's motion (a few px at 30 Hz) and DIS's patch.
    """

    def __init__(
        self,
        flow: FlowEstimator,
        spacing_m: tuple[float, float],
        min_pixels: int = 20,
        crop_margin_px: int | None = 24,
    ) -> None:
        self.flow = flow
        self.spacing = np.asarray(spacing_m, dtype=float)
        self.min_pixels = int(min_pixels)
        self.crop_margin_px = crop_margin_px
        self.reset()

    def reset(self) -> None:
        self._previous: np.ndarray | None = None
        self._region: np.ndarray | None = None
        self.total_m = np.zeros(2)
        self.invalid_steps = 0

    def update(self, image: np.ndarray, bone_mask: np.ndarray, stamp_ns: int) -> TrackStep | None:
        """Adds the pair (previous frame, this frame); None for the first frame after a reset."""
        previous, region = self._previous, self._region
        self._previous = image
        self._region = region_of(bone_mask, tuple(self.spacing))
        if previous is None:
            return None
        check_pair(previous, image)  # before cropping: a size mismatch is named, not cropped away
        margin = self.crop_margin_px
        box = (slice(None), slice(None)) if margin is None else region_box(region, margin)
        found = None
        if box is not None:
            flow = self.flow.flow(np.ascontiguousarray(previous[box]), np.ascontiguousarray(image[box]))
            found = region_displacement(flow, region[box], self.min_pixels)
        if found is None:
            self.invalid_steps += 1
            return TrackStep(stamp_ns, np.zeros(2), self.total_m.copy(), 0, False)
        step_px, pixels = found
        step_m = step_px * self.spacing
        self.total_m = self.total_m + step_m
        return TrackStep(stamp_ns, step_m, self.total_m.copy(), pixels, True)
