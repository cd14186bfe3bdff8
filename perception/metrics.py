"""Segmentation and flow scores (Dice, bone-surface distance, end-point error), in SI units."""

from __future__ import annotations

import numpy as np
from scipy import ndimage


def dice(pred: np.ndarray, truth: np.ndarray) -> float:
    pred, truth = pred.astype(bool), truth.astype(bool)
    total = pred.sum() + truth.sum()
    return 1.0 if total == 0 else float(2.0 * (pred & truth).sum() / total)


def top_surface(mask: np.ndarray) -> np.ndarray:
    """The first (shallowest) mask pixel of each column: the bone surface a label band starts at."""
    mask = mask.astype(bool)
    first = np.argmax(mask, axis=0)
    out = np.zeros_like(mask)
    cols = np.flatnonzero(mask.any(axis=0))
    out[first[cols], cols] = True
    return out


def surface_distances_m(
    pred: np.ndarray, truth: np.ndarray, spacing_m: tuple[float, float]
) -> dict[str, float]:
    """Distances between the predicted and the true bone surface (each the top edge of its mask per
    column), in metres: mean predicted → true, mean true → predicted, and their average (ASSD).
    NaN where either side is empty (no bone to compare)."""
    p, t = top_surface(pred), top_surface(truth)
    if not p.any() or not t.any():
        nan = float("nan")
        return {"mean_pred_to_true_m": nan, "mean_true_to_pred_m": nan, "assd_m": nan}
    sampling = (spacing_m[1], spacing_m[0])  # (rows, cols)
    to_t = ndimage.distance_transform_edt(~t, sampling=sampling)
    to_p = ndimage.distance_transform_edt(~p, sampling=sampling)
    a, b = float(to_t[p].mean()), float(to_p[t].mean())
    return {
        "mean_pred_to_true_m": a,
        "mean_true_to_pred_m": b,
        "assd_m": float((to_t[p].sum() + to_p[t].sum()) / (p.sum() + t.sum())),
    }


def end_point_error(flow: np.ndarray, truth: np.ndarray, region: np.ndarray | None = None) -> float:
    epe = np.linalg.norm(flow - truth, axis=-1)
    return float(epe.mean() if region is None else epe[region].mean())
