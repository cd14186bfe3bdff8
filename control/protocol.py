"""The scan protocol: the operator's sequence as a state machine of small, pluggable steps.

    calibration check -> load the neutral CBCT model -> for each bend direction:
        bend (mock: the emulator bends the phantom; hardware: the operator bends it and confirms)
        -> force-controlled sweep L1..L5 (frames recorded by the perception node)
        -> compound (the perception node) -> register (fusion)
    -> live tracking pose: the probe held on L1 in the axial plane under force control

Each step is an object with `name`, `weight` (its share of the whole) and `run(ctx)`; the protocol
runs them in order, publishing `scan/state` (step, status, progress, warnings, trip reason) on every
change. Steps that need another layer import it inside `run` and, when the layer or its node is not
there, say so as a ScanState warning instead of pretending. Every step can be paused, resumed or
aborted over `scan/cmd/pause|resume|abort` (and `confirm` answers an operator prompt); a sweep
interrupted by a pause is retracted and done again on resume; an abort always retracts.

Product code only: the mock phantom is bent through its `sim/cmd/bend` command (as the operator's
hands bend the real one); nothing here reads `sim/**`.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol

import numpy as np

from spinemotion.config import RigConfig, dump_config
from spinemotion.errors import BusError, DeviceTimeoutError, SpinemotionError
from spinemotion.geometry import make_T, to_quat
from spinemotion.msgs import (
    CommandReply,
    Pose,
    Quaternion,
    RobotState,
    ScanState,
    SimBendRequest,
    SimpleRequest,
    SweepRequest,
    Vector3,
)

log = logging.getLogger(__name__)

COMMANDING_ACTIVE = 4
# robot/state comes at 20-100 Hz while FRI commands; this long without one, the robot is not live
ROBOT_STATE_STALE_S = 1.0


class ScanError(SpinemotionError):
    """A step could not be done; `trip_reason` is set when the safety supervisor stopped it."""

    def __init__(self, message: str, trip_reason: str = "") -> None:
        super().__init__(message)
        self.trip_reason = trip_reason


class Aborted(SpinemotionError):
    """The operator aborted the scan."""


# -- geometry: the sweep from the neutral CBCT model through the calibration chain ----------------------

def skin_point_C(model: object, level: str, cover_m: float) -> np.ndarray:
    """The expected skin point over a vertebra: its centroid moved posteriorly to its most posterior
    bone point plus the soft-tissue cover (the probe finds the real surface by force)."""
    anterior = np.asarray(model.axes.anterior)  # type: ignore[attr-defined]
    centroid = np.asarray(model.centroid_C(level))  # type: ignore[attr-defined]
    vertices = np.asarray(model.mesh_C(level).vertices)  # type: ignore[attr-defined]
    depth = float(np.min((vertices - centroid) @ anterior))  # most posterior bone, negative
    return centroid + (depth - cover_m) * anterior


def image_pose(p_face: np.ndarray, into_body: np.ndarray, along: np.ndarray, width_m: float) -> np.ndarray:
    """T_X_U of an axial image: depth (y_U) into the body, elevation (z_U) along the spine, the middle
    of the image's top row (the probe face) at p_face; all vectors in one frame X."""
    y = into_body / np.linalg.norm(into_body)
    z = along - (along @ y) * y
    z /= np.linalg.norm(z)
    x = np.cross(y, z)
    R = np.stack([x, y, z], axis=1)
    return make_T(R, p_face - R @ np.array([0.5 * width_m, 0.0, 0.0]))


def sweep_poses_R(model: object, T_R_C: np.ndarray, width_m: float, margin_m: float,
                  cover_m: float) -> tuple[np.ndarray, np.ndarray]:
    """(T_R_U at the start, at the end) of a sweep from above the top level to below the bottom one."""
    levels = model.levels  # type: ignore[attr-defined]
    superior = np.asarray(model.axes.superior)  # type: ignore[attr-defined]
    top = skin_point_C(model, levels[0], cover_m) + margin_m * superior
    bottom = skin_point_C(model, levels[-1], cover_m) - margin_m * superior
    anterior_R = T_R_C[:3, :3] @ np.asarray(model.axes.anterior)  # type: ignore[attr-defined]
    top_R, bottom_R = (T_R_C[:3, :3] @ p + T_R_C[:3, 3] for p in (top, bottom))
    along = bottom_R - top_R
    return (image_pose(top_R, anterior_R, along, width_m), image_pose(bottom_R, anterior_R, along, width_m))


