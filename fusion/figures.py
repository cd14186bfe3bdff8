"""PNG figures like the paper's Fig. 3: the compounded cloud over the registered mesh, per direction."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def draw_registration(
    model,
    poses: dict[str, np.ndarray],
    cloud_points: np.ndarray,
    title: str,
    path: Path,
    max_faces: int = 2500,
) -> Path:
    """Grey registered meshes and the green ultrasound cloud, seen from behind and from the side."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    fig = plt.figure(figsize=(11, 6), dpi=110)
    rng = np.random.default_rng(0)
    cloud_mm = cloud_points * 1e3
    if len(cloud_mm) > 6000:
        cloud_mm = cloud_mm[rng.choice(len(cloud_mm), 6000, replace=False)]
    sup, ant = model.axes.superior, model.axes.anterior
    views = (("posterior view", -ant), ("lateral view", model.axes.left))
    for k, (name, eye) in enumerate(views, start=1):
        ax = fig.add_subplot(1, 2, k, projection="3d")
        for level in model.levels:
            mesh = model.mesh_C(level, poses[level])
            if len(mesh.faces) > max_faces:
                mesh = mesh.simplify_quadric_decimation(face_count=max_faces)
            tris = np.asarray(mesh.triangles) * 1e3
            shade = 0.35 + 0.55 * np.clip(np.asarray(mesh.face_normals) @ eye, 0.0, 1.0)
            ax.add_collection3d(
                Poly3DCollection(
                    tris, facecolors=np.repeat(shade[:, None], 3, axis=1), edgecolor="none", alpha=0.55
                )
            )
        ax.scatter(*cloud_mm.T, s=0.6, c="#1fa02f", depthshade=False)
        centre = cloud_mm.mean(axis=0)
        span = 0.55 * float(np.ptp(cloud_mm, axis=0).max())
        for setter, c in zip((ax.set_xlim, ax.set_ylim, ax.set_zlim), centre, strict=True):
            setter(c - span, c + span)
        elev = float(np.degrees(np.arcsin(np.clip(eye @ sup, -1, 1))))
        azim = float(np.degrees(np.arctan2(eye[1], eye[0])))
        ax.view_init(elev=elev + 10.0, azim=azim)
        ax.set_title(name)
        ax.set_xlabel("x (mm)")
        ax.set_ylabel("y (mm)")
        ax.set_zlabel("z (mm)")
    fig.suptitle(title)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, bbox_inches="tight")
    plt.close(fig)
    return path


def registration_figures(settings, out_dir: str | Path, params=None) -> list[Path]:
    """One figure per direction of the settings, for their first seed."""
    from .evaluation import registration_trial

    out_dir = Path(out_dir)
    paths = []
    seed = settings.seeds[0]
    for direction in settings.directions:
        trial, result, world = registration_trial(settings, seed, direction, params)
        summary = trial.summary()["overall"]
        name = Path(settings.anatomy).name if settings.anatomy != "procedural" else "procedural"
        title = (
            f"{direction}: compounded ultrasound (green) over the registered model, {name}, seed {seed},"
            " "
            f"noise {settings.noise}\nerror to ground truth: median {summary['median_mm']:.2f} mm, "
            f"mean {summary['mean_mm']:.2f} mm"
        )
        paths.append(
            draw_registration(
                world["model"],
                result.poses,
                result.cloud.points,
                title,
                out_dir / f"registration_{name}_{direction}.png",
            )
        )
    return paths
