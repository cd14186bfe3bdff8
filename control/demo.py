"""`spinemotion demo`: the whole protocol on the mock rig, through the real node graph, scored and reported.

What it does, in order (DIR is `--out`):
1. a derived rig config (DIR/rig.yaml) from configs/mock.yaml: this run's anatomy and seed, its own
   output folders, the perception node added, and (for tests) free loopback ports everywhere;
2. the neutral CBCT: the CBCT simulator scans the neutral phantom (DIR/cbct, NIfTI + NRRD + JSON
   with the device's T_C_O) and fusion's `cbct-model` extraction makes the spine model (DIR/model);
3. the calibration files (DIR/calibration): T_C_O as the CBCT device wrote it, T_F_U from the probe
   holder's drawing (`nominal_T_F_U`, as the robot node does without a file), and T_O_R by hand-eye
   calibration run on the emulated rig: the robot visits poses (`robot/cmd/move_to`) while the
   tracker node reports the probe marker (`tracker/tools`), solved by fusion's `hand_eye`;
4. the graph runs (Launcher, logs in DIR/logs, the recorder writing DIR/session.mcap) and the scan
   protocol (`control.protocol.run_scan`) does calibration check, model, bend + sweep + compound +
   register per direction; the fusion node starts once the registrations exist, then live tracking
   while the emulated phantom bends back and forth; everything is stopped;
5. scoring (the one place that reads the simulator's truth: `sim/phantom` and `RigTruth`, for the
   metric only) and DIR/results.json; the report (control.report) makes DIR/report.html.

Library code: it reports through a callback and never prints (the CLI in demo_cli renders it).
"""

from __future__ import annotations

import json
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from spinemotion.config import NodeSpec, RigConfig, dump_config, load_config
from spinemotion.control.calibrate import calibrate_hand_eye, pose_T, rearm_robot
from spinemotion.errors import SpinemotionError

log = logging.getLogger(__name__)

Progress = Callable[[str, float, str], None]  # (stage, overall fraction 0..1, message)

LIVE_PATH_NICE = -5  # grabber, perception and fusion: frame -> poses has a deadline per frame
GRAPH_NODES_LATE = ("perception", "fusion")  # started once their calibration / registrations exist
COMMANDING_ACTIVE = 4  # FriSessionState
REGISTRATION_POINTS, TRACKING_POINTS = 4_000, 800  # true vertices scored per level (fixed random subset)


@dataclass
class DemoOptions:
    """What a demo run varies; the defaults are `make demo`'s."""

    out: Path = Path("runs/demo")
    anatomy: str = "procedural"
    seed: int = 0
    base_config: Path | None = None          # default: configs/mock.yaml (or the in-code mock rig)
    directions: list[str] | None = None      # default: the config's scan.directions
    tracking_duration_s: float = 20.0
    rig: str = "demo"
    free_ports: bool = False                 # tests: own hub and device ports, so runs do not collide
    sweep_margin: float | None = 0.03        # m beyond the top and bottom level centres: all of L5 seen
    hand_eye_poses: int = 8
    cbct_spacing_m: float | None = None      # None: the simulator default, 0.5 mm (1 mm merges levels)
    cbct_cache: Path | None = None           # keep the neutral CBCT and model here (per phantom), not in DIR
    up_timeout_s: float = 300.0             # emulators build their phantom first (slow on a busy machine)


@dataclass
class DemoRun:
    """Where everything of one run lands."""

    out: Path
    config: RigConfig
    config_path: Path
    files: dict[str, Path] = field(default_factory=dict)
    results: dict = field(default_factory=dict)


# -- 1. the derived rig config ----------------------------------------------------------------------

def _free_port(kind: str = "tcp") -> int:
    """A free loopback port below the kernel's ephemeral range. Port 0 would hand out an ephemeral one,
    which any socket bound to port 0 later (every Zenoh peer listens on one) may take before the
    device node binds it: mock_us once failed to start with EADDRINUSE that way."""
    import random
    import socket

    try:
        low = int(Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split()[0])
    except (OSError, ValueError, IndexError):
        low = 32768
    family = socket.SOCK_DGRAM if kind == "udp" else socket.SOCK_STREAM
    for _ in range(100):
        port = random.randrange(20000, max(20001, low))
        with socket.socket(socket.AF_INET, family) as s:
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                continue
            return port
    with socket.socket(socket.AF_INET, family) as s:  # all taken: the kernel's choice, as before
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def derived_config(opts: DemoOptions, out: Path) -> RigConfig:
    """The mock rig's config for this run (paths absolute, so nodes find them from any cwd)."""
    base = opts.base_config
    if base is None:
        from spinemotion.cli import default_config_path

        base = default_config_path()
    config = load_config(base) if base is not None and Path(base).exists() else RigConfig()
    config = config.model_copy(deep=True)
    config.rig = opts.rig
    procedural = opts.anatomy.startswith("procedural")
    config.phantom.anatomy = opts.anatomy if procedural else str(Path(opts.anatomy).resolve())
    config.phantom.seed = opts.seed
    if opts.directions is not None:
        config.scan.directions = list(opts.directions)
    config.scan.unattended = True
    config.scan.tracking_duration_s = opts.tracking_duration_s
    config.scan.out_dir = out / "scan"
    if opts.sweep_margin is not None:
        config.scan.sweep_margin = opts.sweep_margin
    config.perception.output_dir = out / "perception"
    config.fusion.track_direction = config.scan.directions[0]
    # the live path (grabber -> perception -> fusion) ahead of the emulators and other work on a
    # shared PC (spinemotion.priority)
    live = {"nice": LIVE_PATH_NICE}
    nodes = [spec for spec in config.nodes if spec.name not in GRAPH_NODES_LATE]
    for spec in nodes:
        if spec.name == "recorder":
            spec.args = {**spec.args, "out": str(out / "session.mcap")}
        if spec.name == "us":
            spec.args = {**live, **spec.args}
    config.nodes = [*nodes, NodeSpec(name="perception", args=dict(live)),
                    NodeSpec(name="fusion", args=dict(live))]
    if opts.free_ports:
        _free_endpoints(config, out)
    return config


