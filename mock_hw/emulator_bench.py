"""`spinemotion bench emulators`: CPU time per cycle of the device emulators, in this one process.

The mock rig runs every emulator beside the pipeline on the same cores, so what an emulator burns per
cycle is taken from live tracking. Each emulator's own per-cycle work is run back to back (no sleeping,
no Zenoh, no client) and timed in CPU seconds, then scaled to the mock rig's rates: the KUKA controller
cycle at 1 kHz (FRI monitoring every 5th to a socket nobody answers, probe on the phantom's gelatin,
`sim/probe` encoded at 250 Hz), the F/T sample at the rig's `ft.rate_hz` with socketcand formatting
and a new `sim/probe` every 4 ms, the US machine's B-mode frame over the spine at 30 Hz with its screen and
JPEG. Per-process figures in a running graph (wake-ups, Zenoh, sockets) are `bench soak`'s cpu_percent.
"""

from __future__ import annotations

import os
import socket
import time
from collections.abc import Callable

import numpy as np


def cpu_us_per_call(step: Callable[[int], object], n: int) -> float:
    """CPU microseconds per call of step(i), after a short warm-up."""
    for i in range(min(50, n)):
        step(i)
    start = time.process_time()
    for i in range(n):
        step(i)
    return 1e6 * (time.process_time() - start) / n


class _EncodeOnlyBus:
    """Stands in for the bus: a publisher serialises (as Bus.publisher does), nothing is sent."""

    class _Publisher:
        def put(self, msg) -> None:
            msg.SerializeToString()

    class _Subscriber:
        """Holds what the bench hands it as the newest message."""

        def __init__(self) -> None:
            self.message = None

        def latest(self):
            return self.message

    def __init__(self) -> None:
        self.latest: dict[str, _EncodeOnlyBus._Subscriber] = {}

    def publisher(self, *args, **kwargs) -> _Publisher:
        return self._Publisher()

    def subscriber(self, *args, **kwargs) -> _Subscriber:
        return self._Subscriber()

    def latest_subscriber(self, path: str, msg_type) -> _Subscriber:
        return self.latest.setdefault(path, self._Subscriber())


def kuka_cycle(cycles: int) -> dict:
    from spinemotion.control.kinematics import PROBE, LbrModel
    from spinemotion.mock_hw.kuka.arm import ImpedanceArm
    from spinemotion.mock_hw.kuka.contact import GelatinContact, PhantomSurface
    from spinemotion.mock_hw.kuka.controller import HOME_Q, FriControllerEmulator
    from spinemotion.mock_hw.kuka.node import BusWorld
    from spinemotion.mock_hw.phantom import Phantom, make_anatomy

    model = LbrModel()
    surface = PhantomSurface(Phantom(make_anatomy("procedural", 0), seed=0))
    arm = ImpedanceArm(model, HOME_Q, seed=0)
    emulator = FriControllerEmulator(arm, model, world=BusWorld(_EncodeOnlyBus()))
    # the probe 2 mm into the gelatin where the home pose puts it: the contact model runs every tick
    p = model.fk(arm.q, PROBE)[:3, 3]
    surface.heights = surface.heights - surface.depth(p)[0] + 0.002  # (home is over the block)
    arm.contact = GelatinContact(surface)
    sink = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sink.bind(("127.0.0.1", 0))
    try:
        emulator.open_session(sink.getsockname(), send_period_ms=5)
        us = cpu_us_per_call(lambda i: emulator._cycle(), cycles)
        in_contact, sent = bool(arm.in_contact), emulator.stats.monitoring_sent
    finally:
        emulator.close()
        sink.close()
    return {"us_per_cycle": round(us, 1), "rate_hz": 1000, "core_percent": round(us * 1000 / 1e4, 1),
            "in_contact": in_contact, "monitoring_sent": sent}


