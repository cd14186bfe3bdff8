"""`open_ft_sensor(config)`: the F/T sensor on the python-can interface the config names.

socketcan on a rig (`channel: can0`), socketcand across processes (the emulator, or a remote CAN
box), `virtual` inside one process. `udp_multicast` is refused: the rig is loopback unicast only.
"""

from __future__ import annotations

import socket
from typing import TYPE_CHECKING

from spinemotion.drivers.ft.can_sensor import CanFtSensor
from spinemotion.errors import ConfigError, DeviceUnavailableError

if TYPE_CHECKING:
    import can

    from spinemotion.config import FtConfig

REFUSED_INTERFACES = {"udp_multicast"}


def can_bus_factory(interface: str, channel: str, host: str = "127.0.0.1", port: int = 29536):
    """A function opening the python-can bus; it is called again on every reconnect."""
    if interface in REFUSED_INTERFACES:
        raise ConfigError(f"ft.interface {interface!r} is not allowed (no multicast on the rig)")

    def open_bus() -> can.BusABC:
        import can

        if interface == "socketcand":
            _probe(host, port)  # python-can retries a refused connect for 10 s in a busy loop
            return can.Bus(interface="socketcand", channel=channel, host=host, port=port, tcp_tune=True)
        return can.Bus(interface=interface, channel=channel)

    return open_bus


def _probe(host: str, port: int, timeout_s: float = 1.0) -> None:
    try:
        with socket.create_connection((host, port), timeout=timeout_s):
            pass
    except OSError as err:
        raise DeviceUnavailableError(f"F/T sensor: no socketcand at {host}:{port}: {err}") from err


def open_ft_sensor(config: FtConfig) -> CanFtSensor:
    return CanFtSensor(
        can_bus_factory(config.interface, config.channel, config.host, config.port),
        node_id=config.node_id,
        counts_per_newton=config.counts_per_newton,
        counts_per_newton_metre=config.counts_per_newton_metre,
        rate_hz=config.rate_hz,
    )
