"""The steps of the scan protocol (`control.protocol`), one small class each.

A step reads and writes the shared `ScanContext`, reports progress through it, and raises ScanError
with a reason an operator can act on. Steps that use the perception or fusion layers (or their
nodes) import them inside `run` and warn, rather than fail or pretend, when they are missing.
"""

from __future__ import annotations

import json
import threading
import time

import numpy as np

from spinemotion.control.protocol import (
    ROBOT_STATE_STALE_S,
    ScanContext,
    ScanError,
    bend_request,
    hold_pose_R,
    sweep_poses_R,
    sweep_request,
)
from spinemotion.errors import BusError, ConfigError, DeviceTimeoutError, SpinemotionError
from spinemotion.geometry import inv
from spinemotion.msgs import CommandReply, SimpleRequest

OPTIONAL_NODES = {
    "us": "no ultrasound frames: sweeps record nothing to compound",
    "perception": "perception node not running: sweeps are not segmented or compounded, and live "
                  "tracking has no L1 motion",
    "fusion": "fusion node not running: no model on fusion/vertebrae for perception's vertebra labels, "
              "and live tracking publishes no vertebra poses",
}


def _robot_trip(ctx: ScanContext, since_ns: int = 0, wait_s: float = 1.0) -> str:
    """The reason of the robot's latest trip stamped after `since_ns`. The robot node publishes trips
    from a thread of its own, so the report can trail the failed motion's reply: wait a moment for it
    (found by the fault matrix: a scan ended by an FRI quality drop carried no trip reason)."""
    deadline = time.monotonic() + wait_s
    while True:
        trips = [t for t in ctx.robot.trips if t.stamp_ns >= since_ns]
        if trips or time.monotonic() >= deadline:
            return trips[-1].trip_reason if trips else ""
        time.sleep(0.05)


def _call(ctx: ScanContext, node: str, verb: str, reason: str = "", timeout_s: float = 30.0) -> CommandReply:
    request = SimpleRequest(stamp_ns=time.time_ns(), reason=reason)
    try:
        reply = ctx.bus.call(node, verb, request, CommandReply, timeout_s)  # type: ignore[attr-defined]
    except (BusError, DeviceTimeoutError) as err:
        raise ScanError(f"{node}/cmd/{verb}: {err}") from err
    if not reply.accepted:
        raise ScanError(f"{node}/cmd/{verb} rejected: {reply.reason}")
    return reply


class CalibrationCheck:
    """The rig is ready: robot commanding with good FRI quality, the calibration chain loads.

    `started_later`: nodes of the rig that a later step starts (the demo's fusion node, once the
    registrations exist): not waited for, and not warned about here."""

    name, weight, direction = "calibration_check", 1.0, ""

    def __init__(self, started_later: tuple[str, ...] = ()) -> None:
        self.started_later = frozenset(started_later)

    def run(self, ctx: ScanContext) -> None:
        from spinemotion.fusion.calibration import CalibrationChain

        deadline = time.monotonic() + 30.0  # a rig that was just started may still be coming up
        ctx.alive = ctx.bus.alive_nodes(timeout_s=1.0)  # type: ignore[attr-defined]
        while "robot" not in ctx.alive:
            if time.monotonic() > deadline:
                raise ScanError("the robot node is not running (start the rig with `spinemotion up`)")
            ctx.control.sleep(0.2)
            ctx.alive = ctx.bus.alive_nodes(timeout_s=1.0)  # type: ignore[attr-defined]
        # The other nodes this rig configures may still be loading (the phantom's meshes, the models):
        # give them the same start-up window, then go on with what is up and warn about the rest.
        wanted = {spec.name for spec in ctx.config.nodes} & ({"mock_phantom"} | set(OPTIONAL_NODES))
        wanted -= self.started_later
        while not wanted <= ctx.alive and time.monotonic() < deadline:
            ctx.control.sleep(0.2)
            ctx.alive = ctx.bus.alive_nodes(timeout_s=1.0)  # type: ignore[attr-defined]
        while not ctx.robot.commanding():
            if time.monotonic() > deadline:
                state = ctx.robot.state
                where = f"FRI session state {state.session_state}" if state else "no robot/state"
                raise ScanError(f"the robot is not commanding after 30 s ({where})")
            ctx.control.sleep(0.1)
        ctx.progress(0.5)
        try:
            chain = CalibrationChain.from_config(ctx.config.calibration)
        except ConfigError as err:
            raise ScanError(f"calibration: {err}") from err
        ctx.T_C_R, ctx.T_F_U = chain.T_C_R, chain.T_F_U
        for node, consequence in OPTIONAL_NODES.items():
            if node not in ctx.alive and node not in self.started_later:
                ctx.warn(consequence)