def ft_sample(samples: int, config: str) -> dict:
    from spinemotion.config import load_config
    from spinemotion.geometry import to_quat
    from spinemotion.mock_hw.device_world import BusWorld, RigTruth, resting_probe
    from spinemotion.mock_hw.ft.emulator import FtFaults, FtSensorModel
    from spinemotion.mock_hw.ft.node import wrench_source
    from spinemotion.mock_hw.ft.socketcand import format_frame
    from spinemotion.msgs import SimProbeState

    truth = RigTruth()
    bus = _EncodeOnlyBus()
    world = BusWorld(bus)
    messages = []
    for k in range(64):
        probe = resting_probe(truth, 5.0 + np.sin(k / 8))
        quat, pos = to_quat(probe.T_R_F)
        m = SimProbeState(stamp_ns=k, in_contact=True)
        m.T_R_F.position.x, m.T_R_F.position.y, m.T_R_F.position.z = pos.tolist()
        o = m.T_R_F.orientation
        o.x, o.y, o.z, o.w = quat.tolist()
        m.contact_force.z = float(probe.contact_force_R[2])
        messages.append(m)
    model = FtSensorModel(wrench_source(world, truth), faults=FtFaults(noise_N=0.02, noise_Nm=0.0005))
    model.operational = True

    rate_hz = load_config(config).ft.rate_hz
    per_probe = max(1, round(rate_hz / 250))  # sim/probe comes at 250 Hz

    def step(i: int) -> bytes:
        if i % per_probe == 0:
            bus.latest["sim/probe"].message = messages[(i // per_probe) % len(messages)]  # a new one arrived
        stamp = time.time()
        return b"".join(format_frame(f, stamp) for f in model.tick(1.0 / rate_hz))

    us = cpu_us_per_call(step, samples)
    return {"us_per_sample": round(us, 1), "rate_hz": rate_hz, "core_percent": round(us * rate_hz / 1e4, 1)}


def us_frame(frames: int, config: str) -> dict:
    from spinemotion.config import load_config
    from spinemotion.geometry import inv
    from spinemotion.mock_hw.bmode import probe_pose
    from spinemotion.mock_hw.device_world import PhantomTruth, ProbeTruth, RigTruth
    from spinemotion.mock_hw.us.emulator import Screen
    from spinemotion.mock_hw.us.image_source import BModeSource
    from spinemotion.mock_hw.us.servers import encode_jpeg

    us = load_config(config).us
    truth = RigTruth()
    size = (us.roi[2], us.roi[3]) if us.roi else (256, 256)
    source = BModeSource(truth, "procedural", 0, tuple(us.spacing), size)
    screen = Screen((640, 480), tuple(us.roi)) if us.roi else Screen()
    ph = source.phantom
    z = np.linspace(ph.body_centres_P[ph.levels[1]][2], ph.body_centres_P[ph.levels[-2]][2], 16)
    probes = [ProbeTruth(0, ph.T_R_P @ probe_pose(ph, float(zi)) @ inv(truth.T_F_U), np.zeros(3), True)
              for zi in z]

    def step(i: int) -> bytes:
        bend = PhantomTruth(0, "procedural", 0, "left_lateral", 0.5 + 0.4 * np.sin(i / 10), i / 30)
        return encode_jpeg(screen.compose(source.render(probes[i % len(probes)], bend)))

    us_per_frame = cpu_us_per_call(step, frames)
    return {"ms_per_frame": round(us_per_frame / 1e3, 2), "rate_hz": us.expected_rate_hz,
            "core_percent": round(us_per_frame * us.expected_rate_hz / 1e4, 1)}


def run_bench(cycles: int = 5000, frames: int = 60, config: str = "configs/mock.yaml") -> dict:
    """Each emulator's CPU per cycle and its share of one core at the mock rig's rates (`config`)."""
    result = {"kuka_controller_cycle": kuka_cycle(cycles), "ft_sample": ft_sample(cycles, config),
              "us_frame": us_frame(frames, config)}
    result["core_percent_total"] = round(sum(r["core_percent"] for r in result.values()), 1)
    result["load_average"] = list(os.getloadavg())
    return result
