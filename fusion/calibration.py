"""The calibration chain T_C_U = T_C_O @ T_O_R @ T_R_F(q) @ T_F_U, and the procedures that fill it.

- hand-eye (tracker O to robot base R) from paired poses: OpenCV's `calibrateRobotWorldHandEye`
  (both unknowns at once: T_O_R and the marker on the flange T_F_M) or `calibrateHandEye`;
- probe calibration T_F_U from a point phantom (one fixed point imaged from many poses) or a plane
  phantom (the single-wall method: a flat bottom seen as a line), solved by scipy least squares;
- temporal calibration: the frame grabber's latency relative to the robot, from one motion seen by
  both (the lag that best aligns the two signals).

Each writes a calibration file (JSON: a 4x4 `T` in metres, or a `latency_s`, plus its residuals)
that the rig config's `calibration` section references.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.optimize import least_squares

from spinemotion.errors import ConfigError
from spinemotion.geometry import from_rotvec, inv, is_rigid, to_rotvec, transform_points

MAX_RIG_DISTANCE_M = 10.0  # no two frames of a rig are farther apart; a larger translation is in mm


def save_calibration(
    path: str | Path, kind: str, residuals: dict, T: np.ndarray | None = None, **values: float
) -> Path:
    """Writes a calibration file: {"kind", "T" (metres) or values, "residuals", "created_utc"}."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    doc = {
        "kind": kind,
        "created_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        **values,
        "residuals": residuals,
    }
    if T is not None:
        doc["T"] = np.asarray(T, dtype=float).tolist()
    path.write_text(json.dumps(doc, indent=2) + "\n")
    return path


def load_transform(path: str | Path) -> np.ndarray:
    """The 4x4 `T` of a calibration file; ConfigError naming the file and what is wrong."""
    path = Path(path)
    try:
        T = np.asarray(json.loads(path.read_text())["T"], dtype=float)
    except (OSError, KeyError, ValueError, TypeError, OverflowError, RecursionError) as err:
        raise ConfigError(f"{path}: not a calibration file with a 4x4 `T`: {err!r}") from err
    if T.shape != (4, 4) or not is_rigid(T, tol=1e-5):
        raise ConfigError(f"{path}: `T` is not a rigid 4x4 transform")
    distance = float(np.linalg.norm(T[:3, 3]))
    if distance > MAX_RIG_DISTANCE_M:
        raise ConfigError(f"{path}: `T` translates {distance:g}, more than the {MAX_RIG_DISTANCE_M:g} m "
                          "across any rig: millimetres instead of metres?")
    return T


@dataclass
class CalibrationChain:
    """The static parts of the chain; the robot supplies T_R_F(q) per frame."""

    T_C_O: np.ndarray
    T_O_R: np.ndarray
    T_F_U: np.ndarray
    frame_latency_s: float = 0.0

    @classmethod
    def from_config(cls, calibration) -> CalibrationChain:
        """From the rig config's `calibration` section; a missing file is an error, not a guess."""
        missing = [name for name in ("T_C_O", "T_O_R", "T_F_U") if getattr(calibration, name) is None]
        if missing:
            raise ConfigError(f"calibration: no file for {', '.join(missing)} in the rig config")
        return cls(
            T_C_O=load_transform(calibration.T_C_O),
            T_O_R=load_transform(calibration.T_O_R),
            T_F_U=load_transform(calibration.T_F_U),
            frame_latency_s=calibration.frame_latency_s,
        )

    @property
    def T_C_R(self) -> np.ndarray:
        return self.T_C_O @ self.T_O_R

    def T_C_U(self, T_R_F: np.ndarray) -> np.ndarray:
        """The paper's chain for one frame."""
        return self.T_C_O @ self.T_O_R @ T_R_F @ self.T_F_U


def _pose_error(A: np.ndarray, B: np.ndarray) -> tuple[float, float]:
    D = inv(A) @ B
    return float(np.linalg.norm(D[:3, 3])), float(np.linalg.norm(to_rotvec(D)))


def _residual_report(errors: list[tuple[float, float]]) -> dict[str, float]:
    t = np.array([e[0] for e in errors]) * 1e3
    r = np.degrees([e[1] for e in errors])
    return {
        "translation_rms_mm": float(np.sqrt(np.mean(t**2))),
        "translation_max_mm": float(t.max()),
        "rotation_rms_deg": float(np.sqrt(np.mean(r**2))),
        "rotation_max_deg": float(np.max(r)),
        "pairs": len(errors),
    }


