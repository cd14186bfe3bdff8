"""Simulated data for training and scoring perception: B-mode frames with bone labels, frame pairs
with their true dense motion, and L1 tracking sequences during a bend.

Everything comes from mock_hw's phantom and B-mode simulator, seeded, so a data set is reproduced
by its arguments alone. This module is a scorer and data source: it reads the simulator's ground
truth on purpose, and no runtime module of perception imports it (only training, eval and bench do).
Anatomy split: training uses procedural anatomies with their own seeds; validation holds out the
real meshes (../shared/anatomy/lumbar-L1-L5, when present) and unseen procedural seeds.
"""

from __future__ import annotations

import math
import zlib
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from spinemotion.geometry import inv, make_T, rotation_about, transform_points

SHARED_ANATOMY = Path(__file__).resolve().parents[1].parent / "shared" / "anatomy" / "lumbar-L1-L5"
TRAIN_SEEDS = tuple(range(100, 112))
VAL_SEEDS = (901, 902)


def held_out_anatomies() -> list[tuple[str, int]]:
    """(anatomy spec, seed) of the validation split: the real meshes when present, unseen seeds."""
    out = [("procedural", s) for s in VAL_SEEDS]
    if SHARED_ANATOMY.is_dir():
        out.insert(0, (str(SHARED_ANATOMY), 0))
    return out


def training_anatomies() -> list[tuple[str, int]]:
    return [("procedural", s) for s in TRAIN_SEEDS]


@dataclass
class World:
    """A phantom and its B-mode simulator (slow to build: a few seconds, reuse it)."""

    phantom: object
    sim: object


def make_world(anatomy: str, seed: int, rng: np.random.Generator, vary_probe: bool = True) -> World:
    from spinemotion.mock_hw.bmode import BModeSimulator, ProbeParams
    from spinemotion.mock_hw.phantom import Phantom, make_anatomy

    phantom = Phantom(make_anatomy(anatomy, seed=seed), seed=seed)
    probe = ProbeParams()
    if vary_probe:
        probe = ProbeParams(
            gain_db=float(rng.uniform(-8, 8)),
            dynamic_range_db=float(rng.uniform(45, 65)),
            tissue_echo=float(rng.uniform(0.025, 0.08)),
            tgc_compensation=float(rng.uniform(0.6, 1.1)),
            bone_specular=float(rng.uniform(0.6, 1.0)),
            bone_roughness=float(rng.uniform(0.2, 0.5)),
            lateral_fwhm_m=float(rng.uniform(0.45e-3, 0.8e-3)),
            spurious_echo_frame_fraction=0.05,
            depth_m=float(rng.uniform(0.065, 0.075)),
        )
    return World(phantom, BModeSimulator(phantom, probe=probe, seed=int(rng.integers(1 << 30))))


def random_bend(world: World, rng: np.random.Generator) -> dict[str, np.ndarray]:
    direction = str(rng.choice(["neutral", "left_lateral", "right_lateral", "flexion"]))
    return world.phantom.pose_at(direction, 0.0 if direction == "neutral" else float(rng.uniform(0, 1)))


def random_probe(
    world: World, poses: dict[str, np.ndarray], rng: np.random.Generator, transverse_fraction: float = 0.8
) -> np.ndarray:
    """T_P_U over a random level, offset, tilt, in-plane rotation and pressure."""
    from spinemotion.mock_hw.bmode import probe_pose

    ph = world.phantom
    level = ph.levels[int(rng.integers(len(ph.levels)))]
    z = poses[level][2, 3] + rng.uniform(-0.015, 0.015)
    orientation = "transverse" if rng.random() < transverse_fraction else "longitudinal"
    T = probe_pose(
        ph,
        z,
        y_P=float(rng.uniform(-0.008, 0.008)),
        orientation=orientation,
        press_m=float(rng.uniform(0, 0.003)),
        tilt_rad=math.radians(rng.uniform(-8, 8)),
    )
    centre = T[:3, 3] + T[:3, 0] * world.sim.probe.width_m / 2
    return rotation_about(T[:3, 1], math.radians(rng.uniform(-8, 8)), centre) @ T