def hold_pose_R(model: object, T_R_C: np.ndarray, level: str, width_m: float, cover_m: float) -> np.ndarray:
    """T_R_U of the live-tracking pose: on `level`, axial plane."""
    superior_R = T_R_C[:3, :3] @ np.asarray(model.axes.superior)  # type: ignore[attr-defined]
    anterior_R = T_R_C[:3, :3] @ np.asarray(model.axes.anterior)  # type: ignore[attr-defined]
    p = skin_point_C(model, level, cover_m)
    return image_pose(T_R_C[:3, :3] @ p + T_R_C[:3, 3], anterior_R, -superior_R, width_m)


def pose_msg(T: np.ndarray) -> Pose:
    q, t = to_quat(T)
    return Pose(position=Vector3(x=t[0], y=t[1], z=t[2]),
                orientation=Quaternion(x=q[0], y=q[1], z=q[2], w=q[3]))


# -- run control, reporting, the robot over the bus ----------------------------------------------------

class RunControl:
    """Pause / resume / abort / confirm, set from command threads, read by the steps."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self.paused = False
        self.abort_reason: str | None = None
        self._confirmed = False

    def pause(self) -> None:
        with self._cond:
            self.paused = True
            self._cond.notify_all()

    def resume(self) -> None:
        with self._cond:
            self.paused = False
            self._cond.notify_all()

    def abort(self, reason: str = "operator") -> None:
        with self._cond:
            self.abort_reason = reason or "operator"
            self._cond.notify_all()

    def confirm(self) -> None:
        with self._cond:
            self._confirmed = True
            self._cond.notify_all()

    def check_abort(self) -> None:
        if self.abort_reason is not None:
            raise Aborted(f"aborted: {self.abort_reason}")

    def wait_while_paused(self, on_pause: Callable[[], None]) -> None:
        """Blocks while paused (calling on_pause once); raises Aborted when aborted."""
        with self._cond:
            if self.paused and self.abort_reason is None:
                on_pause()
            while self.paused and self.abort_reason is None:
                self._cond.wait(0.2)
        self.check_abort()

    def wait_confirm(self, timeout_s: float | None = None) -> bool:
        """Waits for the operator's confirmation (consumed); raises Aborted when aborted."""
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        with self._cond:
            while not self._confirmed and self.abort_reason is None:
                remaining = None if deadline is None else deadline - time.monotonic()
                if remaining is not None and remaining <= 0:
                    return False
                self._cond.wait(0.2 if remaining is None else min(0.2, remaining))
            confirmed, self._confirmed = self._confirmed, False
        self.check_abort()
        return confirmed

    def sleep(self, seconds: float) -> None:
        """Sleeps, but returns early (raising Aborted) on an abort."""
        with self._cond:
            self._cond.wait_for(lambda: self.abort_reason is not None, timeout=seconds)
        self.check_abort()


class Reporter:
    """Publishes ScanState: on every change of step or status, and progress at most every 0.2 s."""

    def __init__(self, publish: Callable[[ScanState], None]) -> None:
        self._publish = publish
        self.state = ScanState(status="idle")
        self.history: list[ScanState] = []
        self._last_put = 0.0
        self._lock = threading.Lock()

    def update(self, force: bool = False, **fields: object) -> None:
        with self._lock:
            changed = any(getattr(self.state, k) != v for k, v in fields.items() if k != "progress"
                          and k != "overall_progress")
            for key, value in fields.items():
                if key == "warnings":
                    del self.state.warnings[:]
                    self.state.warnings.extend(value)  # type: ignore[arg-type]
                else:
                    setattr(self.state, key, value)
            now = time.monotonic()
            if force or changed or now - self._last_put >= 0.2:
                self.state.stamp_ns = time.time_ns()
                msg = ScanState()
                msg.CopyFrom(self.state)
                self.history.append(msg)
                self._last_put = now
                self._publish(msg)