def hand_eye(
    T_R_F: list[np.ndarray], T_O_M: list[np.ndarray], method: str = "robot_world"
) -> tuple[np.ndarray, np.ndarray, dict]:
    """(T_O_R, T_F_M, residuals) from flange poses and the tracked marker's poses, paired in time.

    T_O_M_i = T_O_R @ T_R_F_i @ T_F_M. In OpenCV's robot-world/hand-eye terms the marker is the
    "camera" riding on the gripper and the tracker is the "world": world->cam = T_M_O, base->gripper
    = T_F_R, and it returns base->world = T_O_R and gripper->cam = T_M_F.
    """
    import cv2

    if len(T_R_F) != len(T_O_M) or len(T_R_F) < 3:
        raise ConfigError(f"hand-eye needs at least 3 paired poses, got {len(T_R_F)} and {len(T_O_M)}")
    if method == "robot_world":
        T_M_O = [inv(T) for T in T_O_M]
        T_F_R = [inv(T) for T in T_R_F]
        R_b2w, t_b2w, R_g2c, t_g2c = cv2.calibrateRobotWorldHandEye(
            [T[:3, :3] for T in T_M_O],
            [T[:3, 3].reshape(3, 1) for T in T_M_O],
            [T[:3, :3] for T in T_F_R],
            [T[:3, 3].reshape(3, 1) for T in T_F_R],
            method=cv2.CALIB_ROBOT_WORLD_HAND_EYE_SHAH,
        )
        T_O_R = _homogeneous(R_b2w, t_b2w)
        T_F_M = inv(_homogeneous(R_g2c, t_g2c))
    elif method == "hand_eye":
        # eye-to-hand form: the fixed tracker plays the camera; pass base->gripper as "gripper2base"
        T_F_R = [inv(T) for T in T_R_F]
        R_c2g, t_c2g = cv2.calibrateHandEye(
            [T[:3, :3] for T in T_F_R],
            [T[:3, 3] for T in T_F_R],
            [T[:3, :3] for T in T_O_M],
            [T[:3, 3] for T in T_O_M],
            method=cv2.CALIB_HAND_EYE_PARK,
        )
        T_R_O = _homogeneous(R_c2g, t_c2g)
        T_O_R = inv(T_R_O)
        T_F_M = _average_pose([inv(T_O_R @ a) @ b for a, b in zip(T_R_F, T_O_M, strict=True)])
    else:
        raise ConfigError(f"hand-eye method {method!r}: expected robot_world or hand_eye")
    errors = [_pose_error(T_O_R @ a @ T_F_M, b) for a, b in zip(T_R_F, T_O_M, strict=True)]
    return T_O_R, T_F_M, {"method": method, **_residual_report(errors)}