def _free_endpoints(config: RigConfig, out: Path) -> None:
    """Own Zenoh hub and device endpoints on loopback (the tracker's pty link in DIR)."""
    config.zenoh.hub = f"tcp/127.0.0.1:{_free_port()}"
    config.robot.fri_port = _free_port("udp")
    config.robot.sunrise_port = _free_port()
    config.us.url = f"http://127.0.0.1:{_free_port()}/stream.mjpg"
    config.ft.port = _free_port()
    if not config.tracker.url.startswith("socket://"):
        config.tracker.url = str(out / "ndi-tracker")
    for spec in config.nodes:
        if spec.name == "mock_us" and "igtl_port" in spec.args:
            spec.args = {**spec.args, "igtl_port": _free_port()}


def write_config(run: DemoRun) -> None:
    run.config_path.write_text(dump_config(run.config))


# -- 2. the neutral CBCT and its model --------------------------------------------------------------

def neutral_cbct(config: RigConfig, out: Path, spacing_m: float | None = None) -> tuple[Path, np.ndarray]:
    """Simulates the neutral CBCT (the emulated scanner) and extracts the model; (model dir, T_C_O).
    Reused when DIR already holds the scan and model of the same phantom (re-running a demo)."""
    from spinemotion.fusion.cbct_model import CbctModelParams, extract_model
    from spinemotion.fusion.spine_model import save_model
    from spinemotion.mock_hw import cbct
    from spinemotion.mock_hw.device_world import RigTruth
    from spinemotion.mock_hw.phantom import phantom_from_config

    cbct_dir, model_dir = out / "cbct", out / "model"
    from spinemotion.fusion import cbct_model
    from spinemotion.mock_hw.phantom.cache import source_digest

    # the code that makes the scan and the model is part of the key: a cached model from older code is stale
    key = json.dumps({"anatomy": config.phantom.anatomy, "seed": config.phantom.seed, "spacing_m": spacing_m,
                      "code": source_digest(cbct, cbct_model)})
    stamp = out / "cbct_model.key"
    if stamp.exists() and stamp.read_text() == key and (model_dir / "frames.json").exists():
        return model_dir, np.asarray(json.loads((cbct_dir / "cbct.json").read_text())["T_C_O"], dtype=float)
    phantom = phantom_from_config(config.phantom)
    # the scanner stands where the mock rig puts it: its placement is the simulator's input, and the
    # pipeline only sees what the device writes (the volume and its T_C_O)
    T_O_P = RigTruth().T_O_R @ phantom.T_R_P
    volume = cbct.simulate(phantom, phantom.neutral(), spacing_m=spacing_m, T_O_P=T_O_P,
                           state={"direction": "neutral"})
    paths = volume.write(cbct_dir)
    model, report = extract_model(paths["nifti"], params=CbctModelParams(level_names=list(phantom.levels)))
    save_model(model, model_dir, extra={"extraction": report, "volume": str(paths["nifti"])})
    stamp.write_text(key)
    return model_dir, np.asarray(json.loads((cbct_dir / "cbct.json").read_text())["T_C_O"], dtype=float)


# -- 3. calibration ----------------------------------------------------------------------------------

def probe_calibration_nominal(config: RigConfig) -> np.ndarray:
    """T_F_U from the holder drawing (the robot's tool frame and the image width)."""
    from spinemotion.control.robot_service import image_width_m, nominal_T_F_U
    from spinemotion.drivers.kuka.node import tool_transform

    return nominal_T_F_U(tool_transform(config.robot.tool_xyz, config.robot.tool_rpy), image_width_m(config))


# -- 4. the run: what the scorer hears on the bus -----------------------------------------------------

