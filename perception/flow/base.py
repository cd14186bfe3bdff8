"""The optical-flow interface: two grey frames in, dense in-plane motion out (pixels)."""

from __future__ import annotations

from typing import Protocol

import numpy as np

from spinemotion.errors import ProtocolError


class FlowEstimator(Protocol):
    method: str

    def flow(self, previous: np.ndarray, current: np.ndarray) -> np.ndarray:
        """(H, W, 2) float32: where each pixel of `previous` moved to in `current` (dx, dy in pixels)."""
        ...


def check_pair(previous: np.ndarray, current: np.ndarray) -> None:
    if previous.shape != current.shape or previous.ndim != 2:
        raise ProtocolError(
            f"flow needs two grey frames of one size, got {previous.shape} and {current.shape}"
        )
    if previous.dtype != np.uint8 or current.dtype != np.uint8:
        raise ProtocolError(f"flow needs uint8 frames, got {previous.dtype} and {current.dtype}")
