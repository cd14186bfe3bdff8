"""What the three sensor nodes (`us`, `tracker`, `ft`) share: node arguments and a reopen back-off.

Each node is a ros2_control-style loop: open the device (read-only), then read -> publish until
`stop`; a device error is counted, reported in the node's health (`degraded`) and the loop goes on;
a device that cannot be opened is retried with back-off (`error` in the health meanwhile).
"""

from __future__ import annotations

from typing import Any

from spinemotion.config import RigConfig

BACKOFF_S = (0.2, 0.5, 1.0, 2.0)


def node_args(config: RigConfig, name: str) -> dict[str, Any]:
    """The `args` of node `name` in the config's node list; {} when it is not listed."""
    return next((dict(spec.args) for spec in config.nodes if spec.name == name), {})


class Backoff:
    """Delays between attempts to reopen a device: 0.2 s growing to 2 s, reset on success."""

    def __init__(self, steps: tuple[float, ...] = BACKOFF_S) -> None:
        self.steps = steps
        self.attempt = 0

    def next_delay(self) -> float:
        delay = self.steps[min(self.attempt, len(self.steps) - 1)]
        self.attempt += 1
        return delay

    def reset(self) -> None:
        self.attempt = 0
