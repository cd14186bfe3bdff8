"""`spinemotion node mock_us`: the emulated US machine, MJPEG on the port of `us.url` (when it is an
http URL on loopback) and OpenIGTLink on `igtl_port` (default 18944, or the port of an igtl:// url).

Frames come from the B-mode simulator when `mock_hw.bmode` is there (`source: bmode`, the default),
else from the plane stand-in (`source: plane`). The screen is `screen_size` (default 640x480) with
the image at `us.roi` when a ROI is configured. Fault parameters: UsFaults fields in the node's args;
`catch_up_s` (default 1 s) is how far behind its frame clock a starved host may leave the render before
it skips frames rather than render the ones it owes back to back.
"""

from __future__ import annotations

import dataclasses
import logging
import threading
from urllib.parse import urlparse

from spinemotion.config import RigConfig
from spinemotion.mock_hw.device_world import BusWorld, RigTruth, image_frame_in_flange, truth_for
from spinemotion.mock_hw.us.emulator import CATCH_UP_S, Screen, UsEmulator, UsFaults
from spinemotion.mock_hw.us.image_source import ImageSource, PlaneSource
from spinemotion.mock_hw.us.servers import IgtlServer, MjpegServer

log = logging.getLogger(__name__)


def image_source(config: RigConfig, truth: RigTruth, kind: str) -> ImageSource:
    """The B-mode image is as large as the configured ROI (256 x 256 without one)."""
    width, height = (config.us.roi[2], config.us.roi[3]) if config.us.roi else (256, 256)
    spacing = tuple(config.us.spacing)
    if kind == "bmode":
        try:
            from spinemotion.mock_hw.us.image_source import BModeSource

            return BModeSource(truth, config.phantom.anatomy, config.phantom.seed, spacing, (width, height))
        except ImportError as err:
            log.warning("B-mode simulator unavailable (%s); using the plane stand-in", err)
    truth.T_F_U = image_frame_in_flange(width * spacing[0])
    return PlaneSource(truth, width, height, spacing, seed=config.phantom.seed)


def ports(config: RigConfig, args: dict) -> tuple[int | None, int]:
    url = urlparse(config.us.url)
    if url.hostname not in (None, "127.0.0.1", "localhost"):
        raise ValueError(f"us.url {config.us.url!r}: the emulator serves loopback only")
    http_port = url.port or 80 if url.scheme == "http" else None
    igtl_port = url.port or 18944 if url.scheme == "igtl" else int(args.get("igtl_port", 18944))
    return http_port, igtl_port


def run(config: RigConfig, name: str, stop: threading.Event) -> None:
    from spinemotion.drivers.device_node import node_args
    from spinemotion.node import NodeRuntime

    args = node_args(config, name)
    fields = {f.name for f in dataclasses.fields(UsFaults)}
    faults = UsFaults(**{k: v for k, v in args.items() if k in fields})
    kind = str(args.get("source", "bmode"))
    truth = truth_for(config) if kind == "bmode" else RigTruth()  # the plane needs no phantom
    source = image_source(config, truth, kind)
    roi = tuple(config.us.roi) if config.us.roi else None
    screen = Screen(tuple(args.get("screen_size", (640, 480))), roi) if roi else Screen()
    http_port, igtl_port = ports(config, args)
    counters: list = []  # filled once the emulator exists (it needs the runtime's bus)
    with NodeRuntime(config, name, lambda: counters[0]() if counters else {}) as runtime:
        rate = float(args.get("rate_hz", config.us.expected_rate_hz))
        emulator = UsEmulator(BusWorld(runtime.bus), source, rate, screen, faults,
                              stamp_strip=bool(args.get("stamp_strip", False)),
                              catch_up_s=float(args.get("catch_up_s", CATCH_UP_S))).start()
        servers = [IgtlServer(emulator, igtl_port).start()]
        if http_port is not None:
            servers.append(MjpegServer(emulator, http_port).start())
        counters.append(lambda: {"rendered": emulator.rendered, "sent": emulator.sent,
                                 "dropped": emulator.dropped, "clock_skipped": emulator.clock_skipped,
                                 "client_skipped": emulator.hub.client_skipped})
        log.info("%s: US emulator at %.0f Hz: %s", name, emulator.rate_hz, ", ".join(s.url for s in servers))
        runtime.status = "ok"
        stop.wait()
        for server in servers:
            server.stop()
        emulator.stop()
