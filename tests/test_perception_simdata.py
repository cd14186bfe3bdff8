"""The true motion that trains and scores the flow: it must say where the image content goes."""

from __future__ import annotations

import numpy as np
import pytest

from spinemotion.mock_hw.bmode import probe_pose
from spinemotion.perception import simdata


@pytest.fixture(scope="module")
def world():
    return simdata.make_world("procedural", 100, np.random.default_rng(3), vary_probe=False)


def _bone_depth_error_px(world, flow, frame0, frame1) -> float:
    """Where the flow sends each column's first bone hit of frame 0, against the depth at which the
    simulator (its own ray cast, not the flow) finds the bone in frame 1 at that column."""
    dy = world.sim.dy
    cols = np.flatnonzero((frame0.bone_level == 1) & np.isfinite(frame0.bone_depth_m))
    rows = frame0.bone_depth_m[cols] / dy
    at = np.clip(np.round(rows).astype(int), 0, flow.shape[0] - 1)
    to_cols = np.round(cols + flow[at, cols, 0]).astype(int)
    inside = (to_cols >= 0) & (to_cols < flow.shape[1])
    found = frame1.bone_depth_m[to_cols[inside]] / dy
    return float(np.nanmedian(np.abs(found - (rows + flow[at, cols, 1])[inside])))


# a lateral step barely changes the bone's depth at a column, so there it is only no worse
@pytest.mark.parametrize(("direction", "depth_error_ratio"), [("flexion", 0.8), ("left_lateral", 1.0)])
def test_true_flow_moves_the_bone_echo_with_its_vertebra(world, direction, depth_error_ratio):
    ph, sim = world.phantom, world.sim
    T = probe_pose(ph, ph.neutral()[ph.levels[0]][2, 3])
    poses0, poses1 = ph.pose_at(direction, 0.50), ph.pose_at(direction, 0.54)
    frame0, frame1 = sim.render_frame(T, poses0), sim.render_frame(T, poses1)
    tissue = simdata.true_flow(world, T, poses0, T, poses1)
    flow = simdata.true_flow(world, T, poses0, T, poses1, frame0)
    # the echo moves as far as its vertebra, farther than the blended tissue model says
    echo = frame0.label == 1
    axis = 1 if direction == "flexion" else 0
    assert abs(np.median(flow[echo][:, axis])) > 1.08 * abs(np.median(tissue[echo][:, axis])) > 1.0
    # and lands nearer to where the simulator draws the bone in the next frame
    bone_error = _bone_depth_error_px(world, flow, frame0, frame1)
    assert bone_error < depth_error_ratio * _bone_depth_error_px(world, tissue, frame0, frame1)
    # soft tissue well above the bone keeps the tissue model's motion
    top = int(np.nanmin(frame0.bone_depth_m) / sim.dy) - 10
    np.testing.assert_array_equal(flow[:top], tissue[:top])


def test_a_tracking_sequence_with_true_flow_has_the_same_frames():
    plain = simdata.tracking_sequence("procedural", 901, "flexion", duration_s=0.1, data_seed=5)
    with_flow = simdata.tracking_sequence(
        "procedural", 901, "flexion", duration_s=0.1, data_seed=5, with_true_flow=True
    )
    np.testing.assert_array_equal(plain.images, with_flow.images)
    assert plain.true_flows is None
    assert with_flow.true_flows.shape == (len(plain.images) - 1, *plain.images.shape[1:], 2)


def test_the_tracker_fed_true_flow_follows_a_lateral_bend():
    """`eval flow`'s reference: with each pair's true flow, the tracker's integration alone."""
    from spinemotion.perception.evaluation import _true_flow_track

    seq = simdata.tracking_sequence(
        "procedural", 901, "left_lateral", duration_s=0.5, max_fraction=0.4, data_seed=5, with_true_flow=True
    )
    masks = [label == seq.level_index for label in seq.labels]
    est = _true_flow_track(seq, masks)
    assert est.shape == seq.true_disp_m.shape
    moved = abs(seq.true_disp_m[-1, 0])
    assert moved > 3e-3
    assert abs(est[-1, 0] - seq.true_disp_m[-1, 0]) < 0.05 * moved


def test_a_swinging_hold_goes_out_and_back_through_the_ramps_frames():
    """`eval hold`'s sequences: the bend's ramp, then back to neutral (where the truth is zero)."""
    ramp = simdata.tracking_sequence("procedural", 901, "left_lateral", duration_s=0.3, max_fraction=0.4,
                                     data_seed=5)
    swing = simdata.tracking_sequence("procedural", 901, "left_lateral", duration_s=0.3, max_fraction=0.4,
                                      data_seed=5, swings=1)
    assert len(swing.images) == 2 * len(ramp.images) - 1
    np.testing.assert_array_equal(swing.images[: len(ramp.images)], ramp.images)
    assert abs(swing.true_disp_m[len(ramp.images) - 1, 0]) > 1e-3
    assert np.abs(swing.true_disp_m[-1]).max() < 1e-6
