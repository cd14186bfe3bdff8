"""A procedural lumbar spine: closed vertebra meshes from published morphometry, no external data.

Each vertebra is the zero level set of a smooth union of simple shapes (body, pedicles, laminae,
spinous, transverse and articular processes, minus the canal), meshed by marching cubes
(scikit-image). Dimensions per level are mean adult values from the morphometry literature
(Panjabi et al., Spine 1992, 17(3):299; Zhou et al., Eur Spine J 2000, 9:242), jittered per seed
so that a seed is a different, plausible patient. The stack has a lordosis like a standing spine.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from spinemotion.geometry import axis_angle, make_T
from spinemotion.mock_hw.phantom.anatomy import Anatomy, anatomy_from_meshes_P, normalise_level

MM = 1e-3


@dataclass(frozen=True)
class Morphometry:
    """One level's dimensions in millimetres (as the literature reports them)."""

    body_width_mm: float  # endplate width (lateral)
    body_depth_mm: float  # endplate depth (antero-posterior)
    body_height_mm: float  # mid-body height
    pedicle_width_mm: float
    pedicle_height_mm: float
    canal_width_mm: float
    canal_depth_mm: float
    transverse_span_mm: float  # tip to tip
    spinous_length_mm: float  # from the lamina junction to the tip
    spinous_height_mm: float
    disc_below_mm: float  # height of the disc under this level
    lordosis_below_deg: float  # angle between this level and the one below


# mean adult values, rounded; T11/T12 approximated for stacks that start above L1
MORPHOMETRY: dict[str, Morphometry] = {
    "T11": Morphometry(36, 28, 22, 8.0, 16.0, 18, 17, 52, 28, 20, 7, 1),
    "T12": Morphometry(39, 30, 24, 7.5, 15.5, 20, 17, 62, 29, 21, 8, 2),
    "L1": Morphometry(42, 32, 25, 7.5, 15.0, 22, 17, 72, 28, 22, 9, 4),
    "L2": Morphometry(44, 33, 26, 8.5, 15.0, 23, 16.5, 80, 29, 23, 10, 6),
    "L3": Morphometry(46, 34, 27, 10.0, 14.5, 24, 16, 88, 29, 23, 11, 8),
    "L4": Morphometry(48, 35, 27, 12.0, 14.0, 25, 16.5, 84, 27, 22, 11, 12),
    "L5": Morphometry(50, 35, 26, 15.0, 14.0, 27, 17, 86, 24, 19, 12, 15),
}


def procedural_anatomy(
    levels: tuple[str, ...] | list[str] = ("L1", "L2", "L3", "L4", "L5"),
    seed: int = 0,
    resolution_m: float = 0.8e-3,
) -> Anatomy:
    """A spine of the given contiguous levels (top to bottom), varied by `seed`; cached per arguments."""
    return _procedural_cached(
        tuple(normalise_level(level) for level in levels), int(seed), float(resolution_m)
    )


@functools.lru_cache(maxsize=8)
def _procedural_cached(levels: tuple[str, ...], seed: int, resolution_m: float) -> Anatomy:
    from spinemotion.errors import ConfigError

    unknown = [level for level in levels if level not in MORPHOMETRY]
    if unknown:
        raise ConfigError(
            f"procedural anatomy has morphometry for {', '.join(MORPHOMETRY)}; not for {unknown}"
        )
    import sys

    import trimesh

    from spinemotion.mock_hw.phantom.cache import cached_arrays, source_digest

    def build() -> dict[str, np.ndarray]:
        rng = np.random.default_rng(seed)
        size = float(np.clip(rng.normal(1.0, 0.04), 0.9, 1.1))  # one patient: all levels scale together
        dims = {level: _jitter(MORPHOMETRY[level], size, rng) for level in levels}
        poses = _stack(levels, dims, rng)
        arrays = {}
        for level in levels:
            mesh = _vertebra_mesh(dims[level], poses[level], resolution_m)
            arrays[f"{level}_vertices"], arrays[f"{level}_faces"] = mesh.vertices, mesh.faces
        return arrays

    key = {"levels": list(levels), "seed": seed, "resolution_m": resolution_m,
           "code": source_digest(sys.modules[__name__])}
    arrays = cached_arrays("procedural", key, build)
    meshes = {level: trimesh.Trimesh(arrays[f"{level}_vertices"], arrays[f"{level}_faces"], process=False)
              for level in levels}
    return anatomy_from_meshes_P(meshes, source=f"procedural(seed={seed})")


def _jitter(m: Morphometry, size: float, rng: np.random.Generator) -> Morphometry:
    values = [v * size * float(np.clip(rng.normal(1.0, 0.03), 0.92, 1.08)) for v in vars(m).values()]
    values[-1] = m.lordosis_below_deg + float(rng.normal(0.0, 1.5))  # angles are not scaled
    return Morphometry(*values)


