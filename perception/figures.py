"""PNG figures for docs/perception: segmentation examples, a compounded sweep, a tracked bend."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from spinemotion.config import PerceptionConfig
from spinemotion.perception import simdata
from spinemotion.perception.evaluation import TEST_DATA_SEED


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _overlay(image: np.ndarray, mask: np.ndarray, colour=(1.0, 0.2, 0.2)) -> np.ndarray:
    rgb = np.repeat(image[..., None] / 255.0, 3, axis=2)
    rgb[mask] = colour
    return rgb


def segmentation_figure(path: Path, frames: int = 3) -> Path:
    from spinemotion.perception.segmentation import get_segmenter

    plt = _pyplot()
    config = PerceptionConfig()
    unet, classical = get_segmenter(config, "unet"), get_segmenter(config, "classical")
    anatomy, seed = simdata.held_out_anatomies()[0]
    fig, axes = plt.subplots(frames, 4, figsize=(12, 3 * frames))
    samples = simdata.segmentation_frames(anatomy, seed, frames, TEST_DATA_SEED + 7)
    for row, (image, label, spacing) in zip(axes, samples, strict=False):
        panels = [
            ("B-mode (held-out anatomy)", image[..., None].repeat(3, 2) / 255.0),
            ("truth", _overlay(image, label > 0, (0.2, 1.0, 0.2))),
            ("U-Net", _overlay(image, unet.segment(image, spacing).mask)),
            ("classical", _overlay(image, classical.segment(image, spacing).mask, (0.3, 0.6, 1.0))),
        ]
        for ax, (title, rgb) in zip(row, panels, strict=True):
            ax.imshow(rgb, aspect=spacing[1] / spacing[0])
            ax.set_title(title, fontsize=9)
            ax.axis("off")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def compounding_figure(path: Path, frames: int = 120) -> Path:
    from spinemotion.geometry import inv, transform_points
    from spinemotion.perception.compounding import compound
    from spinemotion.perception.evaluation import believed_poses, simulate_sweep
    from spinemotion.perception.segmentation import get_segmenter

    plt = _pyplot()
    anatomy, seed = simdata.held_out_anatomies()[0]
    truth, phantom, poses = simulate_sweep(anatomy, seed, frames=frames)
    seg = get_segmenter(PerceptionConfig())
    masks = np.array([seg.segment(im, truth.spacing_m).mask for im in truth.images]).astype(np.uint8)
    poses_C, _ = believed_poses(truth, "realistic", np.random.default_rng(1))
    cloud = compound(None, masks, poses_C, truth.spacing_m)
    pts_P = transform_points(inv(truth.T_C_P), cloud.points_m)
    dist_mm = np.abs(phantom.signed_distance(pts_P, poses)) * 1e3
    surface = np.vstack(list(phantom.bone_surface_points(poses).values()))
    fig, ax = plt.subplots(1, 1, figsize=(7, 8))
    ax.scatter(surface[:, 1] * 1e3, surface[:, 2] * 1e3, s=0.2, c="0.75", label="true bent bone (P)")
    sc = ax.scatter(
        pts_P[:, 1] * 1e3,
        pts_P[:, 2] * 1e3,
        s=0.5,
        c=np.minimum(dist_mm, 3),
        cmap="viridis",
        label="compounded US points",
    )
    fig.colorbar(sc, ax=ax, label="distance to true surface (mm, clipped at 3)")
    ax.set_xlabel("lateral y (mm)")
    ax.set_ylabel("superior z (mm)")
    ax.set_aspect("equal")
    ax.set_title(
        f"sweep over the left-lateral bent spine, realistic errors\nmean {dist_mm.mean():.2f} mm, "
        f"p95 {np.percentile(dist_mm, 95):.2f} mm, {len(cloud)} points",
        fontsize=9,
    )
    ax.legend(loc="lower right", fontsize=8, markerscale=10)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def tracking_figure(path: Path) -> Path:
    from spinemotion.perception.flow import DisplacementTracker, get_flow
    from spinemotion.perception.segmentation import get_segmenter

    plt = _pyplot()
    config = PerceptionConfig()
    anatomy, seed = simdata.held_out_anatomies()[0]
    seq = simdata.tracking_sequence(anatomy, seed, "left_lateral", data_seed=TEST_DATA_SEED)
    seg = get_segmenter(config)
    masks = [seg.segment(im, seq.spacing_m).mask for im in seq.images]
    t = seq.stamps_ns * 1e-9
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    for axis, ax in enumerate(axes):
        ax.plot(t, seq.true_disp_m[:, axis] * 1e3, "k-", lw=2, label="truth")
    for method, style in (("raft", "r--"), ("dis", "b:")):
        tracker = DisplacementTracker(get_flow(config, method), seq.spacing_m)
        est = [np.zeros(2)]
        for i, (image, mask) in enumerate(zip(seq.images, masks, strict=True)):
            step = tracker.update(image, mask, int(seq.stamps_ns[i]))
            if step is not None:
                est.append(step.total_m)
        est = np.array(est) * 1e3
        for axis, ax in enumerate(axes):
            ax.plot(t, est[:, axis], style, label=method.upper())
    for ax, name in zip(axes, ("lateral x_U", "depth y_U"), strict=True):
        ax.set_xlabel("time (s)")
        ax.set_ylabel(f"L1 displacement, {name} (mm)")
        ax.legend(fontsize=8)
    fig.suptitle(
        "L1 tracked in the axial plane during a 2 s left-lateral bend (held-out anatomy)", fontsize=10
    )
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path
