"""The clinician's readout: motion of each segment between neighbours, flagged against thresholds.

For each motion segment (upper over lower vertebra), the relative pose T_lower_upper is taken at
neutral and at each extreme; the readout is its change: the angulation (rotation angle of the relative
motion, split into sagittal, coronal and axial parts) and the translation of the segment's centre —
the point midway between the two vertebrae's neutral origins, near the disc, carried by the upper
vertebra — in the lower vertebra's frame (anterior-posterior, lateral, axial components; the sagittal
one is the spondylolisthesis measure). Measured at the disc, a rotation about the joint is no
translation; measured at the vertebra's centroid, every normal bend would look like a slip.

Thresholds are published radiographic criteria for flexion-extension films, named with their sources,
so they are applied to the sagittal directions (flexion, extension) only; lateral bends are reported
without flags (`criteria_apply: false`):

- "white_panjabi": White & Panjabi, Clinical Biomechanics of the Spine, 2nd ed. (1990), lumbar
  checklist: sagittal translation > 4.5 mm, sagittal rotation > 15 deg (L1-L4 segments), > 20 deg (L4-L5);
- "dynamic_radiograph": the common flexion-extension criteria of >= 3 mm sagittal translation or
  >= 10 deg angulation between neighbours (e.g. Boden & Wiesel, Spine 15(6):571-576, 1990, who also
  showed how often such values occur in asymptomatic people, which is why both sets are reported).
"""

from __future__ import annotations

import itertools

import numpy as np

from spinemotion.geometry import inv, to_rotvec

SAGITTAL_DIRECTIONS = ("flexion", "extension")  # the criteria are defined on flexion-extension films
THRESHOLDS = {
    "white_panjabi": {
        "translation_mm": 4.5,
        "angulation_deg": 15.0,
        "angulation_deg_L4_L5": 20.0,
        "source": "White & Panjabi, Clinical Biomechanics of the Spine, 2nd ed., 1990",
    },
    "dynamic_radiograph": {
        "translation_mm": 3.0,
        "angulation_deg": 10.0,
        "source": "Boden & Wiesel, Spine 15(6):571-576, 1990 (flexion-extension criteria)",
    },
}


def segment_motion(
    T_C_lower0: np.ndarray, T_C_upper0: np.ndarray, T_C_lower: np.ndarray, T_C_upper: np.ndarray
) -> dict[str, float]:
    """Change of the relative pose of a segment from neutral, in the lower vertebra's neutral axes."""
    rel0 = inv(T_C_lower0) @ T_C_upper0
    rel = inv(T_C_lower) @ T_C_upper
    change = rel @ inv(rel0)  # motion of the upper one seen from the lower one
    # the segment's centre (midway between the neutral origins) as a point of the upper vertebra
    centre_U = 0.5 * (inv(T_C_upper0)[:3, :3] @ (T_C_lower0[:3, 3] - T_C_upper0[:3, 3]))
    # where it moved, in the lower vertebra's axes (x anterior, y left, z superior)
    shift = (rel[:3, :3] @ centre_U + rel[:3, 3]) - (rel0[:3, :3] @ centre_U + rel0[:3, 3])
    rotvec = to_rotvec(change)
    return {
        "translation_mm": float(np.linalg.norm(shift) * 1e3),
        "sagittal_translation_mm": float(abs(shift[0]) * 1e3),
        "lateral_translation_mm": float(abs(shift[1]) * 1e3),
        "axial_translation_mm": float(abs(shift[2]) * 1e3),
        "angulation_deg": float(np.degrees(np.linalg.norm(rotvec))),
        "sagittal_angulation_deg": float(np.degrees(abs(rotvec[1]))),
        "coronal_angulation_deg": float(np.degrees(abs(rotvec[0]))),
        "axial_rotation_deg": float(np.degrees(abs(rotvec[2]))),
    }


def flags(name: str, motion: dict[str, float]) -> dict[str, bool]:
    """Which thresholds a segment's motion reaches (the segment name picks the L4-L5 rotation limit)."""
    out = {}
    for key, limits in THRESHOLDS.items():
        angle_limit = (
            limits.get("angulation_deg_L4_L5", limits["angulation_deg"])
            if name == "L4-L5"
            else limits["angulation_deg"]
        )
        translation = motion["sagittal_translation_mm"]
        angle = motion["sagittal_angulation_deg"] if key == "white_panjabi" else motion["angulation_deg"]
        out[key] = (
            bool(translation > limits["translation_mm"] or angle > angle_limit)
            if key == "white_panjabi"
            else bool(translation >= limits["translation_mm"] or angle >= angle_limit)
        )
    return out


def instability_report(neutral: dict[str, np.ndarray], extremes: dict[str, dict[str, np.ndarray]]) -> dict:
    """Per direction and segment (top first): the change from neutral and the threshold flags."""
    levels = list(neutral)
    report: dict = {"thresholds": THRESHOLDS, "directions": {}}
    for direction, poses in extremes.items():
        segments = {}
        applies = direction in SAGITTAL_DIRECTIONS
        for upper, lower in itertools.pairwise(levels):
            name = f"{upper}-{lower}"
            motion = segment_motion(neutral[lower], neutral[upper], poses[lower], poses[upper])
            found = flags(name, motion) if applies else dict.fromkeys(THRESHOLDS, False)
            segments[name] = {**motion, "criteria_apply": applies, "flags": found}
        report["directions"][direction] = segments
    report["flagged"] = sorted(
        {
            f"{d}:{s}"
            for d, segs in report["directions"].items()
            for s, v in segs.items()
            if any(v["flags"].values())
        }
    )
    return report
