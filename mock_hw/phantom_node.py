"""`mock_phantom`: the emulated phantom's bend, shared with every emulator on `sim/phantom`.

The phantom itself is deterministic given (anatomy, seed), so every emulator rebuilds the same one;
what changes over a session is the bend, which this node owns: it publishes the current direction
and fraction at 50 Hz and takes `sim/cmd/bend` queries — reach a bend over some seconds, or swing
back and forth — as the operator's hands do on the real phantom.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from dataclasses import dataclass

from spinemotion.config import BEND_DIRECTIONS, RigConfig
from spinemotion.errors import CommandRejected
from spinemotion.msgs import CommandReply, SimBendRequest, SimPhantomState

log = logging.getLogger(__name__)

PUBLISH_HZ = 50.0


@dataclass
class BendMotion:
    """The bend as a function of time: a ramp from one fraction to another, or an oscillation."""

    direction: str = "neutral"
    start_fraction: float = 0.0
    target_fraction: float = 0.0
    start_s: float = 0.0
    duration_s: float = 0.0
    oscillate: bool = False
    period_s: float = 8.0

    def fraction_at(self, t_s: float) -> float:
        tau = max(0.0, t_s - self.start_s)
        if self.oscillate:  # 0 → target → 0, smoothly, every period
            return self.target_fraction * 0.5 * (1.0 - math.cos(2.0 * math.pi * tau / self.period_s))
        if self.duration_s <= 0.0 or tau >= self.duration_s:
            return self.target_fraction
        # smooth-step: no jerk at either end, as a hand moves the phantom
        u = tau / self.duration_s
        blend = u * u * (3.0 - 2.0 * u)
        return self.start_fraction + (self.target_fraction - self.start_fraction) * blend


class PhantomEmulator:
    """Holds the bend motion; thread-safe for the publisher loop and the command handler."""

    def __init__(self, anatomy: str, seed: int, clock=time.monotonic) -> None:
        self.anatomy = anatomy
        self.seed = seed
        self._clock = clock
        self._t0 = clock()
        self._motion = BendMotion()
        self._lock = threading.Lock()

    def now_s(self) -> float:
        return self._clock() - self._t0

    def state(self) -> SimPhantomState:
        t = self.now_s()
        with self._lock:
            motion = self._motion
        return SimPhantomState(stamp_ns=time.time_ns(), anatomy=self.anatomy, seed=self.seed,
                               direction=motion.direction, fraction=motion.fraction_at(t), time_s=t)

    def bend(self, request: SimBendRequest) -> CommandReply:
        direction = request.direction or "neutral"
        if direction != "neutral" and direction not in BEND_DIRECTIONS:
            raise CommandRejected("bend", f"unknown direction {direction!r}; expected neutral or one of "
                                          f"{list(BEND_DIRECTIONS)}")
        if not -1.0 <= request.fraction <= 1.0:
            raise CommandRejected("bend", f"fraction {request.fraction} outside [-1, 1]")
        if request.oscillate and request.period_s <= 0:
            raise CommandRejected("bend", "an oscillation needs period_s > 0")
        t = self.now_s()
        with self._lock:
            current = self._motion.fraction_at(t)
            if direction not in ("neutral", self._motion.direction) and abs(current) > 1e-9:
                raise CommandRejected("bend", f"the phantom is bent {current:+.2f} {self._motion.direction}; "
                                              "bring it to neutral first")
            self._motion = BendMotion(
                direction=direction if direction != "neutral" else self._motion.direction,
                start_fraction=current, target_fraction=0.0 if direction == "neutral" else request.fraction,
                start_s=t, duration_s=max(0.0, request.duration_s),
                oscillate=request.oscillate, period_s=request.period_s or 8.0,
            )
        log.info("phantom: %s to %+.2f over %.1f s%s", direction, request.fraction, request.duration_s,
                 " (oscillating)" if request.oscillate else "")
        return CommandReply(stamp_ns=time.time_ns(), accepted=True, done=request.duration_s <= 0)


def run(config: RigConfig, name: str, stop: threading.Event) -> None:
    from spinemotion.node import NodeRuntime

    emulator = PhantomEmulator(config.phantom.anatomy, config.phantom.seed)
    with NodeRuntime(config, name) as runtime:
        publisher = runtime.bus.publisher("phantom", SimPhantomState, node="sim")
        runtime.bus.serve("bend", SimBendRequest, CommandReply, emulator.bend, node="sim")
        runtime.status = "ok"
        period = 1.0 / PUBLISH_HZ
        while not stop.wait(period):
            publisher.put(emulator.state())
