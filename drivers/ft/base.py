"""The force/torque sensor interface every back end implements (python-can's BusABC shape).

`ForceTorqueSensor.read()` is the template: it owns the failure streak and the reconnect policy and
calls the back end's `_read_internal()`. A sensor error never becomes a silent wrong value: the
sample comes back with `valid=False` and its status bits, and the counters say what happened.
"""

from __future__ import annotations

import logging
from abc import abstractmethod
from dataclasses import dataclass

import numpy as np

from spinemotion.drivers.device import Device
from spinemotion.errors import DeviceOperationError, DeviceUnavailableError

log = logging.getLogger(__name__)


@dataclass
class WrenchSample:
    stamp_ns: int
    sequence: int               # samples since the sensor was opened, lost ones included
    counter: int                # the device's own 8-bit sample counter
    force: np.ndarray           # N, in the sensor frame
    torque: np.ndarray          # Nm, in the sensor frame
    status: int                 # the sensor's status byte
    valid: bool                 # False when the status reports overload or a gauge fault


@dataclass
class FtCounters:
    samples: int = 0
    missing: int = 0            # samples lost on the bus (counter gaps)
    invalid: int = 0            # samples flagged by the sensor (overload, gauge fault)
    malformed: int = 0          # frames of our node that did not decode
    bus_errors: int = 0         # CAN error frames
    bus_off: int = 0
    emergencies: int = 0        # EMCY messages
    timeouts: int = 0
    reconnects: int = 0

    def as_dict(self) -> dict[str, int]:
        return dict(self.__dict__)


class ForceTorqueSensor(Device):
    """Base of every F/T back end; `max_failures` failed reads in a row reopen the bus."""

    frame_id = "ft_sensor"

    def __init__(self, max_failures: int = 3) -> None:
        self.max_failures = max_failures
        self.counters = FtCounters()
        self._failures = 0
        self._closed = False

    def read(self, timeout_s: float = 0.05) -> WrenchSample:
        """The next sample; DeviceTimeoutError when none comes within `timeout_s`, the back end's
        DeviceOperationError on bus-off. Reopens the bus first after `max_failures` such errors."""
        if self._closed:
            raise DeviceUnavailableError("F/T sensor is shut down")
        if self._failures >= self.max_failures:
            log.warning("F/T sensor: %d failed reads in a row; reopening the bus", self._failures)
            self.counters.reconnects += 1
            self._reopen()
            self._failures = 0
        try:
            sample = self._read_internal(timeout_s)
        except (DeviceOperationError, DeviceUnavailableError):
            self._failures += 1
            raise
        self._failures = 0
        self.counters.samples += 1
        self.counters.invalid += not sample.valid
        return sample

    def mark_failed(self) -> None:
        """Forces a reopen at the next read (after bus-off, say)."""
        self._failures = self.max_failures

    @abstractmethod
    def _read_internal(self, timeout_s: float) -> WrenchSample: ...

    @abstractmethod
    def tare(self, timeout_s: float = 0.5) -> None:
        """Asks the sensor to take the present load as zero."""

    @abstractmethod
    def _reopen(self) -> None: ...
