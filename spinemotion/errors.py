"""The project's small error tree (python-can's shape): every device and stage raises these.

Library code raises; only the CLI prints and exits. A wrapped vendor or OS error stays reachable
as `__cause__` (raise ... from err).
"""

from __future__ import annotations


class SpinemotionError(Exception):
    """Base of every error the project raises on purpose."""


class ConfigError(SpinemotionError, ValueError):
    """A config or calibration file is missing, malformed or out of range (names file and field)."""


class DeviceUnavailableError(SpinemotionError):
    """A device or endpoint cannot be reached (no such port, connection refused, no reply at start)."""


class DeviceInitError(SpinemotionError):
    """A device answered but its start-up sequence failed."""


class DeviceOperationError(SpinemotionError):
    """A device reported an error, or sent something we cannot accept, while running."""


class DeviceTimeoutError(DeviceOperationError, TimeoutError):
    """A device or a peer did not answer in time."""


class ProtocolError(DeviceOperationError):
    """Bytes on the wire that do not follow the protocol (bad CRC, bad length, unknown field)."""


class BusError(SpinemotionError):
    """A Zenoh key, payload or query that cannot be used."""


class CommandRejected(SpinemotionError):
    """A command reached its node but was refused (limits, state); `reason` says why."""

    def __init__(self, verb: str, reason: str) -> None:
        super().__init__(f"{verb} rejected: {reason}")
        self.verb = verb
        self.reason = reason


class SafetyTrip(SpinemotionError):
    """The safety supervisor stopped motion; `reason` names the limit that tripped."""

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason
