"""The scorer's side of the evaluation: simulated sweeps and live L1 motion from the mock_hw phantom.

This module and `fusion.evaluation` are the only fusion modules that touch mock_hw (imported inside
functions), and what they take from the ground truth goes only into the simulated measurements (the
data a real rig would record) and into the score, never into the estimator.

Direct sampled-surface path: the probe sweeps the gelatin surface above the spine in the axial plane
(38 mm wide, 70 mm deep); the first bone surface along each scan line is what it sees (a z-buffer over
dense surface samples of the posed meshes), surfaces hit obliquely echo too weakly to be kept, every
point is labelled with its vertebra, and the points are mapped into C through a *perturbed* chain
(mock_hw.noise: probe calibration, hand-eye, robot/tracker jitter, latency) plus segmentation
artefacts (spurious echoes, outliers).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import trimesh

from spinemotion.geometry import inv, make_T, transform_points

from .cloud import LabelledCloud

# The probe's image frame U in the flange frame F: the image origin (top-left pixel) sits on the probe
# face 160 mm out along the tool axis z_F, image x along x_F, depth y_U along z_F.
T_F_U_NOMINAL = make_T(np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]]), [-0.019, 0.0, 0.16])


@dataclass(frozen=True)
class ProbeGeometry:
    width: float = 38e-3  # m, aperture of a 12L3-like linear probe
    depth: float = 70e-3  # m, imaging depth
    line_spacing: float = 0.3e-3  # m between scan lines
    frame_spacing: float = 0.5e-3  # m between frames along the sweep (10 mm/s at 20 Hz)
    sweep_speed: float = 10e-3  # m/s
    min_incidence_cos: float = 0.25  # steeper surfaces echo too weakly to be segmented
    axial_noise: float = 0.15e-3  # segmentation jitter along the beam (not for noise level none)
    dropout: float = 0.1  # fraction of bone pixels the segmentation misses


@dataclass
class Rig:
    """The true geometry of one trial and the chain the system believes in."""

    T_C_P: np.ndarray  # CBCT volume in the phantom frame (the scorer's C)
    T_R_P: np.ndarray  # phantom on the robot's table
    T_C_R_believed: np.ndarray  # T_C_O @ T_O_R(believed)
    T_F_U_believed: np.ndarray

    def T_C_U_believed(self, T_R_F: np.ndarray) -> np.ndarray:
        return self.T_C_R_believed @ T_R_F @ self.T_F_U_believed


def make_rig(phantom, perturbation) -> Rig:
    """True placement from the phantom and mock CBCT, believed chain = truth @ the drawn errors."""
    from spinemotion.mock_hw.cbct import R_P_C

    T_P_C = make_T(R_P_C, 0.5 * (phantom.bone_min_P + phantom.bone_max_P))
    T_C_P = inv(T_P_C)
    T_C_R = T_C_P @ inv(phantom.T_R_P)
    # T_C_R = T_C_O @ T_O_R and T_O_R(believed) = T_O_R @ E, so T_C_R(believed) = T_C_R @ E
    return Rig(
        T_C_P=T_C_P,
        T_R_P=phantom.T_R_P,
        T_C_R_believed=T_C_R @ perturbation.T_O_R_error,
        T_F_U_believed=T_F_U_NOMINAL @ perturbation.T_F_U_error,
    )


def posed_samples(
    phantom, poses_P: dict[str, np.ndarray], spacing: float, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Dense random surface samples of every posed vertebra in P: points, normals, 1-based level."""
    points, normals, labels = [], [], []
    for k, level in enumerate(phantom.levels, start=1):
        mesh = phantom.anatomy.meshes[level]
        count = int(mesh.area / spacing**2)
        pts, faces = trimesh.sample.sample_surface(mesh, count, seed=int(rng.integers(1 << 31)))
        T = poses_P[level]
        points.append(transform_points(T, pts))
        normals.append(mesh.face_normals[faces] @ T[:3, :3].T)
        labels.append(np.full(len(pts), k))
    return np.vstack(points), np.vstack(normals), np.concatenate(labels)


def sweep_path(
    phantom, poses_P: dict[str, np.ndarray], margin: float = 15e-3
) -> tuple[np.ndarray, np.ndarray, float]:
    """(start on the gelatin surface, unit direction, length): above the bottom vertebra to the top one.

    The operator sets the sweep's end points on the back, where the bent spine is (as in the paper);
    the simulator places them above the vertebrae's true centres, the estimator never sees them.
    """
    bottom = poses_P[phantom.levels[-1]][:3, 3]
    top = poses_P[phantom.levels[0]][:3, 3]
    a = np.array([phantom.surface_x_P, bottom[1], bottom[2]])
    b = np.array([phantom.surface_x_P, top[1], top[2]])
    direction = (b - a) / np.linalg.norm(b - a)
    return a - margin * direction, direction, float(np.linalg.norm(b - a) + 2 * margin)


