"""Fault injection of the FRI emulator: what a bad network or a stopping controller does to the link.

All draws come from one seeded generator, so a failing test replays. Parameters may be changed while
the emulator runs (plain attribute writes; the loop reads them once per cycle).
"""

from __future__ import annotations

import time
from collections import deque
from dataclasses import dataclass

import numpy as np


@dataclass
class FriFaults:
    monitor_loss: float = 0.0      # fraction of monitoring messages never sent
    command_loss: float = 0.0      # fraction of client commands dropped on arrival
    delay_s: float = 0.0           # added one-way delay of monitoring messages (and of commands)
    duplicate: float = 0.0         # fraction of monitoring messages sent twice
    reorder: float = 0.0           # fraction held back and sent after the next one
    corrupt: float = 0.0           # fraction with damaged bytes
    silence_until_ns: int = 0      # no monitoring message before this monotonic time

    def set_loss(self, fraction: float) -> None:
        """Drops `fraction` of the packets in each direction."""
        self.monitor_loss = self.command_loss = fraction

    def silence(self, duration_s: float) -> None:
        """From now on, send nothing for `duration_s` (a cable pulled, a switch rebooting)."""
        self.silence_until_ns = time.monotonic_ns() + int(duration_s * 1e9)


class FaultyLink:
    """Applies FriFaults to outgoing monitoring messages: returns what to put on the wire now."""

    def __init__(self, faults: FriFaults, seed: int = 0) -> None:
        self.faults = faults
        self.rng = np.random.default_rng(seed)
        self._held: bytes | None = None
        self._delayed: deque[tuple[int, bytes]] = deque()
        self.counts = {"dropped": 0, "duplicated": 0, "reordered": 0, "corrupted": 0, "silenced": 0,
                       "commands_dropped": 0}

    def outgoing(self, data: bytes, now_ns: int) -> list[bytes]:
        f = self.faults
        if now_ns < f.silence_until_ns:
            self.counts["silenced"] += 1
            return []
        if f.monitor_loss and self.rng.random() < f.monitor_loss:
            self.counts["dropped"] += 1
            return []
        if f.corrupt and self.rng.random() < f.corrupt:
            data = self._damage(data)
            self.counts["corrupted"] += 1
        out = [data]
        if f.duplicate and self.rng.random() < f.duplicate:
            out.append(data)
            self.counts["duplicated"] += 1
        if self._held is not None:
            out.append(self._held)
            self._held = None
        elif f.reorder and self.rng.random() < f.reorder:
            self._held = out.pop(0)
            self.counts["reordered"] += 1
        if f.delay_s > 0:
            due = now_ns + int(f.delay_s * 1e9)
            self._delayed.extend((due, d) for d in out)
            out = []
        return out

    def due(self, now_ns: int) -> list[bytes]:
        """Delayed messages whose time has come."""
        out = []
        while self._delayed and self._delayed[0][0] <= now_ns:
            out.append(self._delayed.popleft()[1])
        return out

    def drop_command(self) -> bool:
        f = self.faults
        if f.command_loss and self.rng.random() < f.command_loss:
            self.counts["commands_dropped"] += 1
            return True
        return False

    def _damage(self, data: bytes) -> bytes:
        buf = bytearray(data)
        if self.rng.random() < 0.5:  # truncated datagram
            return bytes(buf[: int(self.rng.integers(1, max(2, len(buf) - 1)))])
        for i in self.rng.integers(0, len(buf), size=3):  # flipped bytes
            buf[i] ^= 0xFF
        return bytes(buf)
