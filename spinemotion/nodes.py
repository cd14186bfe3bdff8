"""The node table: node name → entry point "module:function", imported only when that node runs.

An entry point has the signature `run(config: RigConfig, name: str, stop: threading.Event) -> None`
and returns when `stop` is set. `spinemotion node NAME --config FILE` runs one; `spinemotion up`
runs the graph a config lists. Emulators (`mock_*`) live in mock_hw; the launcher is the one part
of the product that may start them.
"""

from __future__ import annotations

import importlib
import threading
from collections.abc import Callable

from spinemotion.config import RigConfig
from spinemotion.errors import ConfigError

NodeMain = Callable[[RigConfig, str, threading.Event], None]

NODES: dict[str, str] = {
    "recorder": "spinemotion.recording:run_node",
    "perception": "spinemotion.perception.node:run",
    "fusion": "spinemotion.fusion.node:run",
    "foxglove": "spinemotion.foxglove_bridge:run_node",
    "mock_phantom": "spinemotion.mock_hw.phantom_node:run",
    "us": "spinemotion.drivers.us.node:run",
    "tracker": "spinemotion.drivers.tracker.node:run",
    "ft": "spinemotion.drivers.ft.node:run",
    "mock_us": "spinemotion.mock_hw.us.node:run",
    "mock_tracker": "spinemotion.mock_hw.tracker.node:run",
    "mock_ft": "spinemotion.mock_hw.ft.node:run",
    "robot": "spinemotion.drivers.kuka.node:run",
    "mock_kuka": "spinemotion.mock_hw.kuka.node:run",
    "scan": "spinemotion.control.protocol:run_node",
}


def node_entry(name: str) -> NodeMain:
    """The entry point of a node; ConfigError for a name no layer provides."""
    try:
        target = NODES[name]
    except KeyError:
        raise ConfigError(f"unknown node {name!r}; known nodes: {', '.join(sorted(NODES))}") from None
    module_name, _, function = target.partition(":")
    return getattr(importlib.import_module(module_name), function)
