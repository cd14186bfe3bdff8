"""The LBR iiwa 14 R820 as a Pinocchio model: forward kinematics, frame Jacobians, gravity, limits.

The URDF beside this file is the project's own, written from DESIGN.md's public facts. A tool frame
(the probe face, from the rig config) is added on the flange so that every query can name it.
Pinocchio's `Data` is scratch space that is not thread-safe: each thread (the 1 kHz loop, a command
handler) builds its own `LbrModel`.
"""

from __future__ import annotations

from importlib import resources
from pathlib import Path

import numpy as np
import pinocchio as pin

from spinemotion.errors import ConfigError

URDF_NAME = "lbr_iiwa14_r820.urdf"
FLANGE = "flange"
PROBE = "probe"


def default_urdf_path() -> Path:
    return Path(str(resources.files("spinemotion.control.kinematics") / URDF_NAME))


def load_urdf_model(path: Path | None = None) -> pin.Model:
    path = Path(path) if path is not None else default_urdf_path()
    if not path.exists():
        raise ConfigError(f"robot URDF {path} does not exist")
    try:
        return pin.buildModelFromUrdf(str(path))
    except (RuntimeError, ValueError) as err:
        raise ConfigError(f"robot URDF {path} does not load: {err}") from err


def default_T_F_probe() -> np.ndarray:
    """A probe face 0.20 m beyond the flange along its z axis (holder plus a linear probe)."""
    T = np.eye(4)
    T[2, 3] = 0.20
    return T


class LbrModel:
    """Kinematics of one arm with a probe tool frame; every input and output in SI units."""

    def __init__(self, urdf_path: Path | None = None, T_F_probe: np.ndarray | None = None) -> None:
        self.model = load_urdf_model(urdf_path)
        T_F_probe = default_T_F_probe() if T_F_probe is None else np.asarray(T_F_probe, dtype=float)
        flange_id = self.model.getFrameId(FLANGE)
        flange = self.model.frames[flange_id]
        placement = flange.placement * pin.SE3(T_F_probe[:3, :3], T_F_probe[:3, 3])
        probe = pin.Frame(PROBE, flange.parentJoint, flange_id, placement, pin.FrameType.OP_FRAME)
        self.model.addFrame(probe)
        self.data = self.model.createData()
        self.T_F_probe = T_F_probe.copy()
        self.n_joints = self.model.nq
        self.q_min = self.model.lowerPositionLimit.copy()
        self.q_max = self.model.upperPositionLimit.copy()
        self.v_max = self.model.velocityLimit.copy()
        self.tau_max = self.model.effortLimit.copy()
        self._frame_ids = {FLANGE: flange_id, PROBE: self.model.getFrameId(PROBE)}

    def frame_id(self, frame: str) -> int:
        try:
            return self._frame_ids[frame]
        except KeyError:
            if not self.model.existFrame(frame):
                raise ConfigError(f"robot model has no frame {frame!r}") from None
            self._frame_ids[frame] = self.model.getFrameId(frame)
            return self._frame_ids[frame]

    def fk(self, q: np.ndarray, frame: str = FLANGE) -> np.ndarray:
        """T_R_frame at joint positions q (4x4; R is the robot base)."""
        fid = self.frame_id(frame)
        pin.forwardKinematics(self.model, self.data, q)
        return pin.updateFramePlacement(self.model, self.data, fid).homogeneous

    def jacobian(self, q: np.ndarray, frame: str = PROBE) -> np.ndarray:
        """6x7 Jacobian of `frame`: rows (v, w) of the frame origin, both expressed in the base frame R."""
        fid = self.frame_id(frame)
        return pin.computeFrameJacobian(self.model, self.data, q, fid, pin.LOCAL_WORLD_ALIGNED)

    def fk_and_jacobian(self, q: np.ndarray, frame: str = PROBE) -> tuple[np.ndarray, np.ndarray]:
        """(T_R_frame, J) from one pass, for loops that need both each cycle."""
        fid = self.frame_id(frame)
        J = pin.computeFrameJacobian(self.model, self.data, q, fid, pin.LOCAL_WORLD_ALIGNED)
        return self.data.oMf[fid].homogeneous, J

    def placement(self, frame: str) -> np.ndarray:
        """T_R_frame from the joint placements of the last fk/jacobian call (no new FK pass)."""
        return pin.updateFramePlacement(self.model, self.data, self.frame_id(frame)).homogeneous

    def gravity(self, q: np.ndarray) -> np.ndarray:
        """Joint torques that hold the arm against gravity (rough inertias; emulator use)."""
        return pin.computeGeneralizedGravity(self.model, self.data, q).copy()

    def within_limits(self, q: np.ndarray, margin_rad: float = 0.0) -> bool:
        return bool(np.all(q >= self.q_min + margin_rad) and np.all(q <= self.q_max - margin_rad))

    def limit_violation(self, q: np.ndarray, margin_rad: float = 0.0) -> str | None:
        """A reason naming the first joint outside its limits (with margin), or None."""
        for j in range(self.n_joints):
            lo, hi = self.q_min[j] + margin_rad, self.q_max[j] - margin_rad
            if not lo <= q[j] <= hi:
                return (f"joint A{j + 1} at {np.degrees(q[j]):.2f} deg is outside "
                        f"[{np.degrees(lo):.2f}, {np.degrees(hi):.2f}] deg")
        return None
