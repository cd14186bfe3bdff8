"""The interfaces of the 1 kHz robot loop (ros2_control's shape): read state → controllers → write.

Each FRI cycle the loop decodes the controller's monitoring message into a `MonitoringSample`, starts
the `JointCommand` from the position to hold, lets every `Controller` of its chain update the command
in order (a trajectory first, then e.g. a force controller, the safety supervisor last), limits the
step and sends it. Controllers are told when commanding becomes active and when it ends, so that
none of them ever resumes a stale plan. After the command is on the wire, `Estimator`s (kinematics,
probe force: read by controllers in the next cycle) and then `Observer`s (state publishing) run.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from spinemotion.drivers.kuka.protocol import N_JOINTS, ClientCommandMode, MonitoringSample


@dataclass(slots=True)
class JointCommand:
    """What the loop sends this cycle; controllers edit it in place (SI: rad, Nm, N)."""

    q: np.ndarray = field(default_factory=lambda: np.zeros(N_JOINTS))
    torque: np.ndarray | None = None       # TORQUE command mode only
    wrench: np.ndarray | None = None       # WRENCH command mode only (Fx, Fy, Fz, Mx, My, Mz)
    mode: int = ClientCommandMode.JOINT_POSITION
    source: str = "hold"                   # the controller that set q last, for state messages


class Controller(Protocol):
    """One stage of the loop's chain. Must not block, allocate heavily or take locks others hold long."""

    name: str

    def on_activate(self, state: MonitoringSample, command: JointCommand) -> None:
        """Commanding became active; `command.q` holds the position to start from."""
        ...

    def update(self, state: MonitoringSample, command: JointCommand, period_s: float) -> None:
        """Edits `command` for this cycle; raise SafetyTrip to stop commanding motion and hold."""
        ...

    def on_deactivate(self, reason: str) -> None:
        """Commanding ended (session change, trip, fault): drop any plan in progress."""
        ...


Observer = Callable[[MonitoringSample, JointCommand], None]
Estimator = Callable[[MonitoringSample, float], None]  # (state, period_s), after each send


class HoldController:
    """Keeps the command where it is; the plain first stage of a chain, and a test helper."""

    name = "hold"

    def on_activate(self, state: MonitoringSample, command: JointCommand) -> None:
        pass

    def update(self, state: MonitoringSample, command: JointCommand, period_s: float) -> None:
        pass

    def on_deactivate(self, reason: str) -> None:
        pass
