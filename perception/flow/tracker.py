"""The paper's live tracker: the probe held on L1 in the axial plane; for every frame pair the
in-plane displacement of the vertebra is the robust median of the flow inside its bone region,
and the displacements are integrated over time.

The region is the vertebra's segmented bone surface in the earlier frame of the pair, widened by a
small band (the echo and the tissue right above it move with the bone; the shadow below carries no
texture to follow). The median ignores the part of the region whose flow is wrong (speckle
decorrelation, a spurious echo); a pair with too few region pixels adds nothing and is flagged.

A sum of per-pair steps drifts: each step's small error stays in it (0.4-1.5 mm per 6 s swing with
DIS, `eval hold`; 0.10 -> 2.12 mm of pose error over a 30-minute hold on the mock rig). The tracker keeps its
first frame as an anchor, and whenever the sum says the bone is back near it, it measures the flow
from the anchor directly: within 0.5 mm of it DIS is good to ~0.02 mm, and that measurement replaces
the sum. A bend that passes through where tracking began (a patient swinging through neutral) thus
sheds the drift each time; one that never returns tracks as the plain sum does.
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
    anchored: bool = False  # the total was measured from the anchor, not summed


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


@dataclass(frozen=True)
class Anchor:
    """The frame the sum is re-measured against: its image, its region and the total there."""

    image: np.ndarray
    region: np.ndarray
    total_m: np.ndarray


class DisplacementTracker:
    """Integrates the region's in-plane motion frame by frame; `update` per new frame.

    With `crop_margin_px`, the flow is computed on the region's bounding box widened by that margin
    only (the region is all the median reads): DIS then costs ~1 ms per pair instead of ~10 ms on a
    256x256 frame. The margin is well beyond one frame's motion (a few px at 30 Hz) and DIS's patch.

    The anchor (module docstring) is tried while the sum is within `anchor_search_m` of it, which
    allows for the drift since the last re-anchoring, and adopted when its own flow is within
    `anchor_accept_m`, where that flow is far more accurate than the sum; `anchor_search_m=None`
    turns it off. Each try costs one more flow (~4 ms: the region is most of the frame), so it is
    tried on every `anchor_every`-th frame near the anchor only: a pass through neutral still brings
    several (the sum adds ~0.02 mm a step in between).
    """

    def __init__(
        self,
        flow: FlowEstimator,
        spacing_m: tuple[float, float],
        min_pixels: int = 20,
        crop_margin_px: int | None = 24,
        anchor_search_m: float | None = 2.0e-3,
        anchor_accept_m: float = 0.5e-3,
        anchor_every: int = 4,
    ) -> None:
        self.flow = flow
        self.spacing = np.asarray(spacing_m, dtype=float)
        self.min_pixels = int(min_pixels)
        self.crop_margin_px = crop_margin_px
        self.anchor_search_m = anchor_search_m
        self.anchor_accept_m = anchor_accept_m
        self.anchor_every = max(1, int(anchor_every))
        self.reset()

    def reset(self) -> None:
        self._previous: np.ndarray | None = None
        self._region: np.ndarray | None = None
        self._anchor: Anchor | None = None
        self._near_anchor = 0  # frames near the anchor so far
        self.total_m = np.zeros(2)
        self.invalid_steps = 0
        self.reanchors = 0  # frames whose total came from the anchor's flow

    def update(self, image: np.ndarray, bone_mask: np.ndarray, stamp_ns: int) -> TrackStep | None:
        """Adds the pair (previous frame, this frame); None for the first frame after a reset."""
        previous, region = self._previous, self._region
        self._previous = image
        self._region = region_of(bone_mask, tuple(self.spacing))
        anchoring = self.anchor_search_m is not None
        if anchoring and self._anchor is None and self._region.sum() >= self.min_pixels:
            self._anchor = Anchor(image, self._region, self.total_m.copy())  # the first frame with bone
        if previous is None:
            return None
        check_pair(previous, image)  # before cropping: a size mismatch is named, not cropped away
        found = self._displacement(previous, region, image)
        if found is None:
            self.invalid_steps += 1
            return TrackStep(stamp_ns, np.zeros(2), self.total_m.copy(), 0, False)
        step_px, pixels = found
        total_m = self.total_m + step_px * self.spacing
        from_anchor = self._from_anchor(image, total_m)
        if from_anchor is not None:
            total_m = from_anchor
            self.reanchors += 1
        step_m, self.total_m = total_m - self.total_m, total_m
        return TrackStep(stamp_ns, step_m, self.total_m.copy(), pixels, True, from_anchor is not None)

    def _displacement(
        self, earlier: np.ndarray, region: np.ndarray, image: np.ndarray
    ) -> tuple[np.ndarray, int] | None:
        """Median flow (px) of `region` of `earlier` into `image`; None where too few vectors."""
        margin = self.crop_margin_px
        box = (slice(None), slice(None)) if margin is None else region_box(region, margin)
        if box is None:
            return None
        flow = self.flow.flow(np.ascontiguousarray(earlier[box]), np.ascontiguousarray(image[box]))
        return region_displacement(flow, region[box], self.min_pixels)

    def _from_anchor(self, image: np.ndarray, total_m: np.ndarray) -> np.ndarray | None:
        """The total measured from the anchor, where the sum says the bone is near it and the anchor's
        own flow agrees; else None (the sum stands)."""
        anchor = self._anchor
        if anchor is None or anchor.image is image:
            return None
        if np.linalg.norm(total_m - anchor.total_m) >= self.anchor_search_m:
            return None
        self._near_anchor += 1
        if (self._near_anchor - 1) % self.anchor_every:
            return None
        found = self._displacement(anchor.image, anchor.region, image)
        if found is None:
            return None
        offset_m = found[0] * self.spacing
        return anchor.total_m + offset_m if np.linalg.norm(offset_m) < self.anchor_accept_m else None