class LoadModel:
    """The neutral spine model from the CBCT (a `spinemotion cbct-model` folder)."""

    name, weight, direction = "load_model", 1.0, ""

    def run(self, ctx: ScanContext) -> None:
        from spinemotion.fusion.spine_model import load_model

        folder = ctx.config.scan.model
        if folder is None:
            raise ScanError("no neutral CBCT model: set scan.model to a folder written by "
                            "`spinemotion cbct-model VOLUME --out DIR`")
        try:
            ctx.model = load_model(folder)
        except ConfigError as err:
            raise ScanError(f"neutral CBCT model: {err}") from err
        ctx.results["model"] = {"folder": str(folder), "levels": list(ctx.model.levels)}  # type: ignore[attr-defined]
        ctx.report.update(force=True, message=f"model {folder}: {', '.join(ctx.model.levels)}")  # type: ignore[attr-defined]


class BendPhantom:
    """To a maximal bend (or back to neutral): the mock emulator does it, an operator does it on a rig."""

    weight = 1.0

    def __init__(self, direction: str) -> None:
        self.direction = direction
        self.name = f"bend_{direction}"

    def run(self, ctx: ScanContext) -> None:
        if ctx.config.scan.unattended and "mock_phantom" in ctx.alive:
            self._emulated(ctx)
            return
        bend = self.direction.replace("_", " ")
        target = "neutral" if self.direction == "neutral" else f"its maximal {bend} bend"
        ctx.report.update(force=True, status="waiting_operator",
                          message=f"bend the phantom to {target}, then confirm (scan/cmd/confirm)")
        ctx.control.wait_confirm()
        ctx.report.update(force=True, status="running", message="")

    def _emulated(self, ctx: ScanContext) -> None:
        duration = ctx.config.scan.bend_duration_s
        moves = [("neutral", 0.0)]
        if self.direction != "neutral":
            moves.append((self.direction, 1.0))
        for i, (direction, fraction) in enumerate(moves):
            _bend(ctx, bend_request(direction, fraction, duration))
            ctx.control.sleep(duration + 0.2)
            ctx.progress((i + 1) / len(moves))


class Sweep:
    """The force-controlled sweep L1..L5 at the current bend, recorded by the perception node."""

    weight = 6.0

    def __init__(self, direction: str) -> None:
        self.direction = direction
        self.name = f"sweep_{direction}"

    def run(self, ctx: ScanContext) -> None:
        if ctx.model is None or ctx.T_C_R is None:
            raise ScanError("no model or calibration (the earlier steps did not run)")
        scan = ctx.config.scan
        start, end = sweep_poses_R(ctx.model, inv(ctx.T_C_R), ctx.image_width_m(), scan.sweep_margin,
                                   scan.surface_cover)
        expected = self._expected_s(ctx, start, end)
        started_ns = time.time_ns()
        while True:
            if "perception" in ctx.alive:
                _call(ctx, "perception", "sweep_start", self.name)
            reply = _run_robot_motion(ctx, sweep_request(start, end, scan.sweep_speed, scan.contact_force),
                                      expected, self.name)
            if reply is not None:
                break  # done (or failed: below); None means paused and retracted: do it again
        if not reply.done:
            raise ScanError(f"{self.name} failed: {reply.reason}", trip_reason=_robot_trip(ctx, started_ns))
        ctx.results.setdefault(self.direction, {})["sweep"] = {
            "start_T_R_U": start.tolist(), "end_T_R_U": end.tolist(),
            "length_mm": round(float(np.linalg.norm(end[:3, 3] - start[:3, 3])) * 1e3, 1)}

    @staticmethod
    def _expected_s(ctx: ScanContext, start: np.ndarray, end: np.ndarray) -> float:
        scan = ctx.config.scan
        line = float(np.linalg.norm(end[:3, 3] - start[:3, 3])) / scan.sweep_speed
        return 8.0 + (scan.approach_height + 0.005) / 0.01 + line + scan.retract_height / 0.03