def _homogeneous(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = np.asarray(R, dtype=float)
    T[:3, 3] = np.asarray(t, dtype=float).reshape(3)
    return T


def _average_pose(Ts: list[np.ndarray]) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    R = Rotation.from_matrix(np.stack([T[:3, :3] for T in Ts])).mean().as_matrix()
    return _homogeneous(R, np.mean([T[:3, 3] for T in Ts], axis=0))


def probe_calibration_point(
    T_R_F: list[np.ndarray], points_U: np.ndarray, T_F_U_guess: np.ndarray
) -> tuple[np.ndarray, np.ndarray, dict]:
    """(T_F_U, the point in R, residuals): one fixed point (a bead or crossed wires) seen in every frame."""
    points_U = np.asarray(points_U, dtype=float).reshape(-1, 3)
    if len(T_R_F) != len(points_U) or len(points_U) < 6:
        raise ConfigError(
            f"point calibration needs at least 6 frames with one point each, got {len(points_U)}"
        )
    p0 = np.mean(
        [transform_points(T @ T_F_U_guess, x[None])[0] for T, x in zip(T_R_F, points_U, strict=True)], axis=0
    )

    def residual(z: np.ndarray) -> np.ndarray:
        T_F_U = from_rotvec(z[:3], z[3:6])
        return np.concatenate(
            [transform_points(T @ T_F_U, x[None])[0] - z[6:] for T, x in zip(T_R_F, points_U, strict=True)]
        )

    fit = least_squares(
        residual, np.concatenate([to_rotvec(T_F_U_guess), T_F_U_guess[:3, 3], p0]), method="lm"
    )
    r = fit.fun.reshape(-1, 3)
    d = np.linalg.norm(r, axis=1) * 1e3
    return (
        from_rotvec(fit.x[:3], fit.x[3:6]),
        fit.x[6:],
        {
            "method": "point",
            "rms_mm": float(np.sqrt(np.mean(d**2))),
            "max_mm": float(d.max()),
            "frames": len(d),
        },
    )


def probe_calibration_plane(
    T_R_F: list[np.ndarray], lines_U: list[np.ndarray], T_F_U_guess: np.ndarray
) -> tuple[np.ndarray, np.ndarray, dict]:
    """(T_F_U, plane (n, d) in R, residuals): the single-wall method, a flat bottom imaged as a line.

    Every segmented line point x satisfies n . (T_R_F @ T_F_U @ x) = d. The poses must tilt the probe
    about several axes, or the problem is degenerate (the residual report's condition number says so).
    """
    if len(T_R_F) != len(lines_U) or len(T_R_F) < 10:
        raise ConfigError(f"plane calibration needs at least 10 frames, got {len(T_R_F)}")
    seen = np.vstack([transform_points(T @ T_F_U_guess, x) for T, x in zip(T_R_F, lines_U, strict=True)])
    centre = seen.mean(axis=0)
    _, _, Vt = np.linalg.svd(seen - centre)
    n0 = Vt[2]

    def plane(z: np.ndarray) -> tuple[np.ndarray, float]:
        a, b = z[6], z[7]
        n = np.array([np.cos(a) * np.cos(b), np.sin(a) * np.cos(b), np.sin(b)])
        return n, z[8]

    def residual(z: np.ndarray) -> np.ndarray:
        T_F_U = from_rotvec(z[:3], z[3:6])
        n, d = plane(z)
        return np.concatenate(
            [transform_points(T @ T_F_U, x) @ n - d for T, x in zip(T_R_F, lines_U, strict=True)]
        )

    a0, b0 = np.arctan2(n0[1], n0[0]), np.arcsin(np.clip(n0[2], -1, 1))
    z0 = np.concatenate([to_rotvec(T_F_U_guess), T_F_U_guess[:3, 3], [a0, b0, float(centre @ n0)]])
    fit = least_squares(
        residual, z0, method="lm", x_scale=np.array([0.01] * 3 + [1e-3] * 3 + [0.01, 0.01, 1e-3])
    )
    n, d = plane(fit.x)
    r = fit.fun * 1e3
    cond = float(np.linalg.cond(fit.jac.T @ fit.jac))
    return (
        from_rotvec(fit.x[:3], fit.x[3:6]),
        np.append(n, d),
        {
            "method": "plane",
            "rms_mm": float(np.sqrt(np.mean(r**2))),
            "max_mm": float(np.abs(r).max()),
            "frames": len(lines_U),
            "points": len(r),
            "condition_number": cond,
        },
    )


def temporal_calibration(
    stamps_a_s: np.ndarray,
    signal_a: np.ndarray,
    stamps_b_s: np.ndarray,
    signal_b: np.ndarray,
    max_lag_s: float = 0.2,
    step_s: float = 1e-3,
) -> dict:
    """The lag of stream b behind stream a (seconds): b(t) ~ a(t - lag), by normalised correlation.

    For the frame grabber: a = the robot's probe height, b = the depth of a flat bottom in the image
    while the probe moves up and down; lag > 0 means frames are stamped late.
    """
    stamps_a_s, stamps_b_s = np.asarray(stamps_a_s, float), np.asarray(stamps_b_s, float)
    lo, hi = max(stamps_a_s[0], stamps_b_s[0]) + max_lag_s, min(stamps_a_s[-1], stamps_b_s[-1]) - max_lag_s
    if hi - lo < 4 * max_lag_s:
        raise ConfigError("temporal calibration: the two recordings overlap too little for the lag range")
    grid = np.arange(lo, hi, step_s)
    b = np.interp(grid, stamps_b_s, signal_b)
    b = (b - b.mean()) / (b.std() + 1e-12)
    lags = np.arange(-max_lag_s, max_lag_s + step_s / 2, step_s)
    scores = []
    for lag in lags:  # bounded: 2 * max_lag / step + 1 values
        a = np.interp(grid - lag, stamps_a_s, signal_a)
        a = (a - a.mean()) / (a.std() + 1e-12)
        scores.append(float(np.mean(a * b)))
    scores = np.asarray(scores)
    i = int(np.argmax(scores))
    shift = 0.0
    if 0 < i < len(scores) - 1:
        denom = scores[i - 1] - 2 * scores[i] + scores[i + 1]
        shift = 0.5 * (scores[i - 1] - scores[i + 1]) / denom if denom < 0 else 0.0
    return {
        "latency_s": float(lags[i] + shift * step_s),
        "correlation": float(scores[i]),
        "searched_s": [float(-max_lag_s), float(max_lag_s)],
    }
