"""Optical flow between ultrasound frames (RAFT via ONNX Runtime, OpenCV DIS) and the L1 tracker."""

from __future__ import annotations

from typing import TYPE_CHECKING

from spinemotion.perception.flow.base import FlowEstimator
from spinemotion.perception.flow.dis import DisFlow
from spinemotion.perception.flow.tracker import DisplacementTracker, TrackStep, region_displacement

if TYPE_CHECKING:
    from spinemotion.config import PerceptionConfig

__all__ = ["DisFlow", "DisplacementTracker", "FlowEstimator", "TrackStep", "get_flow", "region_displacement"]


def get_flow(config: PerceptionConfig, method: str | None = None) -> FlowEstimator:
    """The flow estimator the config names ("raft" or "dis")."""
    method = method or config.flow
    if method == "dis":
        return DisFlow(config.dis_preset, config.dis_patch_stride)
    if method == "raft":
        from spinemotion.perception.flow.raft import RaftFlow

        return RaftFlow(config.raft_model, threads=config.threads)
    raise ValueError(f"unknown flow method {method!r}; expected 'raft' or 'dis'")
