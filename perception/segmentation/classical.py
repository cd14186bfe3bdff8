"""Classical bone-surface detection: no model file, one pass of vectorised array operations.

Per scan line (image column) the bone surface is the strong echo that has an acoustic shadow below
it. Following Foroughi et al. (2007, "Ultrasound bone segmentation using dynamic programming"), the
bone probability of a pixel is the product of (a) its smoothed intensity, (b) a ridge response along
depth (negative second derivative of a Gaussian: a thin bright line) and (c) a shadow term, one minus
the mean intensity below it. Each column keeps its single most probable pixel when that beats the
threshold, so speckle blobs that are bright but not shadowing drop out; a run of columns must be
wide enough to count as bone. scikit-image and OpenCV have no bone detector, hence this module.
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
    min_depth_m: float = 2e-3  # ignore the skin/near-field ring-down
    threshold: float = 0.15  # on the normalised probability
    min_width_m: float = 3.0e-3  # narrower bone runs are dropped (tuned on the val split)
    thickness_m: float = 0.5e-3  # the mask is drawn this thick around the detected surface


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
        rows = np.argmax(prob, axis=0)
        cols = np.arange(prob.shape[1])
        hit = prob[rows, cols] > p.threshold
        mask = np.zeros(prob.shape, dtype=bool)
        half = max(round(0.5 * p.thickness_m / sy), 0)
        for dy in range(-half, half + 1):  # a handful of offsets, not a loop over pixels
            mask[np.clip(rows[hit] + dy, 0, prob.shape[0] - 1), cols[hit]] = True
        min_width_px = max(round(p.min_width_m / sx), 1)
        mask = clean_mask(mask, min_area_px=min_width_px * (2 * half + 1))
        return BoneSegmentation(mask=mask, probability=prob, method=self.method)


def _mean_below(img: np.ndarray, gap_px: int, depth_px: int) -> np.ndarray:
    """Mean intensity of rows [y + gap, y + gap + depth) for every pixel, by a cumulative sum."""
    h = img.shape[0]
    cum = np.vstack([np.zeros((1, img.shape[1]), np.float32), np.cumsum(img, axis=0, dtype=np.float32)])
    start = np.minimum(np.arange(h) + gap_px, h)
    stop = np.minimum(start + max(depth_px, 1), h)
    count = np.maximum(stop - start, 1)[:, None]
    mean = (cum[stop] - cum[start]) / count
    mean[stop == start] = 0.0  # nothing below the last rows: treat as shadow
    return mean
