"""PNG previews of the simulators for people: phantom renders, CBCT slices, a B-mode sweep.

Renders are orthographic and depth-shaded from a label voxelisation of the posed vertebrae (the
CBCT simulator's resampling), so they show exactly the geometry every simulator uses.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from spinemotion.geometry import make_T
from spinemotion.mock_hw.phantom.phantom import Phantom

_COLOURS = np.array(
    [
        [0.90, 0.45, 0.35],
        [0.95, 0.75, 0.35],
        [0.55, 0.80, 0.45],
        [0.40, 0.70, 0.90],
        [0.70, 0.55, 0.90],
        [0.90, 0.55, 0.75],
        [0.60, 0.60, 0.60],
    ]
)


def _labels_P(
    phantom: Phantom, poses: dict[str, np.ndarray], lo: np.ndarray, hi: np.ndarray, spacing_m: float
) -> np.ndarray:
    from spinemotion.mock_hw.cbct import _bone_sdf

    shape = tuple(int(n) for n in np.floor((hi - lo) / spacing_m) + 1)
    _, labels = _bone_sdf(phantom, poses, make_T(), lo, spacing_m, shape)
    return labels


def _shaded(labels: np.ndarray, axis: int, from_high: bool) -> np.ndarray:
    """RGB of the first labelled voxel seen along `axis`, shaded by the depth map's slope."""
    occupied = labels > 0
    if from_high:
        occupied, labels = np.flip(occupied, axis), np.flip(labels, axis)
    hit = occupied.any(axis=axis)
    depth = np.argmax(occupied, axis=axis).astype(float)
    level = np.take_along_axis(labels, np.expand_dims(np.argmax(occupied, axis=axis), axis), axis).squeeze(
        axis
    )
    d = np.where(hit, depth, np.nan)
    filled = np.where(hit, depth, np.nanmax(d) if hit.any() else 0.0)
    g0, g1 = np.gradient(filled)
    shade = 1.0 / np.sqrt(1.0 + (0.8 * g0) ** 2 + (0.8 * g1) ** 2)
    shade = 0.35 + 0.65 * shade * (1.0 - 0.4 * (filled - np.nanmin(filled)) / max(np.ptp(filled), 1.0))
    rgb = _COLOURS[(np.maximum(level, 1) - 1) % len(_COLOURS)] * shade[..., None]
    rgb[~hit] = 1.0
    return rgb


