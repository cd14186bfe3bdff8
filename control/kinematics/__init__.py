"""LBR iiwa 14 R820 kinematics: the project's URDF, Pinocchio FK and Jacobians, DLS IK, probe force."""

from spinemotion.control.kinematics.force import (
    ForceEstimatorConfig,
    ProbeForceEstimator,
    wrench_from_joint_torques,
)
from spinemotion.control.kinematics.ik import IkConfig, IkResult, solve_ik
from spinemotion.control.kinematics.model import FLANGE, PROBE, LbrModel, default_T_F_probe, default_urdf_path

__all__ = [
    "FLANGE",
    "PROBE",
    "ForceEstimatorConfig",
    "IkConfig",
    "IkResult",
    "LbrModel",
    "ProbeForceEstimator",
    "default_T_F_probe",
    "default_urdf_path",
    "solve_ik",
    "wrench_from_joint_torques",
]