def _run_robot_motion(ctx: ScanContext, request, expected_s: float, what: str) -> CommandReply | None:
    """A blocking robot/cmd/sweep in a worker, watched: progress by time, pause -> retract (returns
    None: redo), abort -> retract (raises Aborted). Returns the robot's reply otherwise."""
    result: list = []

    def call() -> None:
        try:
            result.append(ctx.robot.call("sweep", request, timeout_s=60.0 + 3.0 * expected_s))
        except ScanError as err:
            result.append(err)

    worker = threading.Thread(target=call, name=f"{what}-call", daemon=True)
    worker.start()
    started = time.monotonic()
    while worker.is_alive():
        worker.join(0.1)
        controller = ctx.robot.state.controller if ctx.robot.state else ""
        ctx.report.update(progress=min((time.monotonic() - started) / expected_s, 0.99),
                          message=f"robot: {controller}")
        if ctx.control.abort_reason is not None or ctx.control.paused:
            _pause_motion(ctx, what, worker)
            return None
    outcome = result[0] if result else ScanError(f"{what}: no reply from the robot")
    if isinstance(outcome, ScanError):
        raise outcome
    if not outcome.accepted:
        raise ScanError(f"{what} rejected by the robot: {outcome.reason}")
    return outcome


def _pause_motion(ctx: ScanContext, what: str, worker: threading.Thread) -> None:
    """Retracts, waits for the resume (or raises Aborted) and leaves the robot ready to redo `what`.

    An FRI drop or a trip around the pause holds the robot until an operator's robot/cmd/reset: the
    redo was then rejected and ended the whole scan, when the operator (here, since they paused) can
    reset and resume. So the scan pauses again, saying why, until the robot commands; then it lifts
    the probe off (the pause's retract did not, or the robot's own lift after the reset is running)."""
    reply = ctx.robot.retract(f"{what}: {'aborted' if ctx.control.abort_reason else 'paused'}")
    worker.join(30.0)
    # done says the motion ended (the sweep's ticket says failed: it was cut short); commanding, that
    # the robot lifted off rather than stopped where it was
    lifted = reply is not None and reply.accepted and reply.done and ctx.robot.commanding()
    message = (f"{what} retracted; it restarts on resume" if lifted else
               f"{what} paused, not retracted ({reply_reason(reply)}); it restarts on resume")
    ctx.control.wait_while_paused(lambda: ctx.report.update(force=True, status="paused", message=message))
    while why := ctx.robot.why_not_commanding():
        lifted = False
        message = (f"{what}: the robot is not commanding ({why}); "
                   "reset it (spinemotion robot-cmd reset), then resume")
        ctx.warn(message)
        ctx.control.pause()
        ctx.control.wait_while_paused(
            lambda m=message: ctx.report.update(force=True, status="paused", message=m))
    if not lifted:
        lift_off(ctx, what)
    ctx.report.update(force=True, status="running", message="")


def lift_off(ctx: ScanContext, what: str) -> None:
    """robot/cmd/retract before `what` is done again, after a reset (the robot's own lift may be under
    way: the retract waits for it); ScanError when the probe did not come up."""
    reply = ctx.robot.retract(f"{what}: lift off before doing it again")
    if reply is None or not (reply.accepted and reply.done):
        raise ScanError(f"{what}: the retract before doing it again failed ({reply_reason(reply)})")


