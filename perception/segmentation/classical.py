"""Classical bone-surface detection: no model file, one pass of vectorised array operations.

Per scan line (image column) the bone surface is the strong echo that has an acoustic shadow below
it. Following Foroughi et al. (2007, "Ultrasound bone segmentation using dynamic programming"), the
bone probability of a pixel is the product of (a) its smoothed intensity, (b) a ridge response along
depth (negative second derivative of a Gaussian: a thin bright line) and (c) a shadow term, one minus
the mean intensity below it. Each column keeps its single most probable pixel when that beats the
threshold, so speckle blobs that are bright but not shadowing drop out; a run of columns must be
wide enough, and probable enough on average, to count as bone. The ridge of the smoothed profile
lies below the surface (the echo's tail into bone drags it down), so each column's surface is then
put at the echo's own peak just above it: the reflecting interface is where the pulse is centred,
not its leading edge (half a pulse higher) nor the ridge. scikit-image and OpenCV have no bone
detector, hence this module.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from spinemotion.perception.segmentation.base import BoneSegmentation, check_frame, clean_mask


@dataclass(frozen=True)
class ClassicalParams:
    smooth_m: float = 0.3e-3  # Gaussian blur before everything (speckle suppression)
    ridge_m: float = 0.5e-3  # scale of the ridge detector along depth
    shadow_gap_m: float = 1.5e-3  # skip the echo's own tail before measuring the shadow
    shadow_depth_m: float = 10e-3  # how far below the echo the shadow is averaged
    min_depth_m: float = 5e-3  # ignore the near field (ring-down; no bone this close, val split)
    threshold: float = 0.15  # on the normalised probability
    min_width_m: float = 3.0e-3  # narrower bone runs are dropped (tuned on the val split)
    min_mean_probability: float = 0.25  # a run's mean probability (weak runs were speckle, val split)
    peak_above_m: float = 1.0e-3  # the echo peak is searched this far above the ridge ...
    peak_below_m: float = 0.5e-3  # ... and this far below it
    thickness_m: float = 0.8e-3  # the mask is drawn this thick below the surface (as bone labels are)


class ClassicalSegmenter:
    method = "classical"

    def __init__(self, params: ClassicalParams | None = None) -> None:
        self.params = params or ClassicalParams()

    def probability(self, image: np.ndarray, spacing_m: tuple[float, float]) -> np.ndarray:
        p = self.params
        sx, sy = spacing_m
        img = image.astype(np.float32) / 255.0
        img = cv2.GaussianBlur(
            img, (0, 0), sigmaX=max(p.smooth_m / sx, 0.5), sigmaY=max(p.smooth_m / sy, 0.5)
        )
        # ridge along depth: -d2/dy2 of a Gaussian, only where the profile is concave (bright line)
        sig = max(p.ridge_m / sy, 0.7)
        smooth = cv2.GaussianBlur(img, (1, 0), sigmaX=0.1, sigmaY=sig)
        ridge = np.maximum(-cv2.Sobel(smooth, cv2.CV_32F, 0, 2, ksize=3), 0.0)
        ridge /= float(ridge.max()) + 1e-6
        shadow = 1.0 - _mean_below(img, round(p.shadow_gap_m / sy), round(p.shadow_depth_m / sy))
        intensity = img / (float(img.max()) + 1e-6)
        prob = intensity * np.sqrt(ridge) * np.clip(shadow, 0.0, 1.0) ** 2
        prob[: round(p.min_depth_m / sy)] = 0.0
        return (prob / (float(prob.max()) + 1e-6)).astype(np.float32)

    def segment(self, image: np.ndarray, spacing_m: tuple[float, float]) -> BoneSegmentation:
        image = check_frame(image)
        p = self.params
        sx, sy = spacing_m
        prob = self.probability(image, spacing_m)
        cols = np.arange(prob.shape[1])
        rows = np.argmax(prob, axis=0)
        hit = prob[rows, cols] > p.threshold
        rows = self._echo_peak(image, rows, spacing_m)
        mask = np.zeros(prob.shape, dtype=bool)
        for dy in range(round(p.thickness_m / sy) + 1):  # a handful of offsets, not a loop over pixels
            mask[np.clip(rows[hit] + dy, 0, prob.shape[0] - 1), cols[hit]] = True
        min_width_px = max(round(p.min_width_m / sx), 1)
        mask = clean_mask(mask, min_area_px=min_width_px * (round(p.thickness_m / sy) + 1))
        mask = _drop_weak_runs(mask, prob[rows, cols], p.min_mean_probability)
        return BoneSegmentation(mask=mask, probability=prob, method=self.method)

    def _echo_peak(self, image: np.ndarray, ridge_rows: np.ndarray, spacing_m: tuple[float, float]):
        """Per column, the row of the brightest pixel near the ridge (lightly smoothed along the
        array, where the point-spread is wide, to steady it against speckle)."""
        p = self.params
        sx, sy = spacing_m
        img = cv2.GaussianBlur(image.astype(np.float32), (0, 0), sigmaX=max(p.smooth_m / sx, 0.5), sigmaY=0.1)
        offsets = np.arange(-round(p.peak_above_m / sy), round(p.peak_below_m / sy) + 1)
        window = np.clip(ridge_rows[None, :] + offsets[:, None], 0, image.shape[0] - 1)
        values = img[window, np.arange(image.shape[1])[None, :]]
        return window[np.argmax(values, axis=0), np.arange(image.shape[1])]


def _drop_weak_runs(mask: np.ndarray, column_probability: np.ndarray, min_mean: float) -> np.ndarray:
    """Drops connected runs whose columns' mean probability is below `min_mean`."""
    count, labels = cv2.connectedComponents(mask.astype(np.uint8), connectivity=8)
    if count <= 1:
        return mask
    rows, cols = np.nonzero(labels)
    ids = labels[rows, cols]
    total = np.bincount(ids, weights=column_probability[cols], minlength=count)
    mean = total / np.maximum(np.bincount(ids, minlength=count), 1)
    keep = mean >= min_mean
    keep[0] = False
    return keep[labels]


def _mean_below(img: np.ndarray, gap_px: int, depth_px: int) -> np.ndarray:
    """Mean intensity of rows [y + gap, y + gap + depth) for every pixel, by a cumulative sum."""
    h = img.shape[0]
    cum = np.vstack([np.zeros((1, img.shape[1]), np.float32), np.cumsum(img, axis=0, dtype=np.float32)])
    # near the bottom the window shrinks to the rows that are there, at least the last one: an echo
    # with nothing below it in the image has no shadow to confirm it (speckle there looked like bone)
    start = np.minimum(np.arange(h) + gap_px, h - 1)
    stop = np.maximum(np.minimum(start + max(depth_px, 1), h), start + 1)
    return (cum[stop] - cum[start]) / (stop - start)[:, None]
