"""`open_tracker(config)`: the NDI tracker a `tracker` config section names (serial path or socket://)."""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from spinemotion.drivers.tracker.ndi import NdiTracker, ToolSpec

if TYPE_CHECKING:
    from spinemotion.config import TrackerConfig


def open_tracker(config: TrackerConfig, **options: Any) -> NdiTracker:
    """`options` (from the node's args): reply_format ("bx"/"tx"), timeout_s, latency_s, max_failures."""
    tools = [ToolSpec(t.name, t.port_handle, t.rom_file) for t in config.tools]
    return NdiTracker(config.url, tools, baud=config.baud, **options)