def reply_reason(reply: CommandReply | None) -> str:
    return reply.reason if reply is not None else "no reply"


class Compound:
    """The perception node compounds the frames it recorded during the sweep into a labelled cloud."""

    weight = 1.0

    def __init__(self, direction: str) -> None:
        self.direction = direction
        self.name = f"compound_{direction}"

    def run(self, ctx: ScanContext) -> None:
        if "perception" not in ctx.alive:
            ctx.warn(f"{self.name} skipped: no perception node")
            return
        reply = _call(ctx, "perception", "sweep_stop", f"sweep_{self.direction}", timeout_s=120.0)
        ctx.results.setdefault(self.direction, {})["cloud"] = reply.reason


class Register:
    """Fusion registers the neutral model to the compounded cloud of this bend (in this process)."""

    weight = 2.0

    def __init__(self, direction: str) -> None:
        self.direction = direction
        self.name = f"register_{direction}"

    def run(self, ctx: ScanContext) -> None:
        cloud_path = ctx.results.get(self.direction, {}).get("cloud")
        if not cloud_path:
            ctx.warn(f"{self.name} skipped: no compounded cloud for {self.direction}")
            return
        try:
            from spinemotion.fusion.cloud import load_cloud
            from spinemotion.fusion.registration import chain_warning, register
        except ImportError as err:
            ctx.warn(f"{self.name} skipped: the fusion layer is not available ({err})")
            return
        try:
            result = register(ctx.model, load_cloud(cloud_path), self.direction)  # type: ignore[arg-type]
        except SpinemotionError as err:  # the sweep is done and its cloud kept: the scan goes on
            ctx.warn(f"{self.name} failed: {err} (the cloud {cloud_path} is kept for `spinemotion register`)")
            return
        from spinemotion.fusion.instability import instability_report

        warning = chain_warning(result.reports["chain"], ctx.model.fixed)  # type: ignore[attr-defined]
        if warning:  # the operator should know that the calibration chain went unchecked
            ctx.warn(f"{self.name}: {warning}")
        # What the clinician came for: each motion segment's change from neutral, flagged against the
        # published thresholds; in the file, the scan's results and (when flagged) a scan/state warning.
        instability = instability_report(ctx.model.T_C_L0, {self.direction: result.poses})  # type: ignore[attr-defined]
        path = ctx.out_dir / f"registration_{self.direction}.json"
        path.write_text(json.dumps({**result.as_dict(), "cloud": cloud_path, "instability": instability},
                                   indent=2) + "\n")
        ctx.results[self.direction]["registration"] = str(path)
        ctx.results[self.direction]["instability"] = instability["directions"][self.direction]
        if instability["flagged"]:
            ctx.warn(f"instability flagged ({self.direction}): {', '.join(instability['flagged'])}")


