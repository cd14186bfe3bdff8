"""Bone segmentation: classical detector on synthetic frames, U-Net on simulated ones, labels."""

from __future__ import annotations

import numpy as np
import pytest

from spinemotion.config import PerceptionConfig
from spinemotion.errors import ProtocolError
from spinemotion.geometry import make_T
from spinemotion.perception.metrics import dice, surface_distances_m
from spinemotion.perception.segmentation import (
    UNASSIGNED,
    ClassicalSegmenter,
    VertebraLabeller,
    get_segmenter,
    unlabelled,
)

SPACING = (0.15e-3, 0.27e-3)


def synthetic_frame(rng: np.random.Generator, shape=(256, 256)) -> tuple[np.ndarray, np.ndarray]:
    """Speckle, a bright curved echo with a dark shadow below it, over the middle columns."""
    h, w = shape
    rows = np.arange(h)[:, None]
    cols = np.arange(w)
    surface = (110 + 12 * np.sin(cols / 40.0)).astype(int)
    bone = (cols > 40) & (cols < 200)
    speckle = rng.rayleigh(1.0, shape) * 45
    image = speckle.copy()
    below = rows > surface[None, :] + 3
    image[below & bone[None, :]] *= 0.12
    for dy in range(3):
        image[surface[bone] + dy, cols[bone]] = 230
    truth = np.zeros(shape, bool)
    truth[surface[bone], cols[bone]] = True
    return np.clip(image, 0, 255).astype(np.uint8), truth


def test_classical_finds_the_echo_with_a_shadow():
    rng = np.random.default_rng(1)
    image, truth = synthetic_frame(rng)
    seg = ClassicalSegmenter().segment(image, SPACING)
    assert seg.method == "classical" and seg.mask.shape == image.shape
    dist = surface_distances_m(seg.mask, truth, SPACING)
    assert dist["mean_pred_to_true_m"] < 0.4e-3
    found_cols = np.flatnonzero(seg.mask.any(axis=0))
    assert np.isin(np.arange(45, 195), found_cols).mean() > 0.9
    assert not seg.mask[:, :30].any()  # speckle without a shadow is not bone


def test_classical_sees_nothing_in_plain_speckle():
    rng = np.random.default_rng(2)
    image = np.clip(rng.rayleigh(1.0, (200, 160)) * 45, 0, 255).astype(np.uint8)
    assert ClassicalSegmenter().segment(image, SPACING).mask.sum() < 30


def test_classical_puts_the_surface_at_the_echo_peak_not_its_tail():
    """An echo like the simulator's (a pulse centred on the surface, a long tail into the bone): the
    ridge of the smoothed profile lies below the surface; the mask starts at the pulse's peak."""
    rng = np.random.default_rng(3)
    h, w = 256, 200
    rows = np.arange(h, dtype=np.float32)[:, None]
    surface = 100.0 + 8 * np.sin(np.arange(w) / 30.0)
    u = rows - surface[None, :]
    echo = np.where(
        u < 0,
        np.exp(-0.5 * (u / 0.6) ** 2),
        np.maximum(np.exp(-0.5 * (u / 0.6) ** 2), 0.6 * np.exp(-u / 3.7)),
    )
    image = rng.rayleigh(1.0, (h, w)) * 40 * np.where(u > 12, 0.1, 1.0) + 210 * echo
    seg = ClassicalSegmenter().segment(np.clip(image, 0, 255).astype(np.uint8), SPACING)
    found = np.flatnonzero(seg.mask.any(axis=0))
    top = np.argmax(seg.mask, axis=0)[found]
    assert len(found) > 0.9 * w
    assert np.mean(np.abs(top - np.rint(surface[found])) <= 0.5) > 0.9


@pytest.mark.parametrize(
    "bad", [np.zeros((10,), np.uint8), np.zeros((64, 64), np.float32), np.zeros((64, 64, 3), np.uint8)]
)
def test_bad_frames_raise_a_protocol_error(bad):
    for method in ("classical", "unet"):
        with pytest.raises(ProtocolError, match="frame"):
            get_segmenter(PerceptionConfig(), method).segment(bad, SPACING)


def test_unet_runs_on_any_size_and_finds_the_synthetic_echo():
    unet = get_segmenter(PerceptionConfig(segmenter="unet"))
    rng = np.random.default_rng(4)
    image, truth = synthetic_frame(rng, shape=(250, 190))  # not a multiple of 16: padded and cropped
    seg = unet.segment(image, SPACING)
    assert seg.mask.shape == image.shape and seg.probability.dtype == np.float32
    assert 0.0 <= seg.probability.min() and seg.probability.max() <= 1.0
    # trained on simulated frames only, it still puts the surface on this unseen kind of echo
    assert surface_distances_m(seg.mask, truth, SPACING)["mean_pred_to_true_m"] < 0.5e-3


def test_dice_and_surface_distance_are_exact_on_known_masks():
    a = np.zeros((50, 50), bool)
    a[10, 5:45] = True
    b = np.roll(a, 2, axis=0)
    assert dice(a, a) == 1.0 and dice(a, b) == 0.0
    d = surface_distances_m(b, a, (1e-3, 0.5e-3))
    assert d["mean_pred_to_true_m"] == pytest.approx(1e-3)
    assert d["assd_m"] == pytest.approx(1e-3)


def test_vertebra_labels_follow_the_model_levels_through_the_pose():
    # two "vertebrae" as point sets 3 cm apart along z in C; the frame plane cuts the upper one
    upper = np.column_stack([np.linspace(-0.01, 0.01, 50), np.zeros(50), np.full(50, 0.03)])
    lower = upper - np.array([0, 0, 0.03])
    labeller = VertebraLabeller(["L1", "L2"], [upper, lower], max_distance_m=0.01)
    mask = np.zeros((40, 200), bool)
    mask[20, :] = True
    spacing = (0.1e-3, 0.1e-3)
    T_C_U = make_T(t=[-0.01, -0.002, 0.03])  # image x along C x, depth along C y, at the upper level
    labels = labeller.label_mask(mask, T_C_U, spacing)
    assert set(np.unique(labels[mask])) == {1}
    T_far = make_T(t=[-0.01, 0.05, 0.03])  # 5 cm away from every vertebra: unassigned
    assert set(np.unique(labeller.label_mask(mask, T_far, spacing)[mask])) == {UNASSIGNED}
    assert set(np.unique(unlabelled(mask)[mask])) == {UNASSIGNED}
