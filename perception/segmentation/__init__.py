"""Bone segmentation of B-mode frames: ONNX U-Net, classical fallback, vertebra labelling."""

from __future__ import annotations

from typing import TYPE_CHECKING

from spinemotion.perception.segmentation.base import BoneSegmentation, Segmenter
from spinemotion.perception.segmentation.classical import ClassicalParams, ClassicalSegmenter
from spinemotion.perception.segmentation.labelling import UNASSIGNED, VertebraLabeller, unlabelled

if TYPE_CHECKING:
    from spinemotion.config import PerceptionConfig

__all__ = [
    "UNASSIGNED",
    "BoneSegmentation",
    "ClassicalParams",
    "ClassicalSegmenter",
    "Segmenter",
    "VertebraLabeller",
    "get_segmenter",
    "unlabelled",
]


def get_segmenter(config: PerceptionConfig, method: str | None = None) -> Segmenter:
    """The segmenter the config names ("unet" or "classical"); ONNX Runtime loads only for the U-Net."""
    method = method or config.segmenter
    if method == "classical":
        return ClassicalSegmenter()
    if method == "unet":
        from spinemotion.perception.segmentation.unet import UNetSegmenter

        return UNetSegmenter(config.unet_model, threshold=config.bone_threshold, threads=config.threads)
    raise ValueError(f"unknown segmenter {method!r}; expected 'unet' or 'classical'")