def phantom_views(phantom: Phantom, out_png: str | Path, spacing_m: float = 0.8e-3) -> Path:
    """Sagittal and coronal renders at neutral and each extreme pose, with the neutral outline."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    states = [("neutral", 0.0), ("left_lateral", 1.0), ("right_lateral", 1.0), ("flexion", 1.0)]
    margin = 0.035
    lo = phantom.bone_min_P - margin
    hi = phantom.bone_max_P + margin
    lo[0] = min(lo[0], phantom.surface_x_P - 0.005)
    neutral = _labels_P(phantom, phantom.neutral(), lo, hi, spacing_m) > 0
    fig, axes = plt.subplots(2, 4, figsize=(16, 10.5), constrained_layout=True)
    ext_sag = [lo[0] * 1e3, hi[0] * 1e3, lo[2] * 1e3, hi[2] * 1e3]
    ext_cor = [lo[1] * 1e3, hi[1] * 1e3, lo[2] * 1e3, hi[2] * 1e3]
    for col, (direction, fraction) in enumerate(states):
        labels = _labels_P(phantom, phantom.pose_at(direction, fraction), lo, hi, spacing_m)
        sag = _shaded(labels, axis=1, from_high=True)  # seen from the patient's left (+y)
        cor = _shaded(labels, axis=0, from_high=False)  # seen from the back (-x)
        for row, (img, ext, outline_axis) in enumerate(((sag, ext_sag, 1), (cor, ext_cor, 0))):
            ax = axes[row, col]
            ax.imshow(np.transpose(img, (1, 0, 2)), origin="lower", extent=ext, interpolation="bilinear")
            ax.contour(
                neutral.any(axis=outline_axis).T,
                levels=[0.5],
                colors="k",
                linewidths=0.6,
                linestyles="dashed",
                extent=ext,
                origin="lower",
            )
            if row == 0:
                ax.axvline(phantom.surface_x_P * 1e3, color="tab:cyan", lw=1.5, label="gelatin surface")
                ax.set_xlabel("x_P (mm, anterior ->)")
            else:
                ax.set_xlabel("y_P (mm, patient's left ->)")
            ax.set_ylabel("z_P (mm, superior)")
            view = "sagittal (from left)" if row == 0 else "coronal (from behind)"
            ax.set_title(f"{direction} {view}", fontsize=10)
        if col == 0:
            axes[0, 0].legend(loc="lower right", fontsize=8)
    names = ", ".join(f"{lv}" for lv in phantom.levels)
    fig.suptitle(f"{phantom.anatomy.source}: {names} (dashed: neutral; {phantom.levels[-1]} fixed)")
    out_png = Path(out_png)
    fig.savefig(out_png, dpi=80)
    plt.close(fig)
    return out_png


def cbct_slices(volume, out_png: str | Path) -> Path:
    """Axial, coronal and sagittal mid-slices of a simulated CBCT, in C millimetres."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    hu = volume.hu
    o, h = volume.origin_m * 1e3, volume.spacing_m * 1e3
    n = np.array(hu.shape)
    ext = [[o[i], o[i] + (n[i] - 1) * h] for i in range(3)]
    mid = n // 2
    fig, axes = plt.subplots(1, 3, figsize=(15, 6), constrained_layout=True)
    views = [
        (hu[:, :, mid[2]], (0, 1), "axial (z mid)"),
        (hu[:, mid[1], :], (0, 2), "coronal (y mid)"),
        (hu[mid[0], :, :], (1, 2), "sagittal (x mid)"),
    ]
    for ax, (plane, (a, b), title) in zip(axes, views, strict=True):
        im = ax.imshow(plane.T, origin="lower", cmap="gray", vmin=-300, vmax=1400, extent=[*ext[a], *ext[b]])
        ax.set_xlabel(f"{'xyz'[a]}_C (mm)")
        ax.set_ylabel(f"{'xyz'[b]}_C (mm)")
        ax.set_title(title)
    fig.colorbar(im, ax=axes, shrink=0.7, label="HU")
    fig.suptitle(f"simulated CBCT, {h:.2f} mm voxels, shape {tuple(int(v) for v in n)}, RAS frame C")
    out_png = Path(out_png)
    fig.savefig(out_png, dpi=80)
    plt.close(fig)
    return out_png


def bmode_sweep(simulator, poses: dict[str, np.ndarray], out_png: str | Path, frames: int = 6) -> Path:
    """Transverse frames along the spine (top to bottom) and one longitudinal, with their labels."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from spinemotion.mock_hw.bmode import probe_pose

    ph = simulator.phantom
    z_top = ph.body_centres_P[ph.levels[0]][2]
    z_bottom = ph.body_centres_P[ph.levels[-1]][2]
    shots = [(float(z), "transverse", 0.0) for z in np.linspace(z_top, z_bottom, frames)]
    shots.append((float(ph.body_centres_P[ph.levels[len(ph.levels) // 2]][2]), "longitudinal", 0.012))
    p = simulator.probe
    ext = [0, p.width_m * 1e3, p.depth_m * 1e3, 0]
    fig, axes = plt.subplots(2, len(shots), figsize=(2.6 * len(shots), 6.4), constrained_layout=True)
    for col, (z, orientation, y) in enumerate(shots):
        image, label = simulator.render(probe_pose(ph, z, y_P=y, orientation=orientation), poses)
        axes[0, col].imshow(image, cmap="gray", vmin=0, vmax=255, extent=ext, aspect="equal")
        overlay = np.dstack([image / 255.0] * 3)
        colours = _COLOURS[(np.maximum(label, 1) - 1) % len(_COLOURS)]
        overlay[label > 0] = colours[label > 0]
        axes[1, col].imshow(overlay, extent=ext, aspect="equal")
        where = f"z={z * 1e3:.0f} mm" if orientation == "transverse" else f"sagittal, y={y * 1e3:.0f} mm"
        axes[0, col].set_title(f"{orientation[:5]}. {where}", fontsize=9)
        axes[1, col].set_xlabel("x_U (mm)")
    axes[0, 0].set_ylabel("depth (mm)")
    axes[1, 0].set_ylabel("label (vertebra colour)")
    fig.suptitle(
        f"simulated B-mode sweep, {p.columns}x{p.rows} px, {p.width_m * 1e3:.0f} x {p.depth_m * 1e3:.0f} mm"
    )
    out_png = Path(out_png)
    fig.savefig(out_png, dpi=80)
    plt.close(fig)
    return out_png