class Collector:
    """Subscribes what the report needs: scan state, probe force, bend, vertebra poses and (scorer
    only) the emulated phantom's true bend. Callbacks only append (bounded lists)."""

    MAX_SAMPLES = 200_000

    def __init__(self, bus, rig: str, progress: Progress | None = None) -> None:
        from spinemotion.msgs import BendState, RobotState, ScanState, SimPhantomState, VertebraPoses

        self.progress = progress
        self.scan: list[tuple[int, str, str, float]] = []         # stamp, step, status, overall
        self.force: list[tuple[int, float, str]] = []             # stamp, |probe force| N, controller
        self.bend: list[tuple[int, float, int]] = []              # frame stamp, s, frame counter
        self.poses: list = []                                     # VertebraPoses
        self.truth: list[tuple[int, str, float]] = []             # stamp, direction, fraction
        self.warnings: list[str] = []
        self._subs = [
            bus.subscriber("scan/state", ScanState, self._on_scan),
            bus.subscriber("robot/state", RobotState, self._on_robot),
            bus.subscriber("fusion/bend", BendState, self._on_bend),
            bus.subscriber("fusion/vertebrae", VertebraPoses, self._on_poses),
            bus.subscriber(f"spinemotion/{rig}/sim/phantom", SimPhantomState, self._on_truth),
        ]

    def _keep(self, items: list, item) -> None:
        if len(items) < self.MAX_SAMPLES:
            items.append(item)

    def _on_scan(self, msg) -> None:
        self._keep(self.scan, (int(msg.stamp_ns), msg.step, msg.status, float(msg.overall_progress)))
        self.warnings = list(msg.warnings)
        if self.progress is not None:
            text = f"{msg.step} {msg.status}" + (f": {msg.message}" if msg.message else "")
            self.progress("scan", 0.15 + 0.8 * float(msg.overall_progress), text)

    def _on_robot(self, msg) -> None:
        f = msg.probe_force
        self._keep(self.force, (int(msg.stamp_ns), float(np.linalg.norm([f.x, f.y, f.z])), msg.controller))

    def _on_bend(self, msg) -> None:
        self._keep(self.bend, (int(msg.stamp_ns), float(msg.s), int(msg.frame_counter)))

    def _on_poses(self, msg) -> None:
        self._keep(self.poses, msg)

    def _on_truth(self, msg) -> None:
        self._keep(self.truth, (int(msg.stamp_ns), msg.direction, float(msg.fraction)))

    def close(self) -> None:
        for sub in self._subs:
            sub.undeclare()


class StartFusionNode:
    """A protocol step of the demo: once the sweeps are registered, the fusion node starts with them
    (it loads the model and the tracked direction's registration at start-up)."""

    name, weight, direction = "start_fusion", 1.0, ""

    def __init__(self, run: DemoRun, launchers: list, timeout_s: float) -> None:
        self.run_info, self.launchers, self.timeout_s = run, launchers, timeout_s

    def run(self, ctx) -> None:
        from spinemotion.control.protocol import ScanError
        from spinemotion.launch import Launcher

        config = self.run_info.config
        found = {d: ctx.out_dir / f"registration_{d}.json" for d in config.scan.directions}
        found = {d: p for d, p in found.items() if p.exists()}
        if config.fusion.track_direction not in found:
            raise ScanError(f"no registration of {config.fusion.track_direction}: nothing to track")
        config.fusion.model_dir = config.scan.model
        config.fusion.registrations = found
        write_config(self.run_info)
        launcher = Launcher(config, self.run_info.config_path, only=["fusion"],
                            log_dir=self.run_info.out / "logs")
        self.launchers.append(launcher)
        launcher.start()
        try:
            launcher.wait_until_up(self.timeout_s)
        except SpinemotionError as err:
            raise ScanError(f"the fusion node did not come up: {err}") from err
        ctx.alive = ctx.bus.alive_nodes(timeout_s=1.0)
        ctx.report.update(force=True, message="fusion node up")


class ShareNeutralModel:
    """Publishes the neutral CBCT model's vertebra poses on `fusion/vertebrae` (s = 0), as the fusion node
    does when it starts, so that perception labels the sweeps vertebra-wise: the fusion node itself can
    only start once a registration exists, and registration needs the labelled sweeps."""

    name, weight, direction = "share_model", 0.2, ""

    def run(self, ctx) -> None:
        from spinemotion.fusion.node import pose_message
        from spinemotion.msgs import VertebraPose, VertebraPoses

        publisher = ctx.bus.publisher("vertebrae", VertebraPoses, node="fusion")
        for _ in range(3):  # the perception node is up already; three puts against a lost first sample
            now = time.time_ns()
            publisher.put(VertebraPoses(
                stamp_ns=now, published_ns=now, frame_id="C", s=0.0, direction="neutral",
                vertebrae=[VertebraPose(level=lv, T_C_L=pose_message(T))
                           for lv, T in ctx.model.T_C_L0.items()]))
            ctx.control.sleep(0.2)
        publisher.undeclare()


