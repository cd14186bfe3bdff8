"""Accuracy of perception on held-out simulated anatomy (`spinemotion eval segmentation|compounding|flow`).

A scorer: it reads the simulator's ground truth (labels, true poses, the phantom's distance field)
to score, and feeds the estimators only what a rig would give them (frames, believed poses).
Held-out data: the real L1-L5 meshes (when ../shared/anatomy is there) and procedural seeds the
models never saw, rendered with a data seed (2000+) that neither training nor model selection used.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from spinemotion.config import PerceptionConfig
from spinemotion.geometry import PoseBuffer, inv, make_T
from spinemotion.perception import simdata
from spinemotion.perception.compounding import CalibrationChain, compound, frame_poses
from spinemotion.perception.flow import DisplacementTracker, get_flow
from spinemotion.perception.metrics import dice, end_point_error, surface_distances_m
from spinemotion.perception.segmentation import VertebraLabeller, get_segmenter

TEST_DATA_SEED = 2000


def _summary(values_m: list[float]) -> dict[str, float]:
    v = np.asarray([x for x in values_m if np.isfinite(x)]) * 1e3
    if v.size == 0:
        return {"mean_mm": float("nan"), "median_mm": float("nan"), "p95_mm": float("nan")}
    return {
        "mean_mm": round(float(v.mean()), 3),
        "median_mm": round(float(np.median(v)), 3),
        "p95_mm": round(float(np.percentile(v, 95)), 3),
    }


# --- segmentation ------------------------------------------------------------------------------


def eval_segmentation(
    frames_per_anatomy: int = 30,
    methods: tuple[str, ...] = ("unet", "classical"),
    config: PerceptionConfig | None = None,
) -> dict:
    """Dice and bone-surface distance per method over held-out anatomies."""
    config = config or PerceptionConfig()
    segmenters = {m: get_segmenter(config, m) for m in methods}
    scores = {
        m: {"dice": [], "pred_to_true": [], "assd": [], "per_anatomy": {}, "false_positive_frames": 0}
        for m in methods
    }
    frames = no_bone = 0
    for anatomy, seed in simdata.held_out_anatomies():
        name = "lumbar-L1-L5" if anatomy != "procedural" else f"procedural-{seed}"
        per = {m: [] for m in methods}
        for image, label, spacing in simdata.segmentation_frames(
            anatomy, seed, frames_per_anatomy, TEST_DATA_SEED
        ):
            truth = label > 0
            frames += 1
            no_bone += int(not truth.any())
            for m, seg in segmenters.items():
                mask = seg.segment(image, spacing).mask
                if not truth.any():  # no bone in view: any detection is a false positive frame
                    scores[m]["false_positive_frames"] += int(mask.sum() > 20)
                    continue
                d = surface_distances_m(mask, truth, spacing)
                scores[m]["dice"].append(dice(mask, truth))
                scores[m]["pred_to_true"].append(d["mean_pred_to_true_m"])
                scores[m]["assd"].append(d["assd_m"])
                per[m].append(dice(mask, truth))
        for m in methods:
            scores[m]["per_anatomy"][name] = round(float(np.mean(per[m])), 4)
    out = {
        "frames": frames,
        "frames_without_bone": no_bone,
        "anatomies": [a for a, _ in simdata.held_out_anatomies()],
        "methods": {},
    }
    for m, s in scores.items():
        out["methods"][m] = {
            "dice_mean": round(float(np.mean(s["dice"])), 4),
            "surface_distance_pred_to_true": _summary(s["pred_to_true"]),
            "surface_distance_symmetric": _summary(s["assd"]),
            "dice_per_anatomy": s["per_anatomy"],
            "false_positive_frames": s["false_positive_frames"],
        }
    return out


# --- compounding -----------------------------------------------------------------------------


@dataclass
class SweepTruth:
    images: np.ndarray
    labels: np.ndarray
    stamps_ns: np.ndarray
    T_R_F: np.ndarray  # true flange poses at the frames' acquisition
    chain: CalibrationChain  # true chain
    T_C_P: np.ndarray
    spacing_m: tuple[float, float]


def simulate_sweep(
    anatomy: str, seed: int, direction: str = "left_lateral", frames: int = 120, speed_m_s: float = 0.01
) -> tuple[SweepTruth, object, dict]:
    """A transverse sweep from the bottom to the top vertebra over the bent phantom."""
    from spinemotion.mock_hw.bmode import probe_pose
    from spinemotion.mock_hw.device_world import RigTruth, image_frame_in_flange

    rng = np.random.default_rng([TEST_DATA_SEED, seed, 3])
    world = simdata.make_world(anatomy, seed, rng, vary_probe=False)
    ph, sim = world.phantom, world.sim
    poses = ph.pose_at(direction, 1.0)
    z0, z1 = poses[ph.levels[-1]][2, 3] - 0.01, poses[ph.levels[0]][2, 3] + 0.01
    T_F_U = image_frame_in_flange(sim.probe.width_m)
    T_O_R = RigTruth().T_O_R
    T_C_P = make_T(t=[0.12, 0.10, 0.02])  # the CBCT volume's corner, somewhere near the spine
    chain = CalibrationChain(T_C_O=T_C_P @ inv(ph.T_R_P) @ inv(T_O_R), T_O_R=T_O_R, T_F_U=T_F_U)
    zs = np.linspace(z0, z1, frames)
    images, labels, flanges = [], [], []
    for z in zs:
        T_P_U = probe_pose(ph, float(z))
        image, label = sim.render(T_P_U, poses)
        images.append(image)
        labels.append(label)
        flanges.append(ph.T_R_P @ T_P_U @ inv(T_F_U))
    stamps = (np.abs(zs - z0) / speed_m_s * 1e9).astype(np.int64) + 1_000_000_000
    truth = SweepTruth(
        np.array(images), np.array(labels), stamps, np.array(flanges), chain, T_C_P, sim.probe.spacing_m
    )
    return truth, ph, poses


def believed_poses(truth: SweepTruth, noise: str, rng: np.random.Generator, robot_rate_hz: float = 200.0):
    """T_C_U of every frame as the rig believes it: perturbed calibration, noisy robot samples at
    their own rate (interpolated at the frame stamps), and a residual frame latency."""
    from spinemotion.mock_hw.noise import draw, jitter_pose

    p = draw(noise, rng)
    chain = CalibrationChain(
        T_C_O=truth.chain.T_C_O,
        T_O_R=truth.chain.T_O_R @ p.T_O_R_error,
        T_F_U=truth.chain.T_F_U @ p.T_F_U_error,
        latency_s=0.0,
    )
    true_flange = PoseBuffer(max_samples=len(truth.stamps_ns) + 2)
    for stamp, T in zip(truth.stamps_ns, truth.T_R_F, strict=True):
        true_flange.add(int(stamp), T)
    robot = PoseBuffer(max_samples=100_000)
    first, last = int(truth.stamps_ns[0]), int(truth.stamps_ns[-1])
    for stamp in np.arange(first - 50_000_000, last + 50_000_000, int(1e9 / robot_rate_hz)):
        s = int(np.clip(stamp, first, last))
        robot.add(int(stamp), jitter_pose(true_flange.lookup(s), p.robot_sigma_m, rng))
    stamps = truth.stamps_ns + round(p.latency_s * 1e9)  # frames stamped off by the residual latency
    return frame_poses(stamps, robot, chain), p


def eval_compounding(
    anatomy: str | None = None,
    seed: int = 0,
    noise_levels: tuple[str, ...] = ("none", "realistic"),
    frames: int = 120,
    config: PerceptionConfig | None = None,
) -> dict:
    """Distance of compounded bone points to the true bent bone surface, and the speed of compounding."""
    config = config or PerceptionConfig()
    if anatomy is None:
        anatomy, seed = simdata.held_out_anatomies()[0]
    truth, phantom, poses = simulate_sweep(anatomy, seed, frames=frames)
    seg = get_segmenter(config)
    start = time.perf_counter()
    masks = np.array([seg.segment(im, truth.spacing_m).mask for im in truth.images]).astype(np.uint8)
    seg_s = time.perf_counter() - start
    out = {
        "anatomy": anatomy,
        "seed": seed,
        "frames": frames,
        "segmenter": seg.method,
        "segmentation_frames_per_s": round(frames / seg_s, 1),
        "levels": {},
    }
    T_P_C = inv(truth.T_C_P)
    # the CBCT model as fusion would hand it over before registration: neutral poses with meshes
    neutral = phantom.neutral()
    labeller = VertebraLabeller.from_poses(
        {lv: truth.T_C_P @ neutral[lv] for lv in phantom.levels},
        {lv: np.asarray(phantom.anatomy.meshes[lv].vertices) for lv in phantom.levels},
    )
    for level in noise_levels:
        rng = np.random.default_rng([TEST_DATA_SEED, seed, len(level)])
        poses_C, _ = believed_poses(truth, level, rng)
        t0 = time.perf_counter()
        cloud = compound(None, masks, poses_C, truth.spacing_m, config.outlier_neighbours, config.outlier_std)
        dt = time.perf_counter() - t0
        from spinemotion.geometry import transform_points

        dist, true_level = phantom.signed_distance(
            transform_points(T_P_C, cloud.points_m), poses, return_level=True
        )
        dist = np.abs(dist)
        on_bone = dist < 2e-3
        labels = labeller.label_points(cloud.points_m)
        out["levels"][level] = {
            "points": len(cloud),
            **_summary(list(dist)),
            "compound_points_per_s": round(len(cloud) / dt),
            "compound_frames_per_s": round(frames / dt, 1),
            "label_accuracy": round(float(np.mean(labels[on_bone] == true_level[on_bone])), 4),
        }
    return out


# --- flow ----------------------------------------------------------------------------------------


def eval_flow(
    pairs_per_anatomy: int = 15,
    directions: tuple[str, ...] = ("left_lateral", "flexion"),
    methods: tuple[str, ...] = ("raft", "dis"),
    config: PerceptionConfig | None = None,
) -> dict:
    """End-point error on held-out pairs, and the integrated L1 displacement error over 2 s bends.

    Beside the methods, `reference_true_flow` is the same tracker fed the simulator's true flow: the
    error the tracker itself leaves (out-of-plane motion, the region's median) with a perfect flow.
    It is a bound for reading the methods' figures, never an estimate.
    """
    config = config or PerceptionConfig()
    flows = {m: get_flow(config, m) for m in methods}
    epe = {m: {"all": [], "bone": []} for m in methods}
    for anatomy, seed in simdata.held_out_anatomies():
        for img0, img1, truth, lab0 in simdata.flow_pairs(anatomy, seed, pairs_per_anatomy, TEST_DATA_SEED):
            near = _near_bone(lab0)
            for m, f in flows.items():
                est = f.flow(img0, img1)
                epe[m]["all"].append(end_point_error(est, truth))
                if near.any():
                    epe[m]["bone"].append(end_point_error(est, truth, near))
    seg = get_segmenter(config)
    tracking = {m: [] for m in methods}
    reference = []
    sequences = []
    for anatomy, seed in simdata.held_out_anatomies():
        for direction in directions:
            seq = simdata.tracking_sequence(
                anatomy, seed, direction, data_seed=TEST_DATA_SEED, with_true_flow=True
            )
            masks = [seg.segment(im, seq.spacing_m).mask for im in seq.images]
            true_total = seq.true_disp_m[-1]
            reference.append(_tracking_error(_true_flow_track(seq, masks), seq.true_disp_m))
            sequences.append(
                {
                    "anatomy": anatomy,
                    "seed": seed,
                    "direction": direction,
                    "true_displacement_mm": np.round(true_total * 1e3, 3).tolist(),
                }
            )
            for m, f in flows.items():
                est = _track(DisplacementTracker(f, seq.spacing_m), seq, masks)
                tracking[m].append(_tracking_error(est, seq.true_disp_m))
                sequences[-1][f"{m}_displacement_mm"] = np.round(est[-1] * 1e3, 3).tolist()
                sequences[-1][f"{m}_error_final_mm"] = round(tracking[m][-1]["final_mm"], 3)
            sequences[-1]["reference_error_final_mm"] = round(reference[-1]["final_mm"], 3)
    out = {"pairs": len(epe[methods[0]]["all"]), "sequences": sequences, "methods": {}}
    for m in methods:
        out["methods"][m] = {
            "epe_px": round(float(np.mean(epe[m]["all"])), 4),
            "epe_bone_px": round(float(np.mean(epe[m]["bone"])), 4),
            **_mean_tracking_error(tracking[m]),
        }
    out["reference_true_flow"] = _mean_tracking_error(reference)
    if "raft" in methods and "dis" in methods:
        r, d = out["methods"]["raft"], out["methods"]["dis"]
        out["raft_over_dis_integrated_final"] = round(
            r["integrated_error_final_mm"] / max(d["integrated_error_final_mm"], 1e-9), 3
        )
        out["goal_raft_at_most_70pct_of_dis"] = bool(out["raft_over_dis_integrated_final"] <= 0.7)
    return out


def eval_hold(
    swings: int = 6,
    swing_s: float = 6.0,
    max_fraction: float = 0.6,
    directions: tuple[str, ...] = ("left_lateral", "flexion"),
    methods: tuple[str, ...] = ("dis",),
    config: PerceptionConfig | None = None,
) -> dict:
    """A long hold's drift: the phantom swings from neutral to `max_fraction` of a bend and back,
    `swings` times, while the probe holds on L1. Each method tracks it twice, with the tracker's
    anchor (re-measured from the first frame near it) and as a plain sum, on the same frames and
    masks; per swing, the error back at neutral (its last frame) and the RMS over it."""
    config = config or PerceptionConfig()
    flows = {m: get_flow(config, m) for m in methods}
    seg = get_segmenter(config)
    variants = {"anchored": {}, "summed": {"anchor_search_m": None}}
    rows = []
    for anatomy, seed in simdata.held_out_anatomies():
        for direction in directions:
            seq = simdata.tracking_sequence(
                anatomy, seed, direction, duration_s=swing_s / 2, max_fraction=max_fraction,
                data_seed=TEST_DATA_SEED, swings=swings,
            )
            masks = [seg.segment(im, seq.spacing_m).mask for im in seq.images]
            peak = np.linalg.norm(seq.true_disp_m, axis=1).max()
            row = {"anatomy": anatomy, "seed": seed, "direction": direction, "frames": len(seq.images),
                   "peak_displacement_mm": round(float(peak * 1e3), 2)}
            for m, f in flows.items():
                for variant, kwargs in variants.items():
                    tracker = DisplacementTracker(f, seq.spacing_m, **kwargs)
                    err_m = np.linalg.norm(_track(tracker, seq, masks) - seq.true_disp_m, axis=1)
                    row[f"{m}_{variant}"] = {**_per_swing(err_m, swings), "reanchors": tracker.reanchors}
            rows.append(row)
    mean = {}
    for key in (f"{m}_{variant}" for m in methods for variant in variants):
        last = [(r[key]["neutral_error_mm"][-1], r[key]["rms_mm"][-1]) for r in rows]
        mean[key] = dict(zip(("last_neutral_error_mm", "last_swing_rms_mm"),
                             np.round(np.mean(last, axis=0), 3).tolist(), strict=True))
    return {"swings": swings, "swing_s": swing_s, "max_fraction": max_fraction, "mean": mean, "holds": rows}


def _per_swing(err_m: np.ndarray, swings: int) -> dict[str, list[float]]:
    """Per swing of a hold's error series: at its end (back at neutral) and its RMS, in mm."""
    n = (len(err_m) - 1) // swings
    ends = [err_m[(k + 1) * n] for k in range(swings)]
    rms = [np.sqrt(np.mean(err_m[k * n : (k + 1) * n] ** 2)) for k in range(swings)]
    return {"neutral_error_mm": np.round(np.array(ends) * 1e3, 3).tolist(),
            "rms_mm": np.round(np.array(rms) * 1e3, 3).tolist()}


def _tracking_error(est_m: np.ndarray, true_m: np.ndarray) -> dict[str, float]:
    err = np.linalg.norm(est_m - true_m, axis=1)
    return {"final_mm": float(err[-1] * 1e3), "rms_mm": float(np.sqrt(np.mean(err**2)) * 1e3)}


def _mean_tracking_error(errors: list[dict[str, float]]) -> dict[str, float]:
    return {
        "integrated_error_final_mm": round(float(np.mean([e["final_mm"] for e in errors])), 3),
        "integrated_error_rms_mm": round(float(np.mean([e["rms_mm"] for e in errors])), 3),
    }


def _track(tracker: DisplacementTracker, seq: simdata.TrackingSequence, masks: list) -> np.ndarray:
    """(T, 2) integrated displacement over the sequence, zero at its first frame."""
    est = [np.zeros(2)]
    for i, (image, mask) in enumerate(zip(seq.images, masks, strict=True)):
        step = tracker.update(image, mask, int(seq.stamps_ns[i]))
        if step is not None:
            est.append(step.total_m)
    return np.array(est)


class _TrueFlowReplay:
    """Hands the tracker each pair's true flow in turn, in place of a flow method (a scorer's
    reference: the tracker is the same, only the flow is perfect)."""

    method = "true_flow"

    def __init__(self, flows: np.ndarray) -> None:
        self._flows = iter(flows)

    def flow(self, previous: np.ndarray, current: np.ndarray) -> np.ndarray:
        return next(self._flows).astype(np.float32)


def _true_flow_track(seq: simdata.TrackingSequence, masks: list) -> np.ndarray:
    """The tracker over the sequence's true flows. Uncropped, so every pair asks for its flow."""
    tracker = DisplacementTracker(
        _TrueFlowReplay(seq.true_flows), seq.spacing_m, crop_margin_px=None, anchor_search_m=None
    )
    return _track(tracker, seq, masks)


def _near_bone(label: np.ndarray) -> np.ndarray:
    import cv2

    return cv2.dilate((label > 0).astype(np.uint8), np.ones((9, 15), np.uint8)).astype(bool)