class RobotLink:
    """The robot node's commands and state, as the protocol uses them."""

    def __init__(self, bus: object) -> None:
        self.bus = bus
        self.state: RobotState | None = None
        self.state_received = float("-inf")  # time.monotonic() of the latest robot/state
        self.trips: list[ScanState] = []
        bus.subscriber("robot/state", RobotState, self._on_state, maxlen=1)  # type: ignore[attr-defined]
        bus.subscriber("scan/state", ScanState, self._on_scan, maxlen=16)  # type: ignore[attr-defined]

    def _on_state(self, msg: RobotState) -> None:
        self.state = msg
        self.state_received = time.monotonic()

    def state_age_s(self) -> float:
        """Seconds since the latest robot/state (the robot node stops publishing when FRI drops)."""
        return time.monotonic() - self.state_received

    def trips_since(self, stamp_ns: int) -> list[ScanState]:
        return [t for t in self.trips if t.stamp_ns >= stamp_ns]

    def _on_scan(self, msg: ScanState) -> None:
        if msg.step == "robot" and msg.trip_reason:
            self.trips.append(msg)

    def commanding(self) -> bool:
        return not self.why_not_commanding()

    def why_not_commanding(self) -> str:
        """"" when COMMANDING_ACTIVE on a fresh robot/state, else why not. A robot node whose FRI loop
        has ended (the link lost) publishes no more states, and its last one still says commanding: a
        soak's unattended operator took that for a live robot and re-armed live tracking 31 times
        without a reset. Nor does a state older than the robot's latest trip count (both stamped by the
        robot node's clock): in the second after an FRI loss the last state is still fresh by age."""
        from spinemotion.drivers.kuka.protocol import SessionState

        state, trip = self.state, (self.trips[-1] if self.trips else None)
        if state is None or self.state_age_s() > ROBOT_STATE_STALE_S:
            return "no fresh robot/state"
        if trip is not None and trip.stamp_ns > state.stamp_ns:
            return f"held after a trip: {trip.trip_reason}"
        if state.session_state != COMMANDING_ACTIVE:
            return f"FRI session {SessionState(state.session_state).name}"
        return ""

    def call(self, verb: str, request: object, timeout_s: float = 10.0) -> CommandReply:
        try:
            return self.bus.call("robot", verb, request, CommandReply, timeout_s)  # type: ignore[attr-defined]
        except (BusError, DeviceTimeoutError) as err:
            raise ScanError(f"robot/cmd/{verb}: {err}") from err

    def retract(self, reason: str) -> CommandReply | None:
        """Lifts the probe off (never raises: it is what every error path does)."""
        try:
            return self.call("retract", SimpleRequest(stamp_ns=time.time_ns(), reason=reason), 20.0)
        except ScanError as err:
            log.error("scan: retract failed: %s", err)
            return None


@dataclass
class ScanContext:
    """What the steps share: the rig, the bus, the robot, the run's results."""

    config: RigConfig
    bus: object
    robot: RobotLink
    report: Reporter
    control: RunControl
    out_dir: Path
    model: object | None = None            # fusion.spine_model.SpineModel
    T_C_R: np.ndarray | None = None        # the calibration chain's C <- R
    T_F_U: np.ndarray | None = None
    results: dict[str, dict] = field(default_factory=dict)
    warnings: list[str] = field(default_factory=list)
    alive: set[str] = field(default_factory=set)

    def warn(self, message: str) -> None:
        log.warning("scan: %s", message)
        self.warnings.append(message)
        self.report.update(force=True, warnings=list(self.warnings))

    def progress(self, fraction: float) -> None:
        self.report.update(progress=float(min(max(fraction, 0.0), 1.0)))

    def node_alive(self, name: str) -> bool:
        return name in self.alive

    def image_width_m(self) -> float:
        from spinemotion.control.robot_service import image_width_m

        return image_width_m(self.config)


class Step(Protocol):
    name: str
    weight: float
    direction: str

    def run(self, ctx: ScanContext) -> None: ...


# -- the protocol ----------------------------------------------------------------------------------------

class ScanProtocol:
    """Runs steps in order; any failure or abort ends in a retract and a clear final state."""

    def __init__(self, ctx: ScanContext, steps: Sequence[Step]) -> None:
        self.ctx = ctx
        self.steps = list(steps)

    def run(self) -> dict:
        ctx, total = self.ctx, sum(s.weight for s in self.steps) or 1.0
        done, started = 0.0, time.monotonic()
        try:
            for step in self.steps:
                ctx.control.wait_while_paused(lambda s=step: ctx.report.update(
                    force=True, step=s.name, status="paused", message="paused before the step"))
                ctx.report.update(force=True, step=step.name, direction=step.direction, status="running",
                                  progress=0.0, overall_progress=done / total, message="")
                step.run(ctx)
                done += step.weight
                ctx.report.update(force=True, progress=1.0, overall_progress=done / total)
        except Aborted as err:
            ctx.robot.retract("scan aborted")
            return self._finish("aborted", str(err), started)
        except ScanError as err:
            ctx.robot.retract(f"scan error: {err}")
            return self._finish("error", str(err), started, err.trip_reason)
        except SpinemotionError as err:  # a layer's own error (config, files): the step failed
            ctx.robot.retract(f"scan error: {err}")
            return self._finish("error", f"{type(err).__name__}: {err}", started)
        return self._finish("done", "scan complete", started)

    def _finish(self, status: str, message: str, started: float, trip: str = "") -> dict:
        ctx = self.ctx
        ctx.report.update(force=True, status=status, message=message, trip_reason=trip,
                          warnings=list(ctx.warnings))
        summary = {"status": status, "message": message, "trip_reason": trip, "warnings": ctx.warnings,
                   "results": ctx.results, "duration_s": round(time.monotonic() - started, 1),
                   "steps": [s.name for s in self.steps], "out_dir": str(ctx.out_dir)}
        ctx.out_dir.mkdir(parents=True, exist_ok=True)
        (ctx.out_dir / "scan.json").write_text(json.dumps(summary, indent=2, default=str) + "\n")
        return summary