class LiveTracking:
    """The probe on L1 in the axial plane, held under force control while the spine moves."""

    name, weight, direction = "live_tracking", 3.0, ""

    def run(self, ctx: ScanContext) -> None:
        if ctx.model is None or ctx.T_C_R is None:
            raise ScanError("no model or calibration (the earlier steps did not run)")
        scan, level = ctx.config.scan, ctx.config.perception.track_level
        if level not in ctx.model.levels:  # type: ignore[attr-defined]
            level = ctx.model.levels[0]  # type: ignore[attr-defined]
        T = hold_pose_R(ctx.model, inv(ctx.T_C_R), level, ctx.image_width_m(), scan.surface_cover)
        started_ns = time.time_ns()
        reply = ctx.robot.call("sweep", sweep_request(T, T, scan.sweep_speed, scan.contact_force), 120.0)
        if not (reply.accepted and reply.done):
            raise ScanError(f"live tracking pose not reached: {reply.reason}",
                            trip_reason=_robot_trip(ctx, started_ns))
        try:
            self._track(ctx, level)
        finally:
            ctx.robot.retract("live tracking ended")

    def _track(self, ctx: ScanContext, level: str) -> None:
        scan = ctx.config.scan
        emulated = scan.unattended and "mock_phantom" in ctx.alive and bool(scan.directions)
        if "fusion" in ctx.alive:
            self._load_fusion(ctx)
        if "perception" in ctx.alive:
            _call(ctx, "perception", "track_start", level)
        if emulated:  # the phantom swings between neutral and 60 % of the first bend, as an operator does
            _bend(ctx, bend_request(scan.directions[0], 0.6, oscillate=True, period_s=6.0))
        ctx.report.update(force=True, message=f"holding on {level}: live tracking"
                          + ("" if scan.tracking_duration_s else "; confirm to end"))
        started = time.monotonic()
        try:
            self._hold_until_done(ctx, started)
        finally:
            if "perception" in ctx.alive:
                try:
                    reply = _call(ctx, "perception", "track_stop", level)
                    ctx.results["tracking"] = {"level": level, "perception": reply.reason}
                except ScanError as err:
                    ctx.warn(f"live tracking: {err}")
            if emulated:
                _bend(ctx, bend_request("neutral", 0.0, 1.0))
            ctx.results.setdefault("tracking", {})["duration_s"] = round(time.monotonic() - started, 1)

    @staticmethod
    def _load_fusion(ctx: ScanContext) -> None:
        """Hands this scan's registration of the tracked direction to the fusion node (fusion/cmd/load)."""
        from spinemotion.msgs import TrackingModelRequest

        direction = ctx.config.fusion.track_direction
        path = ctx.out_dir / f"registration_{direction}.json"
        if not path.exists():
            ctx.warn(f"live tracking: no registration of {direction} in this scan; the fusion node tracks "
                     "with what it has loaded, if anything")
            return
        request = TrackingModelRequest(stamp_ns=time.time_ns(), model_dir=str(ctx.config.scan.model or ""),
                                       registration=str(path))
        try:
            reply = ctx.bus.call("fusion", "load", request, CommandReply, 30.0)  # type: ignore[attr-defined]
        except (BusError, DeviceTimeoutError) as err:
            raise ScanError(f"fusion/cmd/load: {err}") from err
        if not reply.accepted:
            raise ScanError(f"fusion/cmd/load rejected: {reply.reason}")

    @staticmethod
    def _hold_until_done(ctx: ScanContext, started: float) -> None:
        """Holds for the tracking duration (or until confirmed); ends with a ScanError as soon as the robot
        stops holding: another controller, a trip, or no robot/state (the robot node publishes none once
        FRI has dropped out of commanding; a 30-minute soak tracked a safety-held robot for 23 minutes)."""
        duration = ctx.config.scan.tracking_duration_s
        started_ns = time.time_ns()
        while duration <= 0 or time.monotonic() - started < duration:
            if duration <= 0 and ctx.control.wait_confirm(timeout_s=0.2):
                return
            if duration > 0:
                ctx.control.sleep(0.2)
                ctx.progress((time.monotonic() - started) / duration)
            trips = ctx.robot.trips_since(started_ns)
            if trips:
                raise ScanError("the hold on the tracked vertebra ended: the robot tripped",
                                trip_reason=trips[-1].trip_reason)
            age = ctx.robot.state_age_s()
            if age > ROBOT_STATE_STALE_S:
                raise ScanError(f"the hold on the tracked vertebra ended (no robot/state for {age:.1f} s)",
                                trip_reason=_robot_trip(ctx, started_ns))
            controller = ctx.robot.state.controller if ctx.robot.state else ""
            if controller != "sweep/hold":
                raise ScanError(f"the hold on the tracked vertebra ended (robot: {controller or 'no state'})",
                                trip_reason=_robot_trip(ctx))


def _bend(ctx: ScanContext, request) -> None:
    try:
        ctx.bus.call("sim", "bend", request, CommandReply, 5.0)  # type: ignore[attr-defined]
    except (BusError, DeviceTimeoutError) as err:
        raise ScanError(f"sim/cmd/bend {request.direction}: {err}") from err