def frame_pose_P(origin_centre: np.ndarray, sweep_dir: np.ndarray, width: float) -> np.ndarray:
    """T_P_U of an axial frame centred at `origin_centre`: depth along +x_P, z_U against the sweep."""
    y_U = np.array([1.0, 0.0, 0.0])
    z_U = -sweep_dir
    x_U = np.cross(y_U, z_U)
    return make_T(np.stack([x_U, y_U, z_U], axis=1), origin_centre - 0.5 * width * x_U)


def first_hits(
    points: np.ndarray,
    normals: np.ndarray,
    labels: np.ndarray,
    start: np.ndarray,
    sweep_dir: np.ndarray,
    length: float,
    probe: ProbeGeometry,
) -> dict[str, np.ndarray]:
    """What each frame of the sweep sees: the first facing bone surface along each scan line."""
    view = np.array([1.0, 0.0, 0.0])
    lateral = np.cross(view, -sweep_dir)
    rel = points - start
    along, lat, depth = rel @ sweep_dir, rel @ lateral, rel @ view
    keep = (
        ((normals @ view) < -probe.min_incidence_cos)
        & (np.abs(lat) < 0.5 * probe.width)
        & (along >= 0)
        & (along <= length)
        & (depth > 0)
        & (depth < probe.depth)
    )
    idx = np.flatnonzero(keep)
    frame = np.rint(along[idx] / probe.frame_spacing).astype(np.int64)
    line = np.floor((lat[idx] + 0.5 * probe.width) / probe.line_spacing).astype(np.int64)
    # z-buffer per (frame, line), then a coarse one (1 mm) so gaps in the samples never show deeper bone
    fine = _first_in_cell(frame * 100_000 + line, depth[idx])
    coarse_cell = (frame // 2) * 100_000 + line // 3
    coarse_min = _cell_min(coarse_cell, depth[idx])
    chosen = fine & (depth[idx] <= coarse_min + 1.5e-3)
    sel = idx[chosen]
    return {
        "points": points[sel],
        "labels": labels[sel],
        "frame": frame[chosen],
        "lateral": lat[sel],
        "depth": depth[sel],
    }


def _first_in_cell(cells: np.ndarray, depth: np.ndarray) -> np.ndarray:
    order = np.lexsort((depth, cells))
    first = np.zeros(len(cells), dtype=bool)
    head = np.ones(len(order), dtype=bool)
    head[1:] = cells[order][1:] != cells[order][:-1]
    first[order[head]] = True
    return first


def _cell_min(cells: np.ndarray, depth: np.ndarray) -> np.ndarray:
    unique, inverse = np.unique(cells, return_inverse=True)
    best = np.full(len(unique), np.inf)
    np.minimum.at(best, inverse.reshape(-1), depth)
    return best[inverse.reshape(-1)]


def simulate_sweep(
    phantom,
    poses_P: dict[str, np.ndarray],
    rig: Rig,
    perturbation,
    rng: np.random.Generator,
    probe: ProbeGeometry | None = None,
    noisy: bool = True,
) -> LabelledCloud:
    """The compounded, labelled bone cloud of one sweep, in C as the (imperfect) chain maps it."""
    from spinemotion.mock_hw.noise import inject_outlier_points, jitter_pose

    probe = probe or ProbeGeometry()
    points, normals, labels = posed_samples(phantom, poses_P, 0.3e-3, rng)
    start, sweep_dir, length = sweep_path(phantom, poses_P)
    hits = first_hits(points, normals, labels, start, sweep_dir, length, probe)
    keep = rng.random(len(hits["points"])) >= probe.dropout
    frames = hits["frame"][keep]
    x_U = np.column_stack(
        [hits["lateral"][keep] + 0.5 * probe.width, hits["depth"][keep], np.zeros(keep.sum())]
    )
    if noisy:
        x_U[:, 1] += rng.normal(0.0, probe.axial_noise, len(x_U))
    hit_labels = hits["labels"][keep]
    x_U, frames, hit_labels = _add_spurious_echoes(x_U, frames, hit_labels, perturbation, probe, rng)

    sigma = float(np.hypot(perturbation.robot_sigma_m, perturbation.tracker_sigma_m))
    lag = perturbation.latency_s * probe.sweep_speed  # pose looked up at the wrong stamp
    out = np.empty_like(x_U)
    for k in np.unique(frames):
        centre = start + (k * probe.frame_spacing) * sweep_dir
        T_R_U = rig.T_R_P @ frame_pose_P(centre, sweep_dir, probe.width)
        T_R_F_true = T_R_U @ inv(T_F_U_NOMINAL)
        T_R_F_meas = jitter_pose(T_R_F_true, sigma, rng)
        T_R_F_meas[:3, 3] += lag * (rig.T_R_P[:3, :3] @ sweep_dir)
        mask = frames == k
        out[mask] = transform_points(rig.T_C_U_believed(T_R_F_meas), x_U[mask])
    if perturbation.outlier_point_fraction > 0:
        out, _ = inject_outlier_points(
            out, perturbation.outlier_point_fraction, perturbation.outlier_spread_m, rng
        )
    return LabelledCloud(out, hit_labels)


def _add_spurious_echoes(
    x_U: np.ndarray,
    frames: np.ndarray,
    labels: np.ndarray,
    perturbation,
    probe: ProbeGeometry,
    rng: np.random.Generator,
):
    """False bright streaks in a fraction of frames, labelled like the frame's bone (as a segmenter would)."""
    fraction = perturbation.spurious_echo_frame_fraction
    unique = np.unique(frames)
    if fraction <= 0 or len(unique) == 0:
        return x_U, frames, labels
    chosen = unique[rng.random(len(unique)) < fraction]
    extra_x, extra_f, extra_l = [x_U], [frames], [labels]
    for k in chosen:
        in_frame = frames == k
        length = rng.uniform(3e-3, 10e-3)
        x0 = rng.uniform(0.0, probe.width - length)
        depth = rng.uniform(3e-3, max(float(x_U[in_frame, 1].min()) if in_frame.any() else 20e-3, 4e-3))
        xs = np.arange(x0, x0 + length, probe.line_spacing)
        extra_x.append(np.column_stack([xs, depth + rng.normal(0, 0.3e-3, len(xs)), np.zeros(len(xs))]))
        extra_f.append(np.full(len(xs), k))
        frame_labels = labels[in_frame]
        extra_l.append(np.full(len(xs), np.bincount(frame_labels).argmax() if len(frame_labels) else 0))
    return np.vstack(extra_x), np.concatenate(extra_f), np.concatenate(extra_l)


def hold_pose_R(phantom, rig: Rig, level: str) -> np.ndarray:
    """T_R_F of the probe held on a vertebra in the axial plane (above its neutral centre)."""
    centre = phantom.anatomy.T_P_L0[level][:3, 3]
    on_surface = np.array([phantom.surface_x_P, centre[1], centre[2]])
    return (
        rig.T_R_P
        @ frame_pose_P(on_surface, np.array([0.0, 0.0, 1.0]), ProbeGeometry().width)
        @ inv(T_F_U_NOMINAL)
    )


class TrueDisplacement:
    """Median in-plane motion (x_U, y_U; m) of a level's bone seen in the held probe's image.

    The bone seen is the level's posterior-facing surface within `slab` of the image plane at neutral;
    each call moves it with the level's true motion and projects it into the (true) image frame.
    """

    def __init__(self, phantom, rig: Rig, T_R_F: np.ndarray, level: str, slab: float = 1.5e-3) -> None:
        self.T_U_P = inv(inv(rig.T_R_P) @ T_R_F @ T_F_U_NOMINAL)
        mesh = phantom.anatomy.mesh_in_P(level)
        pts = np.asarray(mesh.vertices)
        facing = np.asarray(mesh.vertex_normals)[:, 0] < -0.2
        q = transform_points(self.T_U_P, pts)
        near = facing & (np.abs(q[:, 2]) < slab) & (q[:, 0] > 0) & (q[:, 0] < ProbeGeometry().width)
        if near.sum() < 5:
            near = facing & (np.abs(q[:, 2]) < 4 * slab)
        self.points_P, self.q0 = pts[near], q[near, :2]
        self.T_L0_P = inv(phantom.anatomy.T_P_L0[level])
        self.level = level

    def __call__(self, poses_P: dict[str, np.ndarray]) -> np.ndarray:
        moved = transform_points(self.T_U_P @ poses_P[self.level] @ self.T_L0_P, self.points_P)
        return np.median(moved[:, :2] - self.q0, axis=0)


def e2e_sweep_cloud(
    phantom,
    poses_P: dict[str, np.ndarray],
    rig: Rig,
    perturbation,
    rng: np.random.Generator,
    model_poses_C: dict[str, np.ndarray],
    segmenter: str = "unet",
    frame_spacing: float = 1.0e-3,
    seed: int = 0,
) -> tuple[LabelledCloud, dict]:
    """The sweep end to end: B-mode frames from the probe's true poses (mock_hw.bmode), bone
    segmentation and vertebra labelling (perception), compounding through the believed chain.

    The labeller gets only the neutral CBCT model's poses, as on the rig. A U-Net without its model
    file falls back to the classical segmenter, and the report says which one ran.
    """
    from spinemotion.config import PerceptionConfig
    from spinemotion.mock_hw.bmode import BModeSimulator, ProbeParams
    from spinemotion.mock_hw.noise import jitter_pose
    from spinemotion.perception.compounding import compound
    from spinemotion.perception.segmentation import VertebraLabeller, get_segmenter

    probe = ProbeParams(spurious_echo_frame_fraction=perturbation.spurious_echo_frame_fraction)
    simulator = BModeSimulator(phantom, probe, seed=seed)
    try:
        seg = get_segmenter(PerceptionConfig(), segmenter)
    except Exception as err:  # a missing or unloadable model file: the classical method has none
        seg, segmenter = (
            get_segmenter(PerceptionConfig(), "classical"),
            f"classical (unet unavailable: {err})",
        )
    labeller = VertebraLabeller.from_poses(model_poses_C)
    start, sweep_dir, length = sweep_path(phantom, poses_P)
    sigma = float(np.hypot(perturbation.robot_sigma_m, perturbation.tracker_sigma_m))
    lag = perturbation.latency_s * ProbeGeometry().sweep_speed
    masks, poses = [], []
    for k in range(int(length / frame_spacing) + 1):  # bounded by the sweep length
        T_P_U = frame_pose_P(start + k * frame_spacing * sweep_dir, sweep_dir, probe.width_m)
        image = simulator.render_image(T_P_U, poses_P)
        T_R_F = jitter_pose(rig.T_R_P @ T_P_U @ inv(T_F_U_NOMINAL), sigma, rng)
        T_R_F[:3, 3] += lag * (rig.T_R_P[:3, :3] @ sweep_dir)
        T_C_U = rig.T_C_U_believed(T_R_F)
        mask = seg.segment(image, probe.spacing_m).mask
        masks.append(labeller.label_mask(mask, T_C_U, probe.spacing_m))
        poses.append(T_C_U)
    cloud = compound(None, np.stack(masks), np.stack(poses), probe.spacing_m)
    if perturbation.outlier_point_fraction > 0:
        from spinemotion.mock_hw.noise import inject_outlier_points

        points, _ = inject_outlier_points(
            cloud.points_m, perturbation.outlier_point_fraction, perturbation.outlier_spread_m, rng
        )
    else:
        points = cloud.points_m
    return LabelledCloud(points, cloud.labels), {"segmenter": segmenter, "frames": len(masks)}


class LiveFrames:
    """End-to-end live tracking: B-mode frames of the held probe, segmentation, flow, integration.

    Each call renders the frame for the phantom's current poses and returns perception's integrated
    displacement of the bone in view (None for the first frame or an invalid step). RAFT without its
    model file falls back to OpenCV's DIS flow, and `methods` says what ran.
    """

    def __init__(
        self,
        phantom,
        rig: Rig,
        T_R_F_hold: np.ndarray,
        segmenter: str = "unet",
        flow: str = "raft",
        seed: int = 0,
    ) -> None:
        from spinemotion.config import PerceptionConfig
        from spinemotion.mock_hw.bmode import BModeSimulator, ProbeParams
        from spinemotion.perception.flow import DisplacementTracker, get_flow
        from spinemotion.perception.segmentation import get_segmenter

        self.probe = ProbeParams()
        self.simulator = BModeSimulator(phantom, self.probe, seed=seed + 1)
        self.T_P_U = inv(rig.T_R_P) @ T_R_F_hold @ T_F_U_NOMINAL
        self.methods = {}
        try:
            self.segmenter = get_segmenter(PerceptionConfig(), segmenter)
            self.methods["segmenter"] = segmenter
        except Exception as err:  # a missing or unloadable model file
            self.segmenter = get_segmenter(PerceptionConfig(), "classical")
            self.methods["segmenter"] = f"classical (unet unavailable: {err})"
        try:
            estimator = get_flow(PerceptionConfig(), flow)
            self.methods["flow"] = flow
        except Exception as err:  # a missing or unloadable model file
            estimator = get_flow(PerceptionConfig(), "dis")
            self.methods["flow"] = f"dis (raft unavailable: {err})"
        self.tracker = DisplacementTracker(estimator, self.probe.spacing_m)

    def __call__(self, poses_P: dict[str, np.ndarray], stamp_ns: int) -> np.ndarray | None:
        image = self.simulator.render_image(self.T_P_U, poses_P)
        mask = self.segmenter.segment(image, self.probe.spacing_m).mask
        step = self.tracker.update(image, mask, stamp_ns)
        return None if step is None or not step.valid else step.total_m