def segmentation_frames(
    anatomy: str, seed: int, count: int, data_seed: int, frames_per_world: int = 40
) -> Iterator[tuple[np.ndarray, np.ndarray, tuple[float, float]]]:
    """(image, label, spacing) of `count` random frames of one anatomy."""
    rng = np.random.default_rng([data_seed, seed, zlib.crc32(anatomy.encode())])
    done = 0
    while done < count:
        world = make_world(anatomy, seed, rng)
        for _ in range(min(frames_per_world, count - done)):
            poses = random_bend(world, rng)
            image, label = world.sim.render(random_probe(world, poses, rng), poses)
            yield image, label, world.sim.probe.spacing_m
            done += 1


# --- motion ------------------------------------------------------------------------------------


def true_flow(
    world: World,
    T_P_U0: np.ndarray,
    poses0: dict,
    T_P_U1: np.ndarray,
    poses1: dict,
    frame0=None,
    step: int = 4,
) -> np.ndarray:
    """Dense true motion (H, W, 2) in pixels from frame 0 to frame 1, in-plane part only: where what
    each pixel of frame 0 shows is in frame 1.

    Soft tissue follows the phantom's own tissue model, which blends towards the still block: even
    next to a vertebra it moves less than the bone. The bone echo does not: where a scan line of
    frame 0 (`frame0`, its BModeFrame) meets bone, the rows the simulator's echo pulse and its tail
    dominate move rigidly with that vertebra. Deeper in the shadow the faint speckle is tissue again.
    Without `frame0` every pixel follows the tissue model.
    """
    import cv2

    sim, ph = world.sim, world.phantom
    H, W = sim.probe.rows, sim.probe.columns
    rr, cc = np.mgrid[0:H:step, 0:W:step]
    pts_U = np.stack([cc.ravel() * sim.dx, rr.ravel() * sim.dy, np.zeros(rr.size)], axis=1)
    p0 = transform_points(T_P_U0, pts_U)
    rest = ph.tissue_rest_points(p0, poses0)
    p1 = p0.copy()
    for _ in range(4):  # fixed point: the frame-1 position whose neutral position is `rest`
        p1 += rest - ph.tissue_rest_points(p1, poses1)
    u1 = transform_points(inv(T_P_U1), p1)
    coarse = np.stack([(u1[:, 0] - pts_U[:, 0]) / sim.dx, (u1[:, 1] - pts_U[:, 1]) / sim.dy], axis=1)
    coarse = coarse.reshape((*rr.shape, 2)).astype(np.float32)
    flow = cv2.resize(coarse, (W, H), interpolation=cv2.INTER_LINEAR)
    if frame0 is not None:
        _move_with_bone(flow, world, T_P_U0, poses0, T_P_U1, poses1, frame0)
    return flow


def _move_with_bone(flow, world: World, T_P_U0, poses0, T_P_U1, poses1, frame0) -> None:
    """Overwrites `flow` on each scan line's bone echo (from two pulse widths above the first bone
    hit to four tail lengths below it, where `BModeSimulator._specular_lines` outshines the speckle)
    with that vertebra's rigid motion."""
    sim, ph = world.sim, world.phantom
    H = flow.shape[0]
    rows = np.arange(H)[:, None]
    above_px, below_px = 2.0 * sim.sigma_axial_px, 4.0 * sim.probe.bone_tail_m / sim.dy
    for k, level in enumerate(ph.levels, start=1):
        cols = np.flatnonzero((frame0.bone_level == k) & np.isfinite(frame0.bone_depth_m))
        if cols.size == 0:
            continue
        hit = frame0.bone_depth_m[cols][None, :] / sim.dy
        r, c = np.nonzero((rows >= hit - above_px) & (rows <= hit + below_px))
        c = cols[c]
        pts_U = np.stack([c * sim.dx, r * sim.dy, np.zeros(r.size)], axis=1)
        moved = transform_points(inv(T_P_U1) @ poses1[level] @ inv(poses0[level]) @ T_P_U0, pts_U)
        flow[r, c, 0] = (moved[:, 0] - pts_U[:, 0]) / sim.dx
        flow[r, c, 1] = (moved[:, 1] - pts_U[:, 1]) / sim.dy


