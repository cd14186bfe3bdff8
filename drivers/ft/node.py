"""`spinemotion node ft`: the CAN force/torque sensor publishing every sample on `ft/wrench`, and
serving `ft/cmd/tare` (the sensor takes the present load as zero). Samples the sensor flags
(overload, gauge fault) are published with `valid=false` and their status byte, never as good."""

from __future__ import annotations

import logging
import threading

from spinemotion.config import RigConfig
from spinemotion.drivers.device_node import Backoff, node_args
from spinemotion.drivers.ft.base import ForceTorqueSensor, WrenchSample
from spinemotion.drivers.ft.opener import open_ft_sensor
from spinemotion.errors import CommandRejected, SpinemotionError
from spinemotion.msgs import CommandReply, SimpleRequest, Vector3, Wrench

log = logging.getLogger(__name__)

READ_TIMEOUT_S = 0.1
TARE_WAIT_S = 2.0


def wrench_message(sample: WrenchSample, frame_id: str) -> Wrench:
    f, t = sample.force, sample.torque
    return Wrench(stamp_ns=sample.stamp_ns, device_counter=sample.sequence, frame_id=frame_id,
                  force=Vector3(x=f[0], y=f[1], z=f[2]), torque=Vector3(x=t[0], y=t[1], z=t[2]),
                  status=sample.status, valid=sample.valid)


class _TareRequests:
    """Tare asked over the bus, done by the loop that owns the sensor (CAN is not thread-safe)."""

    def __init__(self) -> None:
        self.pending = threading.Event()
        self.done = threading.Event()
        self.error: str | None = None

    def ask(self, request: SimpleRequest) -> CommandReply:
        import time

        self.done.clear()
        self.pending.set()
        if not self.done.wait(TARE_WAIT_S):
            raise CommandRejected("tare", "the sensor loop did not answer (sensor not open?)")
        if self.error:
            raise CommandRejected("tare", self.error)
        return CommandReply(stamp_ns=time.time_ns(), accepted=True, done=True)

    def serve(self, sensor: ForceTorqueSensor) -> None:
        if not self.pending.is_set():
            return
        self.pending.clear()
        try:
            sensor.tare()
            self.error = None
        except SpinemotionError as err:
            self.error = str(err)
        self.done.set()


def run(config: RigConfig, name: str, stop: threading.Event) -> None:
    from spinemotion.node import NodeRuntime

    tare_on_start = bool(node_args(config, name).get("tare_on_start", True))
    state: dict[str, ForceTorqueSensor | None] = {"sensor": None}
    tares = _TareRequests()

    def counters() -> dict[str, int]:
        sensor = state["sensor"]
        return {f"ft_{k}": v for k, v in sensor.counters.as_dict().items()} if sensor else {}

    with NodeRuntime(config, name, counters) as runtime:
        publisher = runtime.bus.publisher("wrench", Wrench)
        runtime.bus.serve("tare", SimpleRequest, CommandReply, tares.ask)
        backoff = Backoff()
        while not stop.is_set():
            sensor = state["sensor"]
            if sensor is None:
                try:
                    sensor = state["sensor"] = open_ft_sensor(config.ft)
                    if tare_on_start:
                        sensor.tare()
                    backoff.reset()
                except SpinemotionError as err:
                    runtime.status, runtime.message = "error", str(err)
                    log.warning("%s: %s", name, err)
                    if state["sensor"] is not None:
                        state["sensor"].shutdown()
                        state["sensor"] = None
                    stop.wait(backoff.next_delay())
                continue
            tares.serve(sensor)
            try:
                sample = sensor.read(READ_TIMEOUT_S)
            except SpinemotionError as err:
                runtime.status, runtime.message = "degraded", str(err)
                log.warning("%s: %s", name, err)
                continue
            publisher.put(wrench_message(sample, sensor.frame_id))
            runtime.status = "ok" if sample.valid else "degraded"
            runtime.message = "" if sample.valid else f"sensor status {sample.status:#04x}"
        if state["sensor"] is not None:
            state["sensor"].shutdown()
