"""Optical flow (RAFT through ONNX Runtime, DIS) and the L1 displacement tracker."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from spinemotion.config import PerceptionConfig, load_config
from spinemotion.errors import DeviceInitError, ProtocolError
from spinemotion.perception.flow import DisFlow, DisplacementTracker, get_flow, region_displacement
from spinemotion.perception.flow.raft import RaftFlow
from spinemotion.perception.flow.tracker import region_of


def speckle(rng: np.random.Generator, shape=(256, 256), sigma=(1.2, 1.2)) -> np.ndarray:
    """Smooth-ish speckle texture in float (so it can be shifted by sub-pixel amounts); `sigma` is
    the (lateral, axial) blur in pixels."""
    raw = rng.rayleigh(1.0, (shape[0] + 40, shape[1] + 40)).astype(np.float32)
    return cv2.GaussianBlur(raw, (0, 0), sigmaX=sigma[0], sigmaY=sigma[1]) * 90


def shifted(texture: np.ndarray, dx: float, dy: float, shape=(256, 256)) -> np.ndarray:
    """The texture moved by (dx, dy) pixels, cropped to `shape`, as uint8."""
    M = np.float32([[1, 0, dx], [0, 1, dy]])
    moved = cv2.warpAffine(texture, M, texture.shape[::-1], flags=cv2.INTER_CUBIC)
    return np.clip(moved[20 : 20 + shape[0], 20 : 20 + shape[1]], 0, 255).astype(np.uint8)


# RAFT sees B-mode-like speckle (wider than tall, as the simulator's: its rows decorrelate within
# 1-2 px, its columns over ~4) and is held to 0.6 px: the committed RAFT-small carries a bias of up
# to ~0.4 px on a pure translation (its model card); how well it tracks is `eval flow`'s job.
CASES = {"dis": ((1.2, 1.2), 0.35), "raft": ((2.0, 0.8), 0.6)}


@pytest.mark.parametrize("method", ["dis", "raft"])
def test_flow_recovers_a_known_shift_of_any_frame_size(method):
    rng = np.random.default_rng(5)
    flow_est = get_flow(PerceptionConfig(), method)
    sigma, tolerance = CASES[method]
    for shape in ((256, 256), (250, 190)):  # the second is padded to a multiple of 8 and cropped back
        for dx, dy in ((2.5, -1.0), (0.0, 1.5)):
            tex = speckle(rng, shape, sigma)
            flow = flow_est.flow(shifted(tex, 0, 0, shape), shifted(tex, dx, dy, shape))
            assert flow.shape == (*shape, 2) and flow.dtype == np.float32
            inner = flow[30:-30, 30:-30].reshape(-1, 2)
            assert np.median(inner, axis=0) == pytest.approx([dx, dy], abs=tolerance), (shape, dx, dy)


def test_raft_follows_axial_motion_both_ways():
    """The first committed RAFT-small answered ~0 to any depth shift; this one must follow it to
    0.35 px, with no more than its documented lateral bias."""
    rng = np.random.default_rng(6)
    tex = speckle(rng, sigma=CASES["raft"][0])
    raft = get_flow(PerceptionConfig(), "raft")
    for dy in (-3.0, -1.0, 2.0):
        flow = raft.flow(shifted(tex, 0, 0), shifted(tex, 0.0, dy))
        dx_est, dy_est = np.median(flow[30:-30, 30:-30].reshape(-1, 2), axis=0)
        assert dy_est == pytest.approx(dy, abs=0.35) and abs(dx_est) < CASES["raft"][1], dy


def test_the_dis_preset_comes_from_the_config():
    assert get_flow(PerceptionConfig(), "dis").preset == "medium"  # the baseline RAFT is judged by
    assert get_flow(PerceptionConfig(dis_preset="fast"), "dis").preset == "fast"
    with pytest.raises(ValueError, match="dis_preset"):
        PerceptionConfig(dis_preset="slow")


def test_the_dis_patch_stride_comes_from_the_config_and_changes_the_flow():
    """The preset's own stride by default (medium's 3: the baseline RAFT is judged by); the mock
    rig's 4. Both follow a shift, with different flows."""
    preset = get_flow(PerceptionConfig(), "dis")
    mock = get_flow(load_config("configs/mock.yaml").perception, "dis")
    assert (preset.patch_stride, mock.patch_stride) == (3, 4)
    tex = speckle(np.random.default_rng(7))
    a, b = shifted(tex, 0, 0), shifted(tex, 1.5, -2.0)
    flows = [np.median(f.flow(a, b)[30:-30, 30:-30].reshape(-1, 2), axis=0) for f in (preset, mock)]
    for dx, dy in flows:
        assert dx == pytest.approx(1.5, abs=0.2) and dy == pytest.approx(-2.0, abs=0.2)
    assert not np.array_equal(preset.flow(a, b), mock.flow(a, b))  # the setting reaches OpenCV
    with pytest.raises(ValueError, match=r"patch stride 9 outside 1\.\.8"):
        DisFlow("medium", patch_stride=9)
    with pytest.raises(ValueError, match="dis_patch_stride"):  # in the config: when it is loaded
        PerceptionConfig(dis_patch_stride=9)