FRI_TRIPS = ("fri_link", "fri_session")  # the robot node's trip kinds of a dropped FRI link


# what a live-tracking hold ended by an FRI drop says next: its retract still running when the re-armed
# attempt starts, or the robot not commanding yet
FRI_AFTERMATH = ("a sweep is in progress", "commanding", "hold on the tracked vertebra ended")


def interrupted_by_fri(err: SpinemotionError) -> bool:
    """Whether a failed robot step ended because the FRI link dropped out of commanding (not a force
    or workspace trip, which the unattended operator must not paper over)."""
    return str(getattr(err, "trip_reason", "")).startswith(FRI_TRIPS) or "FRI" in str(err)


def hold_interrupted_by_fri(err: SpinemotionError) -> bool:
    """`interrupted_by_fri`, or a live-tracking hold that ended in an FRI drop's aftermath; never with
    another trip reported (a force trip ends the hold with "hold on the tracked vertebra ended" too)."""
    trip = str(getattr(err, "trip_reason", "") or "")
    if trip and not trip.startswith(FRI_TRIPS):
        return False
    return interrupted_by_fri(err) or any(sign in str(err) for sign in FRI_AFTERMATH)


class ContactSweep:
    """control's Sweep, with perception recording only while the probe is on the skin (the robot's
    `sweep/sweep` phase): frames of the approach and the retract are uncoupled, carry no anatomy, and
    the U-Net marks a band under the face of such frames as bone (rows 4-6, seen in the demo's MCAP),
    which compounding would put centimetres above the spine. The sweep's cloud goes where control's
    Compound step would put it.

    A sweep that an FRI drop ends (the robot holds, the trip is reported) is done again: the unattended
    operator resets and retracts, as docs/operator.md section 5 says, and sweeps again from the start
    (not the whole scan), up to `MAX_ATTEMPTS` in all, each a warning. On a starved 2-core PC the link
    can miss its deadline, and such a drop ended whole demos. Any other trip ends the scan."""

    weight = 6.0
    MAX_ATTEMPTS = 3

    def __init__(self, direction: str) -> None:
        from spinemotion.control.steps import Sweep

        self.inner = Sweep(direction)
        self.direction, self.name = direction, self.inner.name

    def run(self, ctx) -> None:
        from spinemotion.control.protocol import ScanError
        from spinemotion.control.steps import lift_off

        for attempt in range(1, self.MAX_ATTEMPTS + 1):
            try:
                self._sweep(ctx)
                break
            except ScanError as err:
                if attempt == self.MAX_ATTEMPTS or not interrupted_by_fri(err):
                    raise
                ctx.warn(f"{self.name} interrupted by an FRI drop ({err.trip_reason or err}); reset, "
                         f"retract and sweep again (attempt {attempt + 1} of {self.MAX_ATTEMPTS})")
                EnsureCommanding(f"{self.name} again").run(ctx)
                lift_off(ctx, self.name)
        ctx.results[self.direction]["sweep"]["attempts"] = attempt

    def _sweep(self, ctx) -> None:
        from spinemotion.control.protocol import ScanError
        from spinemotion.control.steps import _call

        if "perception" not in ctx.alive:
            self.inner.run(ctx)
            return
        recording = {"started": False, "cloud": None, "error": None}
        done, watcher_stopping = threading.Event(), threading.Event()

        def watch() -> None:
            while not done.is_set():
                controller = ctx.robot.state.controller if ctx.robot.state else ""
                try:
                    if not recording["started"] and controller == "sweep/sweep":
                        _call(ctx, "perception", "sweep_start", self.name)
                        recording["started"] = True
                    elif recording["started"] and controller != "sweep/sweep" and recording["cloud"] is None:
                        watcher_stopping.set()
                        reply = _call(ctx, "perception", "sweep_stop", self.name, timeout_s=120.0)
                        recording["cloud"] = reply.reason
                        return
                except ScanError as err:
                    recording["error"] = err
                    return
                time.sleep(0.01)

        watcher = threading.Thread(target=watch, name=f"{self.name}-recording", daemon=True)
        watcher.start()
        ctx.alive.discard("perception")  # control's Sweep would start recording at the approach
        try:
            self.inner.run(ctx)
        finally:
            ctx.alive.add("perception")
            deadline = time.monotonic() + 150.0
            while watcher.is_alive() and recording["started"] and time.monotonic() < deadline:
                if ctx.robot.state_age_s() > 2.0 and not watcher_stopping.is_set():
                    break  # no robot/state (the FRI loop ended): the line's end will not be seen
                watcher.join(0.2)  # compounding the frames of the line
            done.set()
            watcher.join(1.0)
        if recording["error"] is not None:
            raise recording["error"]
        if recording["cloud"] is None:
            raise ScanError(f"{self.name}: the probe never reached the force-controlled line (no frames)")
        ctx.results.setdefault(self.direction, {})["cloud"] = recording["cloud"]


