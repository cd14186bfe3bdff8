"""`spinemotion bench perception`: per-frame times of segmentation and flow, compounding rate.

Frames are synthetic 256x256 B-mode-like images (speckle, a curved bone echo with its shadow) made
here, so the bench needs no simulator; the networks' cost does not depend on image content. Each
figure is the median over repeated runs after a warm-up, in this one process, with the ONNX Runtime
thread count of the config (1 by default: the rig shares its cores between nodes).
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable

import cv2
import numpy as np

from spinemotion.config import PerceptionConfig
from spinemotion.geometry import make_T
from spinemotion.perception.compounding import compound, compound_volume
from spinemotion.perception.flow import get_flow
from spinemotion.perception.segmentation import get_segmenter

SPACING = (0.148e-3, 0.273e-3)
FRAME_BUDGET_MS = 1000.0 / 30.0


def bench_frames(n: int = 2, size: int = 256, seed: int = 0, shift_px: float = 1.5) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    pad = 16
    tex = (
        cv2.GaussianBlur(rng.rayleigh(1.0, (size + 2 * pad, size + 2 * pad)).astype(np.float32), (0, 0), 1.0)
        * 60
    )
    cols = np.arange(size + 2 * pad)
    surface = (110 + 12 * np.sin(cols / 40.0)).astype(int)
    for c in range(40, size - 40):  # a few hundred columns, bench set-up only
        tex[surface[c] + 4 :, c] *= 0.1
        tex[surface[c] : surface[c] + 3, c] = 230
    frames = []
    for i in range(n):
        M = np.float32([[1, 0, shift_px * i], [0, 1, 0]])
        moved = cv2.warpAffine(tex, M, tex.shape[::-1])
        frames.append(np.clip(moved[pad : pad + size, pad : pad + size], 0, 255).astype(np.uint8))
    return frames


def timings_ms(fn: Callable[[], object], repeats: int, warmup: int = 3) -> dict[str, float]:
    """Median and fastest wall time, and median CPU time of this process, per call (ms).

    On a shared machine the wall time includes waiting for a core; the CPU time (all of this
    process's threads) is what the call itself costs, and the fastest run is the nearest to an
    idle core. All three are reported so a busy machine cannot pass for a slow method.
    """
    for _ in range(warmup):
        fn()
    wall, cpu = [], []
    for _ in range(repeats):
        w, c = time.perf_counter(), time.process_time()
        fn()
        cpu.append(time.process_time() - c)
        wall.append(time.perf_counter() - w)
    return {
        "ms": float(np.median(wall) * 1e3),
        "min_ms": float(np.min(wall) * 1e3),
        "cpu_ms": float(np.median(cpu) * 1e3),
    }


def bench_perception(repeats: int = 30, threads: int = 1, sweep_frames: int = 200) -> dict:
    config = PerceptionConfig(threads=threads)
    a, b = bench_frames()
    unet, classical = get_segmenter(config, "unet"), get_segmenter(config, "classical")
    raft, dis = get_flow(config, "raft"), get_flow(config, "dis")
    result = {
        "frame": [a.shape[1], a.shape[0]],
        "threads": threads,
        "repeats": repeats,
        "cpu_count": os.cpu_count(),
        "load_average_1min": round(os.getloadavg()[0], 2),
    }
    for name, fn in (
        ("seg_unet", lambda: unet.segment(a, SPACING)),
        ("seg_classical", lambda: classical.segment(a, SPACING)),
        ("flow_raft", lambda: raft.flow(a, b)),
        ("flow_dis", lambda: dis.flow(a, b)),
    ):
        for key, value in timings_ms(fn, repeats).items():
            result[f"{name}_{key}"] = value
    for key in ("ms", "min_ms", "cpu_ms"):
        result[f"seg_unet_plus_raft_{key}"] = result[f"seg_unet_{key}"] + result[f"flow_raft_{key}"]
    result["goal_30hz_met"] = bool(result["seg_unet_plus_raft_ms"] <= FRAME_BUDGET_MS)
    result["goal_30hz_met_on_cpu_time"] = bool(result["seg_unet_plus_raft_cpu_ms"] <= FRAME_BUDGET_MS)
    result.update(bench_compounding(unet, a, sweep_frames))
    return {k: round(v, 3) if isinstance(v, float) else v for k, v in result.items()}


def bench_compounding(segmenter, frame: np.ndarray, frames: int) -> dict:
    """Compounding of a sweep of segmented frames: cloud (with outlier removal) and volume."""
    mask = segmenter.segment(frame, SPACING).mask.astype(np.uint8)
    masks = np.repeat(mask[None], frames, axis=0)
    poses = np.stack([make_T(t=[0.0, 0.0, 0.5e-3 * i]) for i in range(frames)])
    t = time.perf_counter()
    cloud = compound(None, masks, poses, SPACING)
    cloud_s = time.perf_counter() - t
    t = time.perf_counter()
    compound_volume(masks * 255, poses, SPACING, voxel_m=0.5e-3, mode="max", fill_holes=True)
    volume_s = time.perf_counter() - t
    return {
        "compound_frames_per_s": frames / cloud_s,
        "compound_points_per_s": len(cloud) / cloud_s,
        "compound_volume_frames_per_s": frames / volume_s,
        "compound_sweep_frames": frames,
    }