def test_flow_refuses_mismatched_frames():
    with pytest.raises(ProtocolError, match="one size"):
        DisFlow().flow(np.zeros((64, 64), np.uint8), np.zeros((64, 32), np.uint8))


def test_a_user_raft_onnx_with_another_input_face_is_checked(tmp_path):
    bad = tmp_path / "not_raft.onnx"
    bad.write_bytes(b"not an onnx file")
    with pytest.raises(DeviceInitError, match="cannot load"):
        RaftFlow(bad)
    with pytest.raises(DeviceInitError, match="not found"):
        RaftFlow(tmp_path / "missing.onnx")


def test_region_median_ignores_a_minority_of_wrong_vectors():
    flow = np.zeros((50, 50, 2), np.float32)
    flow[..., 0] = 1.5
    rng = np.random.default_rng(0)
    wrong = rng.random((50, 50)) < 0.3
    flow[wrong] = rng.normal(0, 20, (wrong.sum(), 2))
    region = np.zeros((50, 50), bool)
    region[10:40, 10:40] = True
    d, n = region_displacement(flow, region)
    assert n == 900 and d == pytest.approx([1.5, 0.0], abs=0.3)
    assert region_displacement(flow, np.zeros_like(region)) is None


def test_region_band_reaches_above_and_below_the_surface():
    mask = np.zeros((40, 40), bool)
    mask[20, 20] = True
    rows, cols = np.nonzero(region_of(mask, (0.5e-3, 0.5e-3), above_m=2e-3, below_m=1e-3, side_m=0.5e-3))
    assert (rows.min(), rows.max(), cols.min(), cols.max()) == (16, 22, 19, 21)


def test_tracker_integrates_the_bone_region_motion_in_metres():
    rng = np.random.default_rng(7)
    tex = speckle(rng)
    spacing = (0.15e-3, 0.27e-3)
    tracker = DisplacementTracker(DisFlow(), spacing)
    mask = np.zeros((256, 256), bool)
    mask[120:123, 60:200] = True
    steps = []
    for i in range(6):  # the texture moves 1.5 px right per frame
        steps.append(tracker.update(shifted(tex, 1.5 * i, 0.0), mask, i))
    assert steps[0] is None and all(s.valid for s in steps[1:])
    assert tracker.total_m == pytest.approx([5 * 1.5 * spacing[0], 0.0], abs=0.4 * spacing[0])
    # no bone in the earlier frame: the step is flagged and adds nothing
    step = tracker.update(shifted(tex, 9.0, 0.0), np.zeros_like(mask), 6)
    step = tracker.update(shifted(tex, 10.5, 0.0), mask, 7)
    assert not step.valid and tracker.invalid_steps == 1


class BiasedFlow:
    """DIS plus a constant error per pair: what a sum of steps keeps and a direct measurement does not."""

    method = "dis_biased"

    def __init__(self, bias_px: float) -> None:
        self.dis, self.bias_px = DisFlow(), bias_px

    def flow(self, previous: np.ndarray, current: np.ndarray) -> np.ndarray:
        out = self.dis.flow(previous, current)
        out[..., 0] += self.bias_px
        return out


def test_the_sum_sheds_its_drift_each_time_the_bone_returns_to_the_first_frame():
    rng = np.random.default_rng(3)
    tex = speckle(rng)
    spacing = (0.15e-3, 0.27e-3)
    mask = np.zeros((256, 256), bool)
    mask[120:123, 60:200] = True
    swing = [*range(0, 12), *range(12, 0, -1)] * 3 + [0]  # 0 -> 12 px -> 0, three times
    totals = {}
    for search, every in ((None, 1), (2.0e-3, 1), (2.0e-3, 4)):
        tracker = DisplacementTracker(BiasedFlow(0.3), spacing, anchor_search_m=search, anchor_every=every)
        for i, x in enumerate(swing):
            tracker.update(shifted(tex, float(x), 0.0), mask, i)
        totals[search, every] = (tracker.total_m[0] / spacing[0], tracker.reanchors)
    assert totals[None, 1] == (pytest.approx(0.3 * (len(swing) - 1), abs=0.5), 0)  # 21.6 px of drift
    back_px, reanchors = totals[2.0e-3, 1]
    assert abs(back_px) < 0.5 and reanchors >= 3  # once a cycle at least; the anchor's own bias only
    back_px, reanchors = totals[2.0e-3, 4]  # tried on every 4th frame: at most 3 steps' bias since
    assert abs(back_px) < 0.5 + 3 * 0.3 and reanchors >= 3
