"""The optical tracker interface every back end implements (python-can's BusABC shape).

`Tracker.read_frame()` is the template: it owns counting, the failure streak and the reconnect
policy, and calls the back end's `_read_frame_internal()`; `shutdown()` is safe twice and the
tracker is a context manager. A back end calls the base constructor last, once it is started, so a
half-built tracker never counts as open.
"""

from __future__ import annotations

import logging
from abc import abstractmethod
from dataclasses import dataclass
from enum import IntEnum

import numpy as np

from spinemotion.drivers.device import Device
from spinemotion.errors import DeviceOperationError, DeviceUnavailableError

log = logging.getLogger(__name__)


class ToolState(IntEnum):
    """Values match `spinemotion.msgs.ToolStatus`."""

    OK = 0
    MISSING = 1
    DISABLED = 2
    OUT_OF_VOLUME = 3
    PARTIALLY_OUT_OF_VOLUME = 4


@dataclass
class ToolPose:
    """One configured tool in one frame. `T_O_T` is None whenever the tracker reported no pose:
    a missing tool never carries a stale pose."""

    name: str
    handle: str
    state: ToolState
    T_O_T: np.ndarray | None
    rms_error: float            # m
    port_status: int


@dataclass
class TrackerFrame:
    stamp_ns: int               # host clock at the request, minus the configured latency
    frame_number: int           # the tracker's own camera frame counter
    tools: list[ToolPose]
    system_status: int
    is_new: bool = True         # False when the tracker returned the same camera frame again

    def tool(self, name: str) -> ToolPose:
        for tool in self.tools:
            if tool.name == name:
                return tool
        raise KeyError(f"no tool named {name!r} in this frame ({[t.name for t in self.tools]})")


@dataclass
class TrackerCounters:
    frames: int = 0
    duplicates: int = 0         # same camera frame returned again (polled faster than the camera)
    crc_errors: int = 0         # replies rejected for a bad CRC or bad framing
    timeouts: int = 0
    device_errors: int = 0      # ERRORxx replies while tracking
    reconnects: int = 0
    missing: int = 0            # tool readings flagged MISSING

    def as_dict(self) -> dict[str, int]:
        return dict(self.__dict__)


class Tracker(Device):
    """Base of every tracker back end; `max_failures` consecutive failed reads restart it."""

    def __init__(self, tool_names: list[str], max_failures: int = 3) -> None:
        self.tool_names = list(tool_names)
        self.max_failures = max_failures
        self.counters = TrackerCounters()
        self._failures = 0
        self._last_frame_number: int | None = None
        self._closed = False

    def read_frame(self) -> TrackerFrame:
        """One tracking frame. Raises the back end's DeviceOperationError (counted) on a bad reply,
        a timeout or a device error; after `max_failures` in a row it restarts the tracker first."""
        if self._closed:
            raise DeviceUnavailableError("tracker is shut down")
        if self._failures >= self.max_failures:
            self._restart()
        try:
            frame = self._read_frame_internal()
        except (DeviceOperationError, DeviceUnavailableError):
            self._failures += 1
            raise
        self._failures = 0
        frame.is_new = frame.frame_number != self._last_frame_number
        self._last_frame_number = frame.frame_number
        self.counters.frames += 1
        self.counters.duplicates += not frame.is_new
        self.counters.missing += sum(t.state == ToolState.MISSING for t in frame.tools)
        return frame

    def _restart(self) -> None:
        """Runs the start-up again; if that fails too it raises, and the next read tries again."""
        log.warning("tracker: %d failed reads in a row; restarting it", self._failures)
        self.counters.reconnects += 1
        self._last_frame_number = None
        self._reconnect()
        self._failures = 0

    @abstractmethod
    def _read_frame_internal(self) -> TrackerFrame: ...

    @abstractmethod
    def _reconnect(self) -> None:
        """Close the link and run the start-up sequence again; raise DeviceUnavailableError if it fails."""