def flow_pairs(
    anatomy: str, seed: int, count: int, data_seed: int, max_step_px: float = 4.0, pairs_per_world: int = 40
) -> Iterator[tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
    """(image0, image1, flow 0→1 (H, W, 2) px, label0) for random bend steps and probe slides."""
    rng = np.random.default_rng([data_seed, seed, 7])
    done = 0
    while done < count:
        world = make_world(anatomy, seed, rng)
        ph, sim = world.phantom, world.sim
        for _ in range(min(pairs_per_world, count - done)):
            direction = str(rng.choice(["left_lateral", "right_lateral", "flexion"]))
            f0 = float(rng.uniform(0, 0.9))
            df = float(rng.uniform(-1, 1)) * rng.uniform(0.01, 0.08)
            poses0 = ph.pose_at(direction, f0)
            poses1 = ph.pose_at(direction, float(np.clip(f0 + df, 0, 1)))
            T0 = random_probe(world, poses0, rng, transverse_fraction=0.9)
            slide = rng.uniform(-1, 1, 2) * max_step_px * np.array([sim.dx, sim.dy])
            T1 = T0 @ make_T(t=[-slide[0], -slide[1] * 0.2, rng.normal(0, 0.05e-3)])
            frame0 = sim.render_frame(T0, poses0)
            img1, _ = sim.render(T1, poses1)
            yield frame0.image, img1, true_flow(world, T0, poses0, T1, poses1, frame0), frame0.label
            done += 1


@dataclass
class TrackingSequence:
    images: np.ndarray  # (T, H, W) uint8
    labels: np.ndarray  # (T, H, W) uint8, the simulator's bone labels
    stamps_ns: np.ndarray  # (T,)
    true_disp_m: np.ndarray  # (T, 2) in-plane displacement of the tracked vertebra since frame 0, in U
    spacing_m: tuple[float, float]
    level_index: int  # 1-based index of the tracked level
    direction: str
    true_flows: np.ndarray | None = None  # (T-1, H, W, 2) float16 px, pair i -> i+1, when asked for


def tracking_sequence(
    anatomy: str,
    seed: int,
    direction: str = "left_lateral",
    duration_s: float = 2.0,
    rate_hz: float = 30.0,
    max_fraction: float = 1.0,
    level: str | None = None,
    data_seed: int = 0,
    with_true_flow: bool = False,
    swings: float = 0.5,
) -> TrackingSequence:
    """The paper's live tracking: the probe held on the top vertebra in the axial plane while the
    phantom bends from neutral to `max_fraction` (smooth ramp) over `duration_s`; with
    `with_true_flow`, also every pair's true dense motion (the same frames either way). `swings`
    > 0.5 goes on, back to neutral and out again (one swing: out and back, 2 x `duration_s`), as a
    patient does through a long hold."""
    from spinemotion.mock_hw.bmode import probe_pose

    rng = np.random.default_rng([data_seed, seed, 11])
    world = make_world(anatomy, seed, rng, vary_probe=True)
    ph, sim = world.phantom, world.sim
    level = level or ph.levels[0]
    k = ph.levels.index(level) + 1
    neutral = ph.neutral()
    T_P_U = probe_pose(
        ph, neutral[level][2, 3] + rng.uniform(-0.004, 0.004), y_P=float(rng.uniform(-0.003, 0.003))
    )
    n = round(2 * swings * duration_s * rate_hz) + 1
    times = np.arange(n) / rate_hz
    fractions = max_fraction * 0.5 * (1 - np.cos(np.pi * times / duration_s))
    images, labels, disp, flows = [], [], [], []
    surface_P = previous = None
    for f in fractions:
        poses = ph.pose_at(direction, float(f))
        frame = sim.render_frame(T_P_U, poses)
        if with_true_flow and previous is not None:
            flows.append(true_flow(world, T_P_U, previous[1], T_P_U, poses, previous[0]).astype(np.float16))
        previous = frame, poses
        if surface_P is None:  # the tracked vertebra's visible surface in frame 0, in its own frame
            rows, cols = np.nonzero(frame.label == k)
            pts_U = np.stack([cols * sim.dx, rows * sim.dy, np.zeros(len(rows))], axis=1)
            surface_L = transform_points(inv(poses[level]) @ T_P_U, pts_U)
            surface_P = transform_points(T_P_U, pts_U)
        now = transform_points(inv(T_P_U) @ poses[level], surface_L)
        then = transform_points(inv(T_P_U), surface_P)
        disp.append((now - then)[:, :2].mean(axis=0) if len(now) else np.zeros(2))
        images.append(frame.image)
        labels.append(frame.label)
    return TrackingSequence(
        np.array(images),
        np.array(labels),
        (times * 1e9).astype(np.int64),
        np.array(disp),
        sim.probe.spacing_m,
        k,
        direction,
        np.array(flows) if with_true_flow else None,
    )