def default_steps(config: RigConfig) -> list[Step]:
    from spinemotion.control.steps import (
        BendPhantom,
        CalibrationCheck,
        Compound,
        LiveTracking,
        LoadModel,
        Register,
        Sweep,
    )

    steps: list[Step] = [CalibrationCheck(), LoadModel()]
    for direction in config.scan.directions:
        steps += [BendPhantom(direction), Sweep(direction), Compound(direction), Register(direction)]
    steps += [BendPhantom("neutral"), LiveTracking()]
    return steps


# -- running it: the CLI command and the `scan` node ----------------------------------------------------

def run_scan(config: RigConfig, stop: threading.Event | None = None, steps: Sequence[Step] | None = None,
             out_dir: Path | None = None, bus: object | None = None) -> dict:
    """Runs the protocol as the `scan` node: its bus, its commands, its state stream."""
    from spinemotion.bus import Bus

    own_bus = bus is None
    bus = bus or Bus.from_config(config, "scan")
    try:
        out = out_dir or Path(config.scan.out_dir) / time.strftime("%Y%m%d-%H%M%S")
        out.mkdir(parents=True, exist_ok=True)
        (out / "config.yaml").write_text(dump_config(config))
        publisher = bus.publisher("state", ScanState, node="scan")  # type: ignore[attr-defined]
        ctx = ScanContext(config, bus, RobotLink(bus), Reporter(publisher.put), RunControl(), out)
        _serve_control(bus, ctx.control)
        finished = threading.Event()
        if stop is not None:
            def abort_when_stopped() -> None:  # until the node stops or the scan ends, not longer
                while not finished.is_set():
                    if stop.wait(0.2):
                        ctx.control.abort("node stopped")
                        return

            threading.Thread(target=abort_when_stopped, name="scan-stop", daemon=True).start()
        try:
            return ScanProtocol(ctx, steps if steps is not None else default_steps(config)).run()
        finally:
            finished.set()
    finally:
        if own_bus:
            bus.close()  # type: ignore[attr-defined]


def _serve_control(bus: object, control: RunControl) -> None:
    def verb(action: Callable[[], None]) -> Callable[[SimpleRequest], CommandReply]:
        def handler(_request: SimpleRequest) -> CommandReply:
            action()
            return CommandReply(stamp_ns=time.time_ns(), accepted=True, done=True)

        return handler

    for name, action in (("pause", control.pause), ("resume", control.resume), ("confirm", control.confirm)):
        bus.serve(name, SimpleRequest, CommandReply, verb(action))  # type: ignore[attr-defined]

    def abort(request: SimpleRequest) -> CommandReply:
        control.abort(request.reason or "operator")
        return CommandReply(stamp_ns=time.time_ns(), accepted=True, done=True)

    bus.serve("abort", SimpleRequest, CommandReply, abort)  # type: ignore[attr-defined]


def run_node(config: RigConfig, name: str, stop: threading.Event) -> None:
    """`spinemotion node scan`: runs the protocol once, then idles until stopped."""
    summary = run_scan(config, stop)
    log.info("scan: %s (%s)", summary["status"], summary["message"])
    stop.wait()


def bend_request(direction: str, fraction: float, duration_s: float = 0.0, oscillate: bool = False,
                 period_s: float = 0.0) -> SimBendRequest:
    return SimBendRequest(stamp_ns=time.time_ns(), direction=direction, fraction=fraction,
                          duration_s=duration_s, oscillate=oscillate, period_s=period_s)


def sweep_request(T_start: np.ndarray, T_end: np.ndarray, speed: float, force: float) -> SweepRequest:
    return SweepRequest(stamp_ns=time.time_ns(), start=pose_msg(T_start), end=pose_msg(T_end), speed=speed,
                        contact_force=force, wait=True)
