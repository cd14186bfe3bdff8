"""Ground-truth bending of the phantom: spherical joints at the disc centres, a serial chain.

Deliberately not the paper's model (centroid pivots, attenuated copies of the driver's motion, which
the fusion layer estimates with): here each intervertebral joint turns about its own disc centre by
its share of the total bend, with coupled axial rotation, a slightly tilted bend axis, a per-joint
engagement curve and a little joint play, all drawn per trial from a seed. The lowest vertebra is
fixed; every vertebra above carries the rotations of all joints below it, so the top one moves most.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from spinemotion.geometry import axis_angle, make_T

DIRECTIONS = ("neutral", "left_lateral", "right_lateral", "flexion", "extension")
# Bend axes in P (+x anterior, +y the patient's left, +z superior), signed so that a positive angle
# is the named motion: left lateral takes the top towards +y, flexion takes it towards +x.
BEND_AXES = {
    "left_lateral": (-1.0, 0.0, 0.0),
    "right_lateral": (1.0, 0.0, 0.0),
    "flexion": (0.0, 1.0, 0.0),
    "extension": (0.0, -1.0, 0.0),
}
OPPOSITE = {
    "left_lateral": "right_lateral",
    "right_lateral": "left_lateral",
    "flexion": "extension",
    "extension": "flexion",
}

# Segmental range of motion (degrees, one side) by the joint's upper level, after White & Panjabi,
# "Clinical Biomechanics of the Spine" (1990), table of representative lumbar values. Only the
# relative sizes are used: they spread the total bend over the joints.
SEGMENT_ROM_DEG = {
    "lateral": {"T11": 7.0, "T12": 7.0, "L1": 6.0, "L2": 6.0, "L3": 8.0, "L4": 6.0, "L5": 3.0},
    "sagittal": {"T11": 6.0, "T12": 9.0, "L1": 8.0, "L2": 10.0, "L3": 12.0, "L4": 13.0, "L5": 15.0},
}


def body_region(vertices: np.ndarray) -> np.ndarray:
    """Vertices of the vertebral body: the anterior third of the bone, laterally central."""
    x, y = vertices[:, 0], vertices[:, 1]
    depth = x.max() - x.min()
    width = y.max() - y.min()
    mask = (x >= x.max() - 0.36 * depth) & (np.abs(y - np.median(y)) <= 0.3 * width)
    return vertices[mask]


def body_centre(vertices_P: np.ndarray) -> np.ndarray:
    """Centre of the vertebral body's bounding box (inside bone, unlike a vertebra's centroid)."""
    body = body_region(vertices_P)
    return 0.5 * (body.min(axis=0) + body.max(axis=0))


def disc_centre(upper_P: np.ndarray, lower_P: np.ndarray) -> np.ndarray:
    """Midpoint between the upper body's inferior endplate and the lower body's superior endplate."""
    body_u, body_l = body_region(upper_P), body_region(lower_P)
    cu, cl = body_centre(upper_P), body_centre(lower_P)
    axis = (cu - cl) / np.linalg.norm(cu - cl)
    su, sl = (body_u - cu) @ axis, (body_l - cl) @ axis
    # endplate = mean height of the 5 % extreme body vertices along the axis (robust to rim osteophytes)
    low_u = np.mean(np.sort(su)[: max(3, len(su) // 20)])
    high_l = np.mean(np.sort(sl)[-max(3, len(sl) // 20) :])
    return 0.5 * ((cu + low_u * axis) + (cl + high_l * axis))


@dataclass(frozen=True)
class BendTrial:
    """One trial's draw of the bending model's free parameters (per joint, top joint first)."""

    max_angle_rad: dict[str, float]  # total bend of the top vertebra, per direction
    weights: dict[str, np.ndarray]  # share of the bend per joint, per direction (sums to 1)
    coupling: dict[str, np.ndarray]  # coupled axial rotation per unit of bend, per joint
    axis_tilt_rad: dict[str, np.ndarray]  # (J, 2) small tilts of the bend axis per joint
    engagement: dict[str, np.ndarray]  # exponent of each joint's engagement curve f**g
    pivot_offset_m: np.ndarray  # (J, 3) joint play around the estimated disc centre


def draw_trial(
    levels: tuple[str, ...],
    max_angle_rad: dict[str, float],
    variation: float,
    rng: np.random.Generator,
    coupling_ratio: float = 0.25,
    joint_play_m: float = 0.5e-3,
) -> BendTrial:
    """Draws a trial; `variation` 0 gives the nominal model (no randomness), 1 the default spread."""
    joints = len(levels) - 1
    v = float(variation)
    trial: dict[str, dict[str, np.ndarray | float]] = {
        k: {} for k in ("max", "weights", "coupling", "tilt", "engagement")
    }
    for direction, nominal in max_angle_rad.items():
        plane = "sagittal" if direction in ("flexion", "extension") else "lateral"
        rom = np.array([SEGMENT_ROM_DEG[plane].get(level, 6.0) for level in levels[:-1]])
        weights = rom * np.exp(v * 0.2 * rng.standard_normal(joints))
        trial["weights"][direction] = weights / weights.sum()
        trial["max"][direction] = float(nominal) * float(
            np.clip(1.0 + v * 0.08 * rng.standard_normal(), 0.8, 1.2)
        )
        # lateral bending couples with axial rotation (sign and size vary between specimens);
        # flexion couples only weakly
        base = coupling_ratio if plane == "lateral" else 0.05
        trial["coupling"][direction] = (
            base
            * (1.0 + v * 0.4 * rng.standard_normal(joints))
            * (1.0 if v == 0 else rng.choice([-1.0, 1.0]))
        )
        trial["tilt"][direction] = v * np.deg2rad(3.0) * rng.standard_normal((joints, 2))
        trial["engagement"][direction] = np.exp(v * 0.15 * rng.standard_normal(joints))
    return BendTrial(
        max_angle_rad=trial["max"],
        weights=trial["weights"],
        coupling=trial["coupling"],
        axis_tilt_rad=trial["tilt"],
        engagement=trial["engagement"],
        pivot_offset_m=v * joint_play_m * rng.standard_normal((joints, 3)),
    )


def chain_motions(
    direction: str, fraction: float, pivots_P: np.ndarray, trial: BendTrial
) -> list[np.ndarray]:
    """Motion M_k (P to P, applied to the neutral pose) of every vertebra, top first; the last is I.

    Joint j sits between vertebra j and j+1 at `pivots_P[j]` (neutral). Building from the fixed bottom
    up, vertebra j moves with vertebra j+1 and then turns about their joint, carried along.
    """
    joints = len(pivots_P)
    motions = [np.eye(4) for _ in range(joints + 1)]
    if direction == "neutral" or fraction == 0.0:
        return motions
    if fraction < 0.0:
        direction, fraction = OPPOSITE[direction], -fraction
    fraction = float(fraction)
    axis = np.asarray(BEND_AXES[direction])
    total = trial.max_angle_rad[direction]
    for j in range(joints - 1, -1, -1):
        progress = fraction ** trial.engagement[direction][j]
        bend = total * trial.weights[direction][j] * progress
        tilt = trial.axis_tilt_rad[direction][j]
        tilted = axis_angle(_perpendicular(axis), tilt[0]) @ axis_angle([0, 0, 1], tilt[1]) @ axis
        R = axis_angle([0, 0, 1], trial.coupling[direction][j] * bend) @ axis_angle(tilted, bend)
        pivot = pivots_P[j] + trial.pivot_offset_m[j]
        motions[j] = motions[j + 1] @ make_T(R, pivot - R @ pivot)
    return motions


def _perpendicular(axis: np.ndarray) -> np.ndarray:
    other = np.array([0.0, 0.0, 1.0]) if abs(axis[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    return np.cross(axis, other)
