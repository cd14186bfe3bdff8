"""`open_tracker(config)`: the NDI tracker a `tracker` config section names (serial path or socket://)."""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Any

from spinemotion.drivers.tracker.ndi import NdiTracker, ToolSpec

if TYPE_CHECKING:
    from spinemotion.config import TrackerConfig


def open_tracker(config: TrackerConfig, base_dir: Path | None = None, **options: Any) -> NdiTracker:
    """`options` (from the node's args): reply_format ("bx"/"tx"), timeout_s, latency_s, max_failures.
    Relative `rom_file` paths are taken from `base_dir` (the config file's folder)."""
    tools = [ToolSpec(t.name, t.port_handle, _resolve(t.rom_file, base_dir)) for t in config.tools]
    return NdiTracker(config.url, tools, baud=config.baud, **options)


def _resolve(path: Path | None, base_dir: Path | None) -> Path | None:
    if path is None or base_dir is None or Path(path).is_absolute():
        return path
    return Path(base_dir) / path
