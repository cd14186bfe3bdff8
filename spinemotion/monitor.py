"""`spinemotion monitor`: a read-only live dashboard of a rig over Zenoh.

It only subscribes (streams, health, liveliness); it has no code path that publishes or queries,
and under the remote Zenoh config (configs/zenoh-remote.json5) the router's access control refuses
a monitor's put or query on `…/robot/cmd/**` as well. Works against a running rig and against
`spinemotion replay`.
"""

from __future__ import annotations

import math
import time
from collections import deque
from dataclasses import dataclass, field

from rich.console import Group
from rich.panel import Panel
from rich.table import Table

from spinemotion.bus import Bus
from spinemotion.msgs import (
    BendState,
    FriQuality,
    FriSessionState,
    NodeHealth,
    RobotState,
    ScanState,
    ToolStatus,
    TrackerTools,
    UsFrame,
    VertebraPoses,
    Wrench,
)

STALE_S = 2.0


class RateMeter:
    """Messages per second over a sliding window of arrival times."""

    def __init__(self, window_s: float = 2.0) -> None:
        self.window_s = window_s
        self._times: deque[float] = deque()

    def tick(self, now: float | None = None) -> None:
        self._times.append(time.monotonic() if now is None else now)

    def rate(self, now: float | None = None) -> float:
        now = time.monotonic() if now is None else now
        while self._times and now - self._times[0] > self.window_s:
            self._times.popleft()
        return len(self._times) / self.window_s


@dataclass
class MonitorModel:
    """The latest of every stream a monitor shows; filled from bus callbacks, read by `render`."""

    alive: set[str] = field(default_factory=set)
    health: dict[str, NodeHealth] = field(default_factory=dict)
    robot: RobotState | None = None
    wrench: Wrench | None = None
    tools: TrackerTools | None = None
    frame: UsFrame | None = None
    frames_dropped: int = 0
    scan: ScanState | None = None
    bend: BendState | None = None
    vertebrae: VertebraPoses | None = None
    warnings: deque[str] = field(default_factory=lambda: deque(maxlen=8))
    rates: dict[str, RateMeter] = field(default_factory=dict)
    seen: dict[str, float] = field(default_factory=dict)

    def _mark(self, stream: str) -> None:
        self.rates.setdefault(stream, RateMeter()).tick()
        self.seen[stream] = time.monotonic()

    def on_robot(self, msg: RobotState) -> None:
        self.robot = msg
        self._mark("robot/state")

    def on_wrench(self, msg: Wrench) -> None:
        self.wrench = msg
        self._mark("ft/wrench")

    def on_tools(self, msg: TrackerTools) -> None:
        self.tools = msg
        self._mark("tracker/tools")

    def on_frame(self, msg: UsFrame) -> None:
        self.frame = msg
        self.frames_dropped += msg.dropped
        self._mark("us/frame")

    def on_scan(self, msg: ScanState) -> None:
        if msg.trip_reason and (self.scan is None or self.scan.trip_reason != msg.trip_reason):
            self.warnings.append(f"TRIP: {msg.trip_reason}")
        for warning in msg.warnings:
            if warning not in self.warnings:
                self.warnings.append(warning)
        self.scan = msg
        self._mark("scan/state")

    def on_bend(self, msg: BendState) -> None:
        self.bend = msg
        self._mark("fusion/bend")

    def on_vertebrae(self, msg: VertebraPoses) -> None:
        self.vertebrae = msg
        self._mark("fusion/vertebrae")

    def on_health(self, msg: NodeHealth) -> None:
        self.health[msg.node] = msg
        if msg.status in ("degraded", "error") and msg.message:
            text = f"{msg.node}: {msg.message}"
            if text not in self.warnings:
                self.warnings.append(text)

    def on_alive(self, node: str, alive: bool) -> None:
        if alive:
            self.alive.add(node)
        else:
            self.alive.discard(node)
            self.warnings.append(f"node {node} went away")

    def rate(self, stream: str) -> float:
        meter = self.rates.get(stream)
        return meter.rate() if meter else 0.0

    def stale(self, stream: str) -> bool:
        return time.monotonic() - self.seen.get(stream, -math.inf) > STALE_S