def _stack(
    levels: tuple[str, ...], dims: dict[str, Morphometry], rng: np.random.Generator
) -> dict[str, np.ndarray]:
    """Body-centre poses in P, built from the bottom up: each level sits on its disc and tilts back."""
    poses: dict[str, np.ndarray] = {}
    bottom = levels[-1]
    tilt = np.deg2rad(12.0 + rng.normal(0.0, 2.0))  # the lowest level leans forward (sacral slope)
    T = make_T(axis_angle([0, 1, 0], tilt), [0.0, 0.0, 0.04])
    poses[bottom] = T
    for lower, upper in zip(levels[::-1][:-1], levels[::-1][1:], strict=True):
        dl, du = dims[lower], dims[upper]
        rise = (dl.body_height_mm / 2 + du.disc_below_mm + du.body_height_mm / 2) * MM
        hinge = make_T(t=[0.0, 0.0, rise])
        back = make_T(axis_angle([0, 1, 0], -np.deg2rad(du.lordosis_below_deg)))
        T = (
            T
            @ make_T(t=[0, 0, (dl.body_height_mm / 2 + du.disc_below_mm / 2) * MM])
            @ back
            @ make_T(t=[0, 0, (du.disc_below_mm / 2 + du.body_height_mm / 2) * MM])
        )
        del hinge
        poses[upper] = T
    return poses


# --- signed-distance shapes (approximate SDFs; marching cubes needs only their zero set) ------------


def _smin(a: np.ndarray, b: np.ndarray, k: float) -> np.ndarray:
    h = np.clip(0.5 + 0.5 * (b - a) / k, 0.0, 1.0)
    return b + (a - b) * h - k * h * (1.0 - h)


def _smax(a: np.ndarray, b: np.ndarray, k: float) -> np.ndarray:
    return -_smin(-a, -b, k)


def _round_box(x, y, z, centre, half, r):
    qx = np.abs(x - centre[0]) - half[0] + r
    qy = np.abs(y - centre[1]) - half[1] + r
    qz = np.abs(z - centre[2]) - half[2] + r
    outside = np.sqrt(np.maximum(qx, 0) ** 2 + np.maximum(qy, 0) ** 2 + np.maximum(qz, 0) ** 2)
    return outside + np.minimum(np.maximum(np.maximum(qx, qy), qz), 0.0) - r


def _cone(x, y, z, a, b, r0, r1, scale=(1.0, 1.0, 1.0)):
    """Round cone from a (radius r0) to b (radius r1), in space scaled by `scale` (flattened shapes)."""
    s = np.asarray(scale, dtype=float)
    a, b = np.asarray(a) * s, np.asarray(b) * s
    px, py, pz = x * s[0] - a[0], y * s[1] - a[1], z * s[2] - a[2]
    ab = b - a
    t = np.clip((px * ab[0] + py * ab[1] + pz * ab[2]) / float(ab @ ab), 0.0, 1.0)
    d = np.sqrt((px - t * ab[0]) ** 2 + (py - t * ab[1]) ** 2 + (pz - t * ab[2]) ** 2)
    return (d - (r0 + (r1 - r0) * t)) / float(s.max())