class CompoundedDuringSweep:
    """control's Compound step when ContactSweep has compounded already (its cloud is in the results)."""

    weight = 1.0

    def __init__(self, direction: str) -> None:
        self.direction, self.name = direction, f"compound_{direction}"

    def run(self, ctx) -> None:
        from spinemotion.control.steps import Compound

        if not ctx.results.get(self.direction, {}).get("cloud"):
            Compound(self.direction).run(ctx)


class EnsureCommanding:
    """The unattended operator's check before each robot step: when the FRI session has dropped out of
    commanding, re-arm it with robot/cmd/reset and say so as a warning (see `rearm_robot`)."""

    name, weight, direction = "robot_ready", 0.1, ""

    def __init__(self, before: str) -> None:
        self.before = before

    def run(self, ctx) -> None:
        from spinemotion.control.protocol import ScanError

        for _ in range(20):  # a state message in flight: give it a moment before resetting
            if ctx.robot.commanding():
                return
            ctx.control.sleep(0.1)
        try:
            ctx.warn(rearm_robot(ctx.bus, f"before {self.before}"))
        except SpinemotionError as err:
            raise ScanError(f"robot/cmd/reset: {err}") from err
        deadline = time.monotonic() + 20.0
        while not ctx.robot.commanding():
            if time.monotonic() > deadline:
                raise ScanError("the robot is not commanding 20 s after robot/cmd/reset")
            ctx.control.sleep(0.1)


def demo_steps(config: RigConfig, run: DemoRun, launchers: list, timeout_s: float) -> list:
    """The default protocol with the neutral model shared before the sweeps, recording gated on
    contact, and the fusion node started (and the robot checked) before live tracking."""
    from spinemotion.control.protocol import default_steps
    from spinemotion.control.steps import CalibrationCheck

    steps: list = []
    for step in default_steps(config):
        if step.name == "calibration_check":
            # fusion starts with the registrations (StartFusionNode): waiting for it here cost every
            # demo the check's whole 30 s start-up window, and its warning was wrong for the run
            steps.append(CalibrationCheck(started_later=("fusion",)))
        elif step.name.startswith("sweep_"):
            steps += [EnsureCommanding(step.name), ContactSweep(step.direction)]
        elif step.name.startswith("compound_"):
            steps.append(CompoundedDuringSweep(step.direction))
        elif step.name == "live_tracking":
            steps += [StartFusionNode(run, launchers, timeout_s), EnsureCommanding(step.name), step]
        else:
            steps.append(step)
        if step.name == "load_model":
            steps.append(ShareNeutralModel())
    return steps


