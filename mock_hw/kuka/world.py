"""The robot emulator's view of the shared simulated world, behind a tiny interface.

The emulator publishes the true probe state (flange pose, contact force) for the other emulators and
the scorer, and may read the phantom's state. `LocalWorld` keeps both in process (unit tests);
`BusWorld` (in `node.py`) carries them over Zenoh on `sim/probe` and `sim/phantom`.
"""

from __future__ import annotations

import threading
from collections import deque
from dataclasses import dataclass
from typing import Protocol

import numpy as np


@dataclass
class ProbeTruth:
    stamp_ns: int
    T_R_F: np.ndarray
    contact_force_R: np.ndarray   # N, applied by the gelatin on the probe
    in_contact: bool
    q: np.ndarray


@dataclass
class PhantomTruth:
    stamp_ns: int
    anatomy: str
    seed: int
    direction: str
    fraction: float
    time_s: float


class WorldView(Protocol):
    def publish_probe(self, truth: ProbeTruth) -> None: ...

    def phantom_state(self) -> PhantomTruth | None: ...


class LocalWorld:
    """In-process world: the last probe states (bounded) and a phantom state a test may set."""

    def __init__(self, history: int = 10_000) -> None:
        self.probe_history: deque[ProbeTruth] = deque(maxlen=history)
        self.phantom: PhantomTruth | None = None
        self._lock = threading.Lock()

    def publish_probe(self, truth: ProbeTruth) -> None:
        with self._lock:
            self.probe_history.append(truth)

    def latest_probe(self) -> ProbeTruth | None:
        with self._lock:
            return self.probe_history[-1] if self.probe_history else None

    def phantom_state(self) -> PhantomTruth | None:
        return self.phantom