def _vertebra_sdf(x: np.ndarray, y: np.ndarray, z: np.ndarray, m: Morphometry) -> np.ndarray:
    """SDF of one vertebra in its body frame (origin at the body centre, x anterior, z superior)."""
    ax, ay, hz = m.body_depth_mm / 2 * MM, m.body_width_mm / 2 * MM, m.body_height_mm / 2 * MM
    k = 2.0 * MM
    # body: an elliptic cylinder with a concave waist and rounded rims, flattened at the back
    waist = 1.0 - 0.07 * (1.0 - np.clip(z / hz, -1, 1) ** 2)
    radial = (np.sqrt((x / ax) ** 2 + (y / ay) ** 2) / waist - 1.0) * min(ax, ay)
    rim = 2.5 * MM
    qr, qz = radial + rim, np.abs(z) - hz + rim
    body = np.sqrt(np.maximum(qr, 0) ** 2 + np.maximum(qz, 0) ** 2) + np.minimum(np.maximum(qr, qz), 0) - rim
    x_wall = -0.9 * ax
    body = _smax(body, x_wall - x, 1.5 * MM)

    scw, scd = m.canal_width_mm * MM, m.canal_depth_mm * MM
    pw, ph = m.pedicle_width_mm * MM, m.pedicle_height_mm * MM
    y_ped = scw / 2 + pw / 2
    z_ped = 0.2 * hz * 2 * 0.5
    x_junction = x_wall - 0.6 * scd
    x_mid = x_wall - scd - 3.0 * MM
    lam_top, lam_bottom = z_ped + 3.0 * MM, -hz + 1.0 * MM
    shape = body
    for side in (1.0, -1.0):
        pedicle = _round_box(
            x,
            y,
            z,
            ((x_wall + 3 * MM + x_junction) / 2, side * y_ped, z_ped),
            ((x_wall + 3 * MM - x_junction) / 2 + 2 * MM, pw / 2, ph / 2),
            min(pw, ph) * 0.45,
        )
        # lamina: a plate from the pedicle's end to the midline, leaning back towards its lower edge
        xs = x + 0.25 * (z - z_ped)
        lamina = _cone(
            xs,
            y,
            np.zeros_like(z),
            (x_junction, side * (y_ped - 1 * MM), 0.0),
            (x_mid, 0.0, 0.0),
            3.0 * MM,
            3.0 * MM,
        )
        lamina = _smax(lamina, np.maximum(z - lam_top, lam_bottom - z), 1.5 * MM)
        transverse = _cone(
            x,
            y,
            z,
            (x_junction + 2 * MM, side * y_ped, z_ped + 1 * MM),
            (x_junction - 4 * MM, side * m.transverse_span_mm / 2 * MM, z_ped + 4 * MM),
            4.5 * MM,
            3.2 * MM,
            scale=(1.6, 1.0, 1.0),
        )
        superior = _cone(
            x,
            y,
            z,
            (x_junction, side * (y_ped + 0.5 * MM), z_ped + 3 * MM),
            (x_junction - 3 * MM, side * (y_ped + 2.0 * MM), hz + 8 * MM),
            4.5 * MM,
            3.4 * MM,
        )
        inferior = _cone(
            x,
            y,
            z,
            (x_mid + 5 * MM, side * (scw / 2 - 0.5 * MM), lam_bottom + 4 * MM),
            (x_mid + 3 * MM, side * (scw / 2 - 1.5 * MM), -hz - 6 * MM),
            4.0 * MM,
            3.0 * MM,
        )
        for part in (pedicle, lamina, transverse, superior, inferior):
            shape = _smin(shape, part, k)
    # spinous process: a plate in the sagittal plane, pointing back and a little down, club-shaped tip
    tilt = np.deg2rad(12.0)
    sx, sz = x - x_mid, z - (z_ped - 4 * MM)
    u = sx * np.cos(tilt) - sz * np.sin(tilt)  # along the process (negative = posterior)
    w = sx * np.sin(tilt) + sz * np.cos(tilt)
    length, height = m.spinous_length_mm * MM, m.spinous_height_mm * MM
    spinous = _round_box(u, y, w, (-length / 2, 0.0, 0.0), (length / 2, 3.0 * MM, height / 2), 2.5 * MM)
    tip = _cone(
        u,
        y,
        w,
        (-length + 3 * MM, 0.0, -height / 2 + 3 * MM),
        (-length + 3 * MM, 0.0, height / 2 - 3 * MM),
        4.5 * MM,
        4.5 * MM,
    )
    shape = _smin(shape, _smin(spinous, tip, k), k)
    # vertebral canal
    canal = np.sqrt(((x - (x_wall - scd / 2)) / (scd / 2)) ** 2 + (y / (scw / 2)) ** 2) - 1.0
    return _smax(shape, -canal * min(scd, scw) / 2, 1.5 * MM)


def _vertebra_mesh(m: Morphometry, T_P_V: np.ndarray, resolution_m: float):
    """Marching cubes of the vertebra SDF on a grid in its body frame, returned in P (metres)."""
    import trimesh
    from skimage.measure import marching_cubes

    half = (
        np.array(
            [
                m.body_depth_mm / 2 + m.canal_depth_mm + m.spinous_length_mm + 12,
                m.transverse_span_mm / 2 + 8,
                m.body_height_mm / 2 + 16,
            ]
        )
        * MM
    )
    lo = np.array([-half[0], -half[1], -half[2]])
    hi = np.array([m.body_depth_mm / 2 * MM + 6 * MM, half[1], half[2]])
    axes = [np.arange(lo[i], hi[i] + resolution_m, resolution_m) for i in range(3)]
    x, y, z = np.meshgrid(*axes, indexing="ij", sparse=True)
    sdf = _vertebra_sdf(x, y, z, m)
    sdf[0], sdf[-1], sdf[:, 0], sdf[:, -1], sdf[:, :, 0], sdf[:, :, -1] = (resolution_m,) * 6  # closed
    verts, faces, _, _ = marching_cubes(sdf.astype(np.float32), level=0.0, spacing=(resolution_m,) * 3)
    mesh = trimesh.Trimesh(verts + lo, faces[:, ::-1], process=True)
    parts = mesh.split(only_watertight=True)
    if len(parts):
        mesh = max(parts, key=lambda part: part.volume)
    if mesh.volume < 0:
        mesh.invert()
    mesh.apply_transform(T_P_V)
    return mesh


def level_span(span: str) -> tuple[str, ...]:
    """`L2-L5` -> ("L2", "L3", "L4", "L5"), in the order of MORPHOMETRY (top to bottom)."""
    from spinemotion.errors import ConfigError

    names = list(MORPHOMETRY)
    first, _, last = span.partition("-")
    try:
        i, j = names.index(normalise_level(first)), names.index(normalise_level(last or first))
    except ValueError as err:
        raise ConfigError(
            f"procedural level span {span!r}: use levels among {names[0]}..{names[-1]}, like L2-L5"
        ) from err
    return tuple(names[i : j + 1])
