"""`spinemotion node mock_kuka`: the robot emulator as a node of the mock rig.

It serves FRI (from an ephemeral loopback port towards `robot.client_host:fri_port`, once the robot
application opens a session) and the Sunrise channel on `robot.controller_host:sunrise_port`, and
shares the true probe state on `sim/probe` (250 Hz). The gelatin contact is the phantom's surface,
built in the background (the phantom takes seconds to make); node args may instead give a flat
`plane_z` (m in R). Node args also set contact stiffness/damping, torque noise, the controller's
quality averaging (`quality_time_constant_s`) and FRI faults (`faults: {monitor_loss: 0.02, ...}`),
and the emulator's own tick (`tick_s`, default 1 ms as the controller's; `substeps` of the arm's
integration per tick, `probe_publish_every` ticks for `sim/probe`, ~250 Hz by default). The FRI send
period must be a whole number of ticks.
"""

from __future__ import annotations

import logging
import threading
import time
from typing import Any

import numpy as np

from spinemotion.config import RigConfig
from spinemotion.geometry import quat_xyzw
from spinemotion.mock_hw.kuka.world import PhantomTruth, ProbeTruth

log = logging.getLogger(__name__)


class BusWorld:
    """The robot emulator's world over Zenoh: publishes `sim/probe`, reads `sim/phantom`."""

    def __init__(self, bus: Any) -> None:
        from spinemotion.msgs import SimPhantomState, SimProbeState

        self._msg = SimProbeState()
        self._pub = bus.publisher("probe", SimProbeState, node="sim")
        self._sub = bus.latest_subscriber("sim/phantom", SimPhantomState)

    def publish_probe(self, truth: ProbeTruth) -> None:
        m = self._msg
        T = truth.T_R_F
        m.stamp_ns = truth.stamp_ns
        m.T_R_F.position.x, m.T_R_F.position.y, m.T_R_F.position.z = T[:3, 3].tolist()
        o = m.T_R_F.orientation
        o.x, o.y, o.z, o.w = quat_xyzw(T[:3, :3].tolist())
        m.contact_force.x, m.contact_force.y, m.contact_force.z = truth.contact_force_R.tolist()
        m.in_contact = truth.in_contact
        m.joint_position[:] = truth.q.tolist()
        self._pub.put(m)

    def phantom_state(self) -> PhantomTruth | None:
        msg = self._sub.latest()
        if msg is None:
            return None
        return PhantomTruth(int(msg.stamp_ns), msg.anatomy, int(msg.seed), msg.direction, float(msg.fraction),
                            float(msg.time_s))


def _attach_phantom_surface(config: RigConfig, emulator: Any, stiffness: float, damping: float) -> None:
    from spinemotion.mock_hw.kuka.contact import GelatinContact, PhantomSurface
    from spinemotion.mock_hw.phantom import phantom_from_config

    started = time.monotonic()
    surface = PhantomSurface(phantom_from_config(config.phantom))
    with emulator.lock:
        emulator.arm.contact = GelatinContact(surface, stiffness, damping)
    log.info("mock_kuka: gelatin surface of the %s phantom attached (%.1f s)", config.phantom.anatomy,
             time.monotonic() - started)


def run(config: RigConfig, name: str, stop: threading.Event) -> None:
    from spinemotion.control.kinematics import LbrModel
    from spinemotion.drivers.kuka.node import tool_transform
    from spinemotion.drivers.kuka.realtime import StallWatch, apply_realtime
    from spinemotion.mock_hw.kuka.arm import ArmParams, ImpedanceArm
    from spinemotion.mock_hw.kuka.contact import GelatinContact, PlaneSurface
    from spinemotion.mock_hw.kuka.controller import HOME_Q, QUALITY_TIME_CONSTANT_S, FriControllerEmulator
    from spinemotion.mock_hw.kuka.faults import FriFaults
    from spinemotion.mock_hw.kuka.sunrise_server import SunriseServer
    from spinemotion.node import NodeRuntime

    args = next((spec.args for spec in config.nodes if spec.name == name), {})
    rc = config.robot
    model = LbrModel(T_F_probe=tool_transform(rc.tool_xyz, rc.tool_rpy))
    stiffness = float(args.get("contact_stiffness", 2000.0))
    damping = float(args.get("contact_damping", 30.0))
    params = ArmParams(torque_noise_nm=float(args.get("torque_noise_nm", 0.03)))
    params.substeps = int(args.get("substeps", params.substeps))
    tick_s = float(args.get("tick_s", 0.001))
    probe_every = int(args.get("probe_publish_every", max(1, round(0.004 / tick_s))))  # sim/probe ~250 Hz
    arm = ImpedanceArm(model, np.array(args.get("q0", HOME_Q), dtype=float), params, seed=config.phantom.seed)
    if "plane_z" in args:
        surface = PlaneSurface(np.array([0.0, 0.0, float(args["plane_z"])]), np.array([0.0, 0.0, 1.0]))
        arm.contact = GelatinContact(surface, stiffness, damping)
    faults = FriFaults(**args.get("faults", {}))
    if rc.realtime_priority > 1:  # the other threads just below the loop (see drivers.kuka.node)
        apply_realtime(rc.realtime_priority - 1)
    with NodeRuntime(config, name, heap_trim_s=None) as runtime:  # no trims beside its loop (NodeRuntime)
        world = BusWorld(runtime.bus)
        emulator = FriControllerEmulator(
            arm, model, host=rc.controller_host, world=world, faults=faults, seed=config.phantom.seed,
            tick_s=tick_s, probe_publish_every=probe_every,
            quality_time_constant_s=float(args.get("quality_time_constant_s", QUALITY_TIME_CONSTANT_S)))
        server = SunriseServer(emulator, rc.controller_host, rc.sunrise_port).start()
        if "plane_z" not in args:
            threading.Thread(target=_attach_phantom_surface, args=(config, emulator, stiffness, damping),
                             name="phantom-surface", daemon=True).start()

        stall_watch = StallWatch(float(args["stall_dump_ms"]) * 1e-3) if "stall_dump_ms" in args else None

        def loop() -> None:
            for note in apply_realtime(rc.realtime_priority, rc.cpu_affinity):
                log.info("mock_kuka: %s", note)
            if stall_watch is not None:
                log.info("mock_kuka: a cycle stalled %.0f ms dumps every thread's stack here",
                         stall_watch.after_s * 1e3)
            emulator.run(stop, stall_watch=stall_watch)

        thread = threading.Thread(target=loop, name="fri-controller", daemon=True)
        thread.start()
        runtime.status = "ok"
        runtime.message = (f"Sunrise on {rc.controller_host}:{rc.sunrise_port}, "
                           f"FRI from port {emulator.address[1]}")
        log.info("mock_kuka: %s", runtime.message)
        try:
            stop.wait()
        finally:
            thread.join(timeout=2.0)
            server.close()
            emulator.close()