def run_demo(opts: DemoOptions, progress: Progress | None = None,
             stop: threading.Event | None = None) -> DemoRun:
    """Runs the whole demo; returns where its files are and its results (also in DIR/results.json)."""
    from spinemotion.bus import Bus
    from spinemotion.control.protocol import run_scan
    from spinemotion.fusion.calibration import save_calibration
    from spinemotion.launch import Launcher

    say = progress or (lambda *_: None)
    stop = stop or threading.Event()
    started = time.monotonic()
    out = Path(opts.out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    (out / "session.mcap").unlink(missing_ok=True)
    config = derived_config(opts, out)
    run = DemoRun(out, config, out / "rig.yaml")
    timings: dict[str, float] = {}

    say("cbct", 0.01, "simulating the neutral CBCT and extracting the spine model")
    clock = time.monotonic()
    cbct_home = out
    if opts.cbct_cache is not None:
        phantom_key = f"{Path(config.phantom.anatomy).name}-seed{config.phantom.seed}-{opts.cbct_spacing_m}"
        cbct_home = Path(opts.cbct_cache).resolve() / phantom_key
    model_dir, T_C_O = neutral_cbct(config, cbct_home, opts.cbct_spacing_m)
    timings["cbct_and_model_s"] = time.monotonic() - clock
    calib = out / "calibration"
    config.scan.model = model_dir
    config.calibration.T_C_O = save_calibration(calib / "T_C_O.json", "CBCT device output (cbct.json)", {},
                                                T_C_O)
    config.calibration.T_F_U = save_calibration(calib / "T_F_U.json", "nominal probe holder (drawing)", {},
                                                probe_calibration_nominal(config))
    write_config(run)

    launchers: list[Launcher] = []
    bus = None
    collector = None
    summary: dict = {}
    try:
        say("graph", 0.08, "starting the emulators and device nodes")
        clock = time.monotonic()
        early = [s.name for s in config.nodes if s.name not in GRAPH_NODES_LATE]
        launchers.append(Launcher(config, run.config_path, only=early, log_dir=out / "logs"))
        launchers[0].start()
        launchers[0].wait_until_up(opts.up_timeout_s)
        timings["graph_up_s"] = time.monotonic() - clock
        bus = Bus.from_config(config, "scan")
        collector = Collector(bus, config.rig, say)

        say("hand_eye", 0.1, "hand-eye calibration: robot poses and tracked probe marker")
        clock = time.monotonic()
        T_O_R, residuals = calibrate_hand_eye(bus, config, opts.hand_eye_poses, stop, rearm=True)
        config.calibration.T_O_R = save_calibration(
            calib / "T_O_R.json", "hand-eye (robot_world, emulated rig)", residuals, T_O_R)
        timings["hand_eye_s"] = time.monotonic() - clock
        write_config(run)

        say("graph", 0.14, "starting the perception node")
        launchers.append(Launcher(config, run.config_path, only=["perception"], log_dir=out / "logs"))
        launchers[-1].start()
        launchers[-1].wait_until_up(opts.up_timeout_s)

        clock = time.monotonic()
        steps = demo_steps(config, run, launchers, opts.up_timeout_s)
        summary = run_scan(config, stop, steps, out / "scan", bus)
        timings["scan_s"] = time.monotonic() - clock
    finally:
        say("stop", 0.96, "stopping the node graph")
        if collector is not None:
            collector.close()
        if bus is not None:
            bus.close()
        exit_codes: dict[str, int | None] = {}
        for launcher in reversed(launchers):
            exit_codes.update(launcher.stop())
    timings["total_s"] = time.monotonic() - started
    say("score", 0.97, "scoring against the simulator's truth")
    from spinemotion.control.report import write_report

    run.results = score_run(run, summary, collector, timings, exit_codes)
    run.files["results"] = out / "results.json"
    run.files["results"].write_text(json.dumps(run.results, indent=2, default=str) + "\n")
    run.files["report"] = write_report(run, collector)
    run.files["session"] = out / "session.mcap"
    say("done", 1.0, f"report in {run.files['report']}")
    return run


# -- 5. scoring (the simulator's truth, for the metric only) -------------------------------------------

def _truth_frame(config: RigConfig, T_C_O: np.ndarray):
    """The phantom and its true placement in C (the CBCT's T_C_O with the rig's true T_O_R)."""
    from types import SimpleNamespace

    from spinemotion.mock_hw.device_world import RigTruth
    from spinemotion.mock_hw.phantom import phantom_from_config

    phantom = phantom_from_config(config.phantom)
    return phantom, SimpleNamespace(T_C_P=T_C_O @ RigTruth().T_O_R @ phantom.T_R_P)


class TruthScorer:
    """fusion.evaluation's metric (distance from every true bent-surface vertex to the estimated mesh,
    per moving level), with one distance structure per level in the vertebra's own frame: rigid
    motion keeps distances, so many poses are scored without rebuilding it."""

    def __init__(self, phantom, T_C_P: np.ndarray, model) -> None:
        from spinemotion.fusion.metrics import MeshDistance

        self.phantom, self.T_C_P = phantom, T_C_P
        self.levels = list(phantom.levels[:-1])  # the bottom level is fixed: not scored
        self.distance = {lv: MeshDistance(model.meshes_L[lv]) for lv in self.levels}

    def errors(self, poses_P: dict[str, np.ndarray], poses_C: dict[str, np.ndarray],
               max_points: int | None = None) -> dict[str, np.ndarray]:
        """Per level, metres; `max_points` scores a fixed random subset of the true vertices."""
        from spinemotion.geometry import inv, transform_points

        out = {}
        for level in self.levels:
            vertices_P = np.asarray(self.phantom.anatomy.mesh_in_P(level, poses_P[level]).vertices)
            if max_points is not None and len(vertices_P) > max_points:
                vertices_P = vertices_P[np.random.default_rng(0).choice(len(vertices_P), max_points, False)]
            truth_L = transform_points(inv(poses_C[level]) @ self.T_C_P, vertices_P)
            out[level] = self.distance[level].closest(truth_L)[0]
        return out


def score_registrations(run: DemoRun) -> dict:
    """The paper's Table 1 figures for this run: each direction's registered model vs the true bend."""
    from spinemotion.fusion.calibration import load_transform
    from spinemotion.fusion.evaluation import Trial, aggregate
    from spinemotion.fusion.spine_model import load_model

    config = run.config
    phantom, truth = _truth_frame(config, load_transform(config.calibration.T_C_O))
    scorer = TruthScorer(phantom, truth.T_C_P, load_model(config.scan.model))
    trials, details = [], {}
    for direction in config.scan.directions:
        path = run.out / "scan" / f"registration_{direction}.json"
        if not path.exists():
            continue
        doc = json.loads(path.read_text())
        poses_C = {lv: np.asarray(T, dtype=float) for lv, T in doc["poses_T_C_L"].items()}
        errors = scorer.errors(phantom.pose_at(direction, 1.0), poses_C, max_points=REGISTRATION_POINTS)
        trial = Trial(config.phantom.seed, direction, errors).summary()
        trial["registration_s"] = doc.get("timings_s", {}).get("total")
        kin = doc["kinematic_model"]
        trial["kinematic_model"] = {k: kin[k] for k in ("s_max", "theta_max_deg", "d_max_mm")}
        trial["cloud"] = doc.get("cloud")
        trial["quality"] = doc.get("quality")
        trials.append(trial)
        details[direction] = {"poses_T_C_L": doc["poses_T_C_L"], "cloud": doc.get("cloud")}
    per_vertebra, overall = aggregate(trials)
    return {"experiment": "registration", "anatomy": config.phantom.anatomy, "noise": "emulated rig",
            "path": "node graph", "per_vertebra": per_vertebra, "overall": overall, "trials": trials}


def _window(collector: Collector, step: str) -> tuple[int, int] | None:
    stamps = [s for s, name, _, _ in collector.scan if name == step]
    return (min(stamps), max(stamps)) if stamps else None


def score_tracking(run: DemoRun, collector: Collector, samples: int = 16) -> dict:
    """Rate, latency and drops of live tracking, and the paper's Table 2 figures on sampled poses."""
    from spinemotion.fusion.calibration import load_transform
    from spinemotion.fusion.evaluation import Trial, aggregate
    from spinemotion.fusion.spine_model import load_model

    window = _window(collector, "live_tracking")
    if window is None:
        return {"error": "no live tracking step ran"}
    # tracked poses only: the fusion node's first message (the neutral model) has no source frame
    tracked = [m for m in collector.poses
               if window[0] <= m.stamp_ns <= window[1] and m.published_ns > m.stamp_ns]
    bends = [b for b in collector.bend if window[0] <= b[0] <= window[1]]
    out: dict = {"poses_messages": len(tracked), "window_s": (window[1] - window[0]) * 1e-9}
    if len(tracked) < 2:
        return {**out, "error": "the fusion node published no tracked poses"}
    latency_ms = np.array([(m.published_ns - m.stamp_ns) * 1e-6 for m in tracked])
    span_s = (tracked[-1].stamp_ns - tracked[0].stamp_ns) * 1e-9
    counters = np.array([b[2] for b in bends])
    gaps = np.diff(counters) if len(counters) > 1 else np.array([])
    out.update({
        "frame_to_pose_latency_p50_ms": float(np.percentile(latency_ms, 50)),
        "frame_to_pose_latency_p95_ms": float(np.percentile(latency_ms, 95)),
        "frame_to_pose_latency_max_ms": float(latency_ms.max()),
        "tracking_hz": float((len(tracked) - 1) / span_s) if span_s > 0 else 0.0,
        "dropped_frames": int(np.sum(np.clip(gaps - 1, 0, None))) if len(gaps) else 0,
        "latency_ms": latency_ms.round(2).tolist(),
    })
    config = run.config
    phantom, truth = _truth_frame(config, load_transform(config.calibration.T_C_O))
    scorer = TruthScorer(phantom, truth.T_C_P, load_model(config.scan.model))
    kin_path = config.fusion.registrations.get(config.fusion.track_direction)
    s_max = json.loads(Path(kin_path).read_text())["kinematic_model"]["s_max"] if kin_path else 1.0
    t_true = np.array([t[0] for t in collector.truth], dtype=float)
    f_true = np.array([t[2] if t[1] != "neutral" else 0.0 for t in collector.truth])
    dir_true = [t[1] for t in collector.truth]
    series = []
    for m in tracked:
        fraction = float(np.interp(m.stamp_ns, t_true, f_true)) if len(t_true) else float("nan")
        series.append((m.stamp_ns, m.s / s_max if s_max else float("nan"), fraction))
    out["s_series"] = [[round((t - tracked[0].stamp_ns) * 1e-9, 3), round(s, 4), round(f, 4)]
                       for t, s, f in series]
    trials = []
    for i in np.linspace(0, len(tracked) - 1, min(samples, len(tracked))).astype(int):
        m = tracked[i]
        k = int(np.clip(np.searchsorted(t_true, m.stamp_ns), 0, len(t_true) - 1)) if len(t_true) else None
        direction = dir_true[k] if k is not None else "neutral"
        fraction = series[i][2]
        poses_P = phantom.neutral() if direction == "neutral" else phantom.pose_at(direction, fraction)
        poses_C = {v.level: pose_T(v.T_C_L) for v in m.vertebrae}
        errors = scorer.errors(poses_P, poses_C, max_points=TRACKING_POINTS)
        trial = Trial(config.phantom.seed, m.direction, errors, fraction, extra={"stamp_ns": m.stamp_ns})
        trials.append(trial.summary())
    per_vertebra, overall = aggregate(trials)
    out.update({"experiment": "motion", "anatomy": config.phantom.anatomy, "noise": "emulated rig",
                "path": "node graph", "per_vertebra": per_vertebra, "overall": overall, "trials": trials})
    return out


def sweep_forces(collector: Collector) -> dict[str, dict]:
    """|probe force| over each sweep step (s from the step's start, N)."""
    result = {}
    for step in sorted({name for _, name, _, _ in collector.scan if name.startswith("sweep_")}):
        window = _window(collector, step)
        samples = [(t, f) for t, f, c in collector.force if window[0] <= t <= window[1]]
        if not samples:
            continue
        t0 = samples[0][0]
        forces = np.array([f for _, f in samples])
        contact = forces[forces > 0.5]
        result[step] = {
            "t_s": [round((t - t0) * 1e-9, 3) for t, _ in samples], "force_N": forces.round(3).tolist(),
            "contact_mean_N": float(contact.mean()) if len(contact) else 0.0,
            "contact_sd_N": float(contact.std()) if len(contact) else 0.0,
            "max_N": float(forces.max()),
        }
    return result


def score_run(run: DemoRun, summary: dict, collector: Collector | None, timings: dict,
              exit_codes: dict) -> dict:
    config = run.config
    results: dict = {
        "anatomy": config.phantom.anatomy, "seed": config.phantom.seed, "rig": config.rig,
        "directions": list(config.scan.directions),
        "scan": {k: summary.get(k) for k in ("status", "message", "trip_reason", "warnings", "duration_s")},
        "timings_s": {k: round(v, 1) for k, v in timings.items()},
        "exit_codes": exit_codes,
        "calibration": {name: str(getattr(config.calibration, name)) for name in ("T_C_O", "T_O_R", "T_F_U")},
        "parameters": {"scan": json.loads(config.scan.model_dump_json()),
                       "perception": json.loads(config.perception.model_dump_json()),
                       "fusion": json.loads(config.fusion.model_dump_json()),
                       "phantom": json.loads(config.phantom.model_dump_json())},
    }
    if config.calibration.T_O_R is not None:
        results["calibration"]["hand_eye_residuals"] = json.loads(Path(config.calibration.T_O_R).read_text())[
            "residuals"]
    try:
        results["registration"] = score_registrations(run)
    except (SpinemotionError, OSError, KeyError, ValueError) as err:
        results["registration"] = {"error": f"{type(err).__name__}: {err}"}
    if collector is not None:
        try:
            results["tracking"] = score_tracking(run, collector)
        except (SpinemotionError, OSError, KeyError, ValueError) as err:
            results["tracking"] = {"error": f"{type(err).__name__}: {err}"}
        results["forces"] = sweep_forces(collector)
    return results


# -- bench pipeline: frame -> vertebra poses through the running graph -------------------------------

def measure_pipeline(config: RigConfig, duration_s: float, wait_s: float = 30.0) -> dict:
    """Listens to a running graph's live tracking: frame-to-poses latency (grabber stamp -> fusion's
    published time), tracking rate, frames the grabber sent and frames tracking skipped."""
    from spinemotion.bus import Bus
    from spinemotion.msgs import BendState, UsFrame, VertebraPoses

    poses: list[tuple[int, int]] = []
    counters: list[int] = []
    frames: list[int] = []
    def on_poses(msg: VertebraPoses) -> None:
        if msg.published_ns > msg.stamp_ns:  # a tracked frame (not the neutral model at start-up)
            poses.append((int(msg.stamp_ns), int(msg.published_ns)))

    with Bus.from_config(config, "bench_pipeline") as bus:
        bus.subscriber("fusion/vertebrae", VertebraPoses, on_poses)
        bus.subscriber("fusion/bend", BendState, lambda m: counters.append(int(m.frame_counter)))
        bus.subscriber("us/frame", UsFrame, lambda m: frames.append(int(m.frame_counter)))
        deadline = time.monotonic() + wait_s
        while not poses and time.monotonic() < deadline:
            time.sleep(0.1)
        if not poses:
            raise SpinemotionError(f"no tracked fusion/vertebrae on rig {config.rig!r} within "
                                   f"{wait_s:.0f} s: is a demo in live tracking?")
        for items in (poses, counters, frames):
            items.clear()
        time.sleep(duration_s)
        poses, counters, frames = list(poses), list(counters), list(frames)
    return pipeline_figures(poses, counters, frames, duration_s)


def pipeline_figures(poses: list[tuple[int, int]], counters: list[int], frames: list[int],
                     duration_s: float) -> dict:
    if len(poses) < 2:
        raise SpinemotionError(f"only {len(poses)} tracked poses in {duration_s:.0f} s")
    latency_ms = np.array([(p - s) * 1e-6 for s, p in poses])
    span_s = (poses[-1][0] - poses[0][0]) * 1e-9
    gaps = np.diff(np.array(counters)) if len(counters) > 1 else np.array([1])
    return {
        "frame_to_pose_latency_p50_ms": float(np.percentile(latency_ms, 50)),
        "frame_to_pose_latency_p95_ms": float(np.percentile(latency_ms, 95)),
        "frame_to_pose_latency_max_ms": float(latency_ms.max()),
        "tracking_hz": float((len(poses) - 1) / span_s) if span_s > 0 else 0.0,
        "us_frame_hz": float(len(frames) / duration_s),
        "tracked_frames": len(poses),
        "dropped_frames": int(np.sum(np.clip(gaps - 1, 0, None))),
        "duration_s": duration_s,
    }
