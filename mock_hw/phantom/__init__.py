"""The simulated phantom: anatomy (meshes from files or procedural), ground-truth bending, queries."""

from spinemotion.mock_hw.phantom.anatomy import Anatomy, load_anatomy
from spinemotion.mock_hw.phantom.bending import DIRECTIONS
from spinemotion.mock_hw.phantom.phantom import (
    AIR,
    GELATIN,
    WATER,
    BendProfile,
    Phantom,
    PhantomParams,
    phantom_from_config,
)
from spinemotion.mock_hw.phantom.procedural import procedural_anatomy

__all__ = [
    "AIR",
    "DIRECTIONS",
    "GELATIN",
    "WATER",
    "Anatomy",
    "BendProfile",
    "Phantom",
    "PhantomParams",
    "load_anatomy",
    "make_anatomy",
    "phantom_from_config",
    "procedural_anatomy",
]


def make_anatomy(spec: str = "procedural", seed: int = 0) -> Anatomy:
    """`procedural` (optionally `procedural:L2-L5`) or a folder path: the config's `phantom.anatomy`."""
    if spec.startswith("procedural"):
        _, _, span = spec.partition(":")
        if span:
            from spinemotion.mock_hw.phantom.procedural import level_span

            return procedural_anatomy(level_span(span), seed=seed)
        return procedural_anatomy(seed=seed)
    return load_anatomy(spec)
