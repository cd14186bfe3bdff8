"""`spinemotion node mock_tracker`: the NDI emulator on the endpoint `tracker.url` names.

A serial path (`/tmp/spinemotion-mock/ndi-tracker`) becomes a pty with that path as a symlink to
its slave; `socket://127.0.0.1:PORT` a TCP server. The tool named `probe` is the marker on the
flange (true flange pose from `sim/probe`), `reference` the marker on the phantom base; any other
configured tool is never seen. Fault parameters come from the node's args (TrackerFaults fields).
"""

from __future__ import annotations

import dataclasses
import logging
import threading
from urllib.parse import urlparse

import numpy as np

from spinemotion.config import RigConfig
from spinemotion.mock_hw.device_world import BusWorld, RigTruth, WorldView, truth_for
from spinemotion.mock_hw.tracker.emulator import Marker, NdiEmulator, TrackerFaults
from spinemotion.mock_hw.tracker.servers import PtyServer, TcpServer

log = logging.getLogger(__name__)


def markers_for(config: RigConfig, world: WorldView, truth: RigTruth,
                placed: threading.Event | None = None) -> list[Marker]:
    """The probe marker follows the flange; the reference marker is seen once `placed` is set
    (the phantom's placement is computed in the background, so the tracker answers at once)."""

    def probe_pose() -> np.ndarray | None:
        probe = world.probe_state()
        return None if probe is None else truth.T_O_probe_marker(probe.T_R_F)

    def reference_pose() -> np.ndarray | None:
        return truth.T_O_reference_marker() if placed is None or placed.is_set() else None

    poses = {"probe": probe_pose, "reference": reference_pose}
    return [Marker(tool.name, f"{i + 1:02X}", f"SM-{tool.name.upper()}", poses.get(tool.name, lambda: None))
            for i, tool in enumerate(config.tracker.tools)]


def serve(emulator: NdiEmulator, url: str) -> PtyServer | TcpServer:
    if url.startswith("socket://"):
        parsed = urlparse(url)
        if parsed.hostname not in ("127.0.0.1", "localhost"):
            raise ValueError(f"tracker.url {url!r}: the emulator serves loopback only")
        return TcpServer(emulator, parsed.port or 8765)
    return PtyServer(emulator, link=url)


def run(config: RigConfig, name: str, stop: threading.Event) -> None:
    from spinemotion.drivers.device_node import node_args
    from spinemotion.node import NodeRuntime

    args = node_args(config, name)
    fields = {f.name for f in dataclasses.fields(TrackerFaults)}
    faults = TrackerFaults(**{k: v for k, v in args.items() if k in fields})
    truth, placed = RigTruth(), threading.Event()

    def place_phantom() -> None:
        truth.T_R_P = truth_for(config).T_R_P
        placed.set()

    threading.Thread(target=place_phantom, name="phantom-placement", daemon=True).start()
    counters: list = []  # filled once the emulator exists (it needs the runtime's bus)
    with NodeRuntime(config, name, lambda: counters[0]() if counters else {}) as runtime:
        world = BusWorld(runtime.bus)
        rate = float(args.get("camera_rate_hz", 60.0))
        markers = markers_for(config, world, truth, placed)
        emulator = NdiEmulator(markers, faults, rate, seed=config.phantom.seed)
        counters.append(emulator.counters.as_dict)
        with serve(emulator, config.tracker.url) as server:
            log.info("%s: NDI emulator on %s", name, server.url)
            runtime.status = "ok"
            stop.wait()
