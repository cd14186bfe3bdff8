"""The perception pipeline's live tracking: the U-Net on every k-th frame, in line or in the background."""

from __future__ import annotations

import cv2
import numpy as np

from spinemotion.config import CalibrationConfig, PerceptionConfig
from spinemotion.perception.pipeline import PerceptionPipeline, chain_from_config

SPACING = (0.15e-3, 0.27e-3)
BONE_ROW = 110  # of frame 0; frame k shows the scene moved down by k pixels


def moving_scene(frames: int) -> list[np.ndarray]:
    """Speckle with a bright flat echo and its shadow over the middle columns, moving down 1 px a frame."""
    rng = np.random.default_rng(3)
    h, w = 256 + frames, 256
    scene = cv2.GaussianBlur(rng.rayleigh(1.0, (h, w)).astype(np.float32), (0, 0), 1.2) * 60
    scene[BONE_ROW + frames + 4 :, 40:216] *= 0.12
    scene[BONE_ROW + frames : BONE_ROW + frames + 3, 40:216] = 230
    scene = np.clip(scene, 0, 255).astype(np.uint8)
    return [np.ascontiguousarray(scene[frames - k : frames - k + 256]) for k in range(frames)]


def tracking_pipeline(background: bool) -> tuple[PerceptionPipeline, list[int]]:
    config = PerceptionConfig(segmenter="classical", track_segment_every=3)
    pipeline = PerceptionPipeline(config, chain_from_config(CalibrationConfig()))
    pipeline.segment_in_background = background
    calls: list[int] = []
    segment = pipeline.segmenter.segment
    pipeline.segmenter.segment = lambda image, spacing: calls.append(1) or segment(image, spacing)
    pipeline.start_tracking()
    return pipeline, calls


def bone_row(labels: np.ndarray) -> float:
    return float(np.median(np.nonzero(labels[:, 60:200])[0]))


def test_in_line_the_segmenter_runs_on_every_kth_tracked_frame():
    pipeline, calls = tracking_pipeline(background=False)
    results = [pipeline.process(image, SPACING, k * 33_000_000) for k, image in enumerate(moving_scene(7))]
    assert [r.method for r in results] == ["classical", *["classical+flow"] * 2] * 2 + ["classical"]
    assert len(calls) == 3 and not any(r.segment_later for r in results)


def test_in_the_background_the_path_never_waits_for_the_segmenter_and_its_mask_is_moved_on():
    frames = moving_scene(12)
    pipeline, calls = tracking_pipeline(background=True)
    results = [pipeline.process(frames[k], SPACING, k * 33_000_000) for k in range(7)]
    assert len(calls) == 1 and results[0].method == "classical"  # the first frame has no mask to carry
    assert all(r.method == "classical+flow" for r in results[1:])
    assert [k for k, r in enumerate(results) if r.segment_later] == [3, 6]
    total_px = pipeline.tracker.total_m / np.asarray(SPACING)
    assert abs(total_px[1] - 6.0) < 0.5 and abs(total_px[0]) < 0.5  # DIS followed the scene down

    # frame 3's mask arrives from the background three frames late: it is moved by frames 3 -> 6
    row_0 = bone_row(results[0].labels)
    mask_3 = pipeline.segmenter.segment(frames[3], SPACING).mask
    assert abs(bone_row(mask_3) - (row_0 + 3)) <= 1
    assert pipeline.adopt_segmentation(mask_3, SPACING, 3 * 33_000_000)
    following = pipeline.process(frames[7], SPACING, 7 * 33_000_000)
    assert abs(bone_row(following.labels) - (row_0 + 6)) <= 1  # carried to frame 6, the last tracked
    assert pipeline.counters["segmentations_adopted"] == 1

    pipeline.stop_tracking()  # a mask of a frame of a tracking run that ended is dropped and counted
    assert not pipeline.adopt_segmentation(mask_3, SPACING, 3 * 33_000_000)
    assert pipeline.counters["segmentations_stale"] == 1
