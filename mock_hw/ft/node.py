"""`spinemotion node mock_ft`: the F/T sensor emulator behind a socketcand server on `ft.port`.

It puts the true contact force of `sim/probe` on the bus at its rate (1 kHz until the driver sets
the event timer) as the sensor sees it (rotated
into the sensor frame, with the torque about the sensor origin). Noise, drift and drop rate come from
the node's args (FtFaults fields; default 0.02 N / 0.0005 Nm noise).
"""

from __future__ import annotations

import dataclasses
import logging
import threading

import numpy as np

from spinemotion.config import RigConfig
from spinemotion.mock_hw.device_world import BusWorld, RigTruth, WorldView
from spinemotion.mock_hw.ft.emulator import FtFaults, FtSensorModel, wrench_in_sensor
from spinemotion.mock_hw.ft.socketcand import SocketcandServer

log = logging.getLogger(__name__)

DEFAULT_FAULTS = {"noise_N": 0.02, "noise_Nm": 0.0005}


def wrench_source(world: WorldView, truth: RigTruth):
    """The true wrench in the sensor frame, computed once per probe state.

    The sensor samples at up to 1 kHz, `sim/probe` comes at 250 Hz: the wrench of a probe state is kept
    until the next one arrives (the world hands out the same object until then), which saves three
    of four transforms (a sixth of the emulator's CPU) and gives the same readings.
    """
    zero = (np.zeros(3), np.zeros(3))
    last: list = [None, zero]  # [probe state, its wrench]

    def wrench() -> tuple[np.ndarray, np.ndarray]:
        probe = world.probe_state()
        if probe is None:
            return zero
        if probe is not last[0]:
            last[1] = wrench_in_sensor(probe.T_R_F, probe.contact_force_R, truth.T_F_S, truth.probe_face_F)
            last[0] = probe
        return last[1]

    return wrench


def run(config: RigConfig, name: str, stop: threading.Event) -> None:
    from spinemotion.drivers.device_node import node_args
    from spinemotion.node import NodeRuntime

    if config.ft.interface != "socketcand":
        raise ValueError(f"mock_ft serves socketcand; ft.interface is {config.ft.interface!r}")
    args = {**DEFAULT_FAULTS, **node_args(config, name)}
    fields = {f.name for f in dataclasses.fields(FtFaults)}
    faults = FtFaults(**{k: v for k, v in args.items() if k in fields})
    counters: list = []  # filled once the model exists (it needs the runtime's bus)
    with NodeRuntime(config, name, lambda: counters[0]() if counters else {}) as runtime:
        model = FtSensorModel(wrench_source(BusWorld(runtime.bus), RigTruth()), config.ft.node_id,
                              config.ft.counts_per_newton, config.ft.counts_per_newton_metre, faults,
                              seed=config.phantom.seed)
        counters.append(model.counters.as_dict)
        with SocketcandServer(model, config.ft.port, config.ft.channel) as server:
            log.info("%s: F/T sensor emulator, socketcand on 127.0.0.1:%d", name, server.port)
            runtime.status = "ok"
            stop.wait()