def attach(bus: Bus, model: MonitorModel) -> None:
    """Subscribes the model to every stream of the rig (and nothing else)."""
    bus.subscriber("robot/state", RobotState, model.on_robot)
    bus.subscriber("ft/wrench", Wrench, model.on_wrench)
    bus.subscriber("tracker/tools", TrackerTools, model.on_tools)
    bus.subscriber("us/frame", UsFrame, model.on_frame)
    bus.subscriber("scan/state", ScanState, model.on_scan)
    bus.subscriber("fusion/bend", BendState, model.on_bend)
    bus.subscriber("fusion/vertebrae", VertebraPoses, model.on_vertebrae)
    bus.subscriber(f"spinemotion/{bus.keys.rig}/*/health", NodeHealth, model.on_health)
    bus.watch_alive(model.on_alive)


def _norm(v) -> float:
    return math.sqrt(v.x * v.x + v.y * v.y + v.z * v.z)


def _stream_row(model: MonitorModel, stream: str, text: str) -> tuple[str, str, str]:
    age = "stale" if model.stale(stream) else f"{model.rate(stream):.0f} Hz"
    return stream, age, text


def render(model: MonitorModel, rig: str) -> Group:
    nodes = Table(title="nodes", expand=True)
    for column in ("node", "alive", "status", "uptime", "memory", "message"):
        nodes.add_column(column)
    for name in sorted(model.alive | set(model.health)):
        health = model.health.get(name)
        nodes.add_row(
            name, "yes" if name in model.alive else "[red]no[/]",
            health.status if health else "?",
            f"{health.uptime_s:.0f} s" if health else "",
            f"{health.rss_bytes / 2**20:.0f} MiB" if health else "",
            health.message if health else "",
        )

    streams = Table(title="streams", expand=True)
    for column in ("stream", "rate", "latest"):
        streams.add_column(column)
    if model.robot:
        r = model.robot
        state = FriSessionState.Name(r.session_state).removeprefix("FRI_")
        quality = FriQuality.Name(r.quality).removeprefix("FRI_")
        q = " ".join(f"{math.degrees(v):6.1f}" for v in r.joint_position)
        streams.add_row(*_stream_row(model, "robot/state",
                        f"{state} {quality} ctrl={r.controller or '-'} q[deg]={q} "
                        f"|F|={_norm(r.probe_force):.2f} N late={r.late_replies} lost={r.lost_packets}"))
    if model.wrench:
        w = model.wrench
        streams.add_row(*_stream_row(model, "ft/wrench",
                        f"|F|={_norm(w.force):.2f} N Fz={w.force.z:+.2f} N status={w.status:#04x}"
                        f"{'' if w.valid else ' INVALID'}"))
    if model.tools:
        tools = " ".join(f"{t.name}:{ToolStatus.Name(t.status).removeprefix('TOOL_')}"
                         f"({t.rms_error * 1e3:.2f} mm)" for t in model.tools.tools)
        streams.add_row(*_stream_row(model, "tracker/tools", f"frame {model.tools.frame_number} {tools}"))
    if model.frame:
        f = model.frame
        streams.add_row(*_stream_row(model, "us/frame",
                        f"#{f.frame_counter} {f.width}x{f.height} dropped={model.frames_dropped}"))
    if model.bend:
        b = model.bend
        streams.add_row(*_stream_row(model, "fusion/bend",
                        f"{b.direction} s={b.s:+.3f} ds/dt={b.s_rate:+.3f} var={b.variance:.2e}"))
    if model.vertebrae:
        levels = " ".join(f"{v.level}({v.T_C_L.position.x * 1e3:.0f},{v.T_C_L.position.y * 1e3:.0f},"
                          f"{v.T_C_L.position.z * 1e3:.0f})" for v in model.vertebrae.vertebrae)
        streams.add_row(*_stream_row(model, "fusion/vertebrae", f"[mm] {levels}"))

    scan = model.scan
    scan_text = "no scan running"
    if scan:
        scan_text = (f"{scan.step}: {scan.status} {scan.progress * 100:.0f}% "
                     f"(protocol {scan.overall_progress * 100:.0f}%) {scan.message}")
    warnings = "\n".join(model.warnings) or "none"
    return Group(
        Panel(scan_text, title=f"rig {rig} — scan"),
        nodes,
        streams,
        Panel(warnings, title="warnings"),
    )
