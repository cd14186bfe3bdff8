"""Live tracking on its own, through the node graph, measured: `bench pipeline` and `bench soak`.

Both need the demo's live tracking (probe held on L1 while the emulated phantom bends back and forth,
frames -> perception -> fusion -> `fusion/vertebrae`) but not the scan before it: a finished demo run
(DIR with calibration/, the CBCT model and scan/registration_<direction>.json, e.g. runs/demo) holds
everything live tracking needs. `run_live` takes that run's calibration, model and registration,
starts the whole graph of a demo (emulators, drivers, recorder, perception, fusion) on fresh loopback
ports, runs the protocol's live-tracking steps for the requested time and measures while it runs:

- latency per stage, from stamps along the way: the grabber's frame stamp, the frame's arrival in
  another process (`us/frame`), perception's motion (`perception/l1_motion`), fusion's poses
  (`fusion/vertebrae`, published time) -- arrivals are taken in this process, one bus hop after the
  publisher;
- rates and drops: frames the grabber sent, motions, poses; frames skipped by perception and motions
  skipped by fusion (their health counters), frames the grabber lost (us health);
- per node (soak): RSS from /proc at intervals, FRI late fraction from the robot node's health.

The tracking accuracy is scored as the demo does (`control.demo.score_tracking`, the simulator's truth
used for the metric only).
"""

from __future__ import annotations

import json
import os
import shutil
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from spinemotion.errors import ConfigError, SpinemotionError

NODE_HEALTH_KEYS = {  # node -> health counters the figures read
    "us": ("us_frames", "us_dropped"),
    # the emulator's own count: frames it rendered (30 Hz when it keeps up) against those the grabber got
    # tells a source that could not render from frames lost between the source and the grabber
    "mock_us": ("rendered", "sent", "clock_skipped", "client_skipped"),
    "perception": ("received_frames", "skipped_frames", "frames", "track_steps", "track_invalid",
                   "track_reanchors"),
    "fusion": ("motions", "skipped_motions", "bad_messages"),
    "robot": ("replies", "late_replies", "lost_packets", "timeouts", "cycles"),
    # the F/T sensor's reads: on a starved PC its node can miss the 250 Hz stream for 100 ms and more
    "ft": ("ft_samples", "ft_missing", "ft_timeouts", "ft_reconnects"),
    "recorder": ("recorded", "dropped"),
}


@dataclass
class LiveOptions:
    """What a live-tracking run varies."""

    source: Path = Path("runs/demo")     # a finished demo run: calibration, model, registration
    base_config: Path | None = None      # the rig the fresh graph runs (default configs/mock.yaml), as
    #                                      the demo's --config: the source gives no settings of its own
    out: Path = Path("runs/live")
    duration_s: float = 20.0
    rig: str = "live"
    record: bool = True                  # the recorder node writes DIR/session.mcap, as in the demo
    rss_period_s: float = 10.0
    up_timeout_s: float = 300.0


@dataclass
class LiveMeter:
    """Everything heard on the bus during the run, with this process's arrival times (bounded lists)."""

    MAX = 400_000
    # the nodes' own stamps (published, received) ride along: the same host clock, and none of this
    # process's own delay in hearing a message
    frames: list[tuple[int, ...]] = field(default_factory=list)   # stamp, arrival, counter, published
    motions: list[tuple[int, ...]] = field(default_factory=list)  # frame stamp, arrival, counter,
    #                                                               received by perception, published
    poses: list[tuple[int, ...]] = field(default_factory=list)    # frame stamp, published, arrival,
    #                                                               motion received by fusion
    bends: list[tuple[int, int]] = field(default_factory=list)          # frame stamp, counter
    health: dict[str, list[tuple[int, int, dict]]] = field(default_factory=dict)  # node -> (t, rss, counters)

    def _keep(self, items: list, item) -> None:
        if len(items) < self.MAX:
            items.append(item)

    def subscribe(self, bus, rig: str) -> list:
        from spinemotion.msgs import BendState, NodeHealth, RegionMotion, UsFrame, VertebraPoses

        def on_frame(m) -> None:
            self._keep(self.frames, (int(m.stamp_ns), time.time_ns(), int(m.frame_counter),
                                     int(m.published_ns)))

        def on_motion(m) -> None:
            self._keep(self.motions, (int(m.stamp_ns), time.time_ns(), int(m.frame_counter),
                                      int(m.received_ns), int(m.published_ns)))

        def on_poses(m) -> None:
            if m.published_ns > m.stamp_ns:  # tracked (not the neutral model fusion shares at start)
                self._keep(self.poses, (int(m.stamp_ns), int(m.published_ns), time.time_ns(),
                                        int(m.received_ns)))

        def on_health(m) -> None:
            rows = self.health.setdefault(m.node, [])
            if len(rows) < 10_000:
                rows.append((int(m.stamp_ns), int(m.rss_bytes), dict(m.counters)))

        return [
            bus.subscriber("us/frame", UsFrame, on_frame),
            bus.subscriber("perception/l1_motion", RegionMotion, on_motion),
            bus.subscriber("fusion/vertebrae", VertebraPoses, on_poses),
            bus.subscriber("fusion/bend", BendState, lambda m: self._keep(
                self.bends, (int(m.stamp_ns), int(m.frame_counter)))),
            bus.subscriber(f"spinemotion/{rig}/*/health", NodeHealth, on_health),
        ]


# -- the run -------------------------------------------------------------------------------------------

def live_config(opts: LiveOptions, out: Path):
    """The demo's rig config for this run, with the source run's calibration, model and registration.

    Every setting (perception, fusion, nodes' args) comes from `opts.base_config`, as for a demo, and
    not from the source's rig.yaml: that file freezes the defaults of the code that made it, and a
    source kept for comparing builds would otherwise measure its own build's settings."""
    from spinemotion.config import load_config
    from spinemotion.control.demo import DemoOptions, derived_config

    source = Path(opts.source).resolve()
    try:
        src = load_config(source / "rig.yaml")
    except (OSError, SpinemotionError) as err:
        raise ConfigError(f"{source}: not a finished demo run (rig.yaml): {err}") from err
    direction = src.fusion.track_direction
    registration = source / "scan" / f"registration_{direction}.json"
    model = Path(src.scan.model) if src.scan.model is not None else source / "model"
    missing = [p for p in (registration, model / "frames.json") if not p.exists()]
    missing += [name for name in ("T_C_O", "T_O_R", "T_F_U") if getattr(src.calibration, name) is None]
    if missing:
        raise ConfigError(f"{source}: a finished demo run needs {', '.join(map(str, missing))}")
    if opts.base_config is not None and not Path(opts.base_config).is_file():
        raise ConfigError(f"{opts.base_config}: base rig config not found")
    config = derived_config(DemoOptions(out=out, anatomy=src.phantom.anatomy, seed=src.phantom.seed,
                                        base_config=opts.base_config, directions=[direction],
                                        tracking_duration_s=opts.duration_s, rig=opts.rig,
                                        free_ports=True), out)
    if not opts.record:
        config.nodes = [spec for spec in config.nodes if spec.name != "recorder"]
    (out / "calibration").mkdir(parents=True, exist_ok=True)
    for name in ("T_C_O", "T_O_R", "T_F_U"):
        path = out / "calibration" / f"{name}.json"
        shutil.copyfile(getattr(src.calibration, name), path)
        setattr(config.calibration, name, path)
    (out / "scan").mkdir(parents=True, exist_ok=True)
    shutil.copyfile(registration, out / "scan" / registration.name)
    config.scan.model = config.fusion.model_dir = model
    config.fusion.registrations = {direction: out / "scan" / registration.name}
    return config


class RearmedLiveTracking:
    """control's LiveTracking for the measured time, re-armed when the FRI session drops out of commanding
    (on a starved 2-core PC the link can miss its 100 ms deadline; the robot then holds until an
    operator's reset, which the unattended operator gives, as in the demo). Each re-arm is a warning
    and counted; a soak reports them rather than ending at the first. Any other trip (force,
    workspace) ends the run: the re-arm is for the 2-core PC's link, never for a hold that went wrong."""

    name, weight, direction = "live_tracking", 3.0, ""
    MAX_REARMS = 60  # a 30-minute soak on a loaded PC: each one is reported

    def __init__(self) -> None:
        self.rearms = 0

    def run(self, ctx) -> None:
        from spinemotion.control.demo import EnsureCommanding, hold_interrupted_by_fri
        from spinemotion.control.protocol import ScanError
        from spinemotion.control.steps import LiveTracking

        scan = ctx.config.scan
        deadline = time.monotonic() + scan.tracking_duration_s
        while True:
            scan.tracking_duration_s = max(1.0, deadline - time.monotonic())
            EnsureCommanding("live_tracking").run(ctx)
            try:
                LiveTracking().run(ctx)
                return
            except ScanError as err:
                near_end = deadline - time.monotonic() < 5.0
                if not hold_interrupted_by_fri(err) or self.rearms >= self.MAX_REARMS or near_end:
                    raise
                self.rearms += 1
                ctx.warn(f"live tracking interrupted ({err}); re-armed, tracking again ({self.rearms})")
                ctx.control.sleep(2.0)  # the retract of the interrupted attempt ends its sweep first


class RobotUp:
    """Waits for the robot node's first state (a just-started graph on a loaded PC can take minutes to
    connect FRI) and re-arms it once if it does not command, before the calibration check's 30 s."""

    name, weight, direction = "robot_up", 0.1, ""

    def __init__(self, timeout_s: float = 180.0) -> None:
        self.timeout_s = timeout_s

    def run(self, ctx) -> None:
        from spinemotion.control.demo import EnsureCommanding
        from spinemotion.control.protocol import ScanError

        deadline = time.monotonic() + self.timeout_s
        while ctx.robot.state is None:
            if time.monotonic() > deadline:
                raise ScanError(f"no robot/state within {self.timeout_s:.0f} s of the graph coming up")
            ctx.control.sleep(0.2)
        EnsureCommanding("calibration_check").run(ctx)


def live_steps() -> list:
    """The protocol's steps that live tracking needs: the rig ready, the model, neutral, the hold."""
    from spinemotion.control.steps import BendPhantom, CalibrationCheck, LoadModel

    return [RobotUp(), CalibrationCheck(), LoadModel(), BendPhantom("neutral"), RearmedLiveTracking()]


def run_live(opts: LiveOptions, progress: Callable[[str], None] | None = None,
             stop: threading.Event | None = None) -> dict:
    """Runs live tracking through the graph; returns the measured figures (also DIR/live.json)."""
    from spinemotion.bus import Bus
    from spinemotion.control.demo import Collector, DemoRun, score_tracking, write_config
    from spinemotion.control.protocol import run_scan
    from spinemotion.launch import Launcher

    say = progress or (lambda _msg: None)
    stop = stop or threading.Event()
    out = Path(opts.out).resolve()
    out.mkdir(parents=True, exist_ok=True)
    (out / "session.mcap").unlink(missing_ok=True)
    config = live_config(opts, out)
    run = DemoRun(out, config, out / "rig.yaml")
    write_config(run)
    meter, rss, speed = LiveMeter(), RssSampler(), SpeedProbe()
    launcher = bus = collector = None
    summary: dict = {}
    subs: list = []
    started = time.monotonic()
    try:
        say("starting the node graph")
        launcher = Launcher(config, run.config_path, log_dir=out / "logs")
        launcher.start()
        launcher.wait_until_up(opts.up_timeout_s)
        bus = Bus.from_config(config, "live_meter")
        collector = Collector(bus, config.rig)
        subs = meter.subscribe(bus, config.rig)
        rss.start({name: node.process.pid for name, node in launcher.nodes.items()}, opts.rss_period_s)
        speed.start()
        say(f"graph up after {time.monotonic() - started:.0f} s; live tracking for {opts.duration_s:g} s")
        summary = run_scan(config, stop, live_steps(), out / "scan", bus)
    finally:
        rss.stop()
        speed.stop()
        for sub in subs:
            sub.undeclare()
        if collector is not None:
            collector.close()
        if bus is not None:
            bus.close()
        stop_started = time.monotonic()
        exit_codes = launcher.stop() if launcher is not None else {}
        stop_s = time.monotonic() - stop_started
    say("scoring")
    from spinemotion.control.demo import _window

    window = _window(collector, "live_tracking") if collector is not None else None
    result = {
        "scan": {k: summary.get(k) for k in ("status", "message", "trip_reason", "warnings")},
        "source": str(Path(opts.source).resolve()), "base_config": _base_config_name(opts.base_config),
        "duration_s": opts.duration_s,
        "exit_codes": exit_codes, "graph_stop_s": round(stop_s, 2),
        **live_figures(meter, window),
        "rss": rss.figures(window, warmup_s=min(60.0, 0.1 * opts.duration_s)),
        "rss_warmup_s": min(60.0, 0.1 * opts.duration_s),
        "speed_probe": speed.figures(window),
    }
    tracked = _in(meter.poses, window)
    if len(tracked):
        speed.per_minute(result["per_minute"], int(tracked[0, 0]))
    try:
        # four sampled poses a minute (at least the demo's 16): enough to see a long hold drift
        samples = max(16, round(opts.duration_s / 15))
        tracking = score_tracking(run, collector, samples) if collector is not None else {}
        result["accuracy"] = {k: tracking[k] for k in ("overall", "per_vertebra", "error") if k in tracking}
        add_error_per_minute(result["per_minute"], tracking.get("trials", []))
    except (SpinemotionError, OSError, KeyError, ValueError) as err:
        result["accuracy"] = {"error": f"{type(err).__name__}: {err}"}
    (out / "live.json").write_text(json.dumps(result, indent=2, default=str) + "\n")
    return result


def _base_config_name(base: Path | None) -> str:
    from spinemotion.cli import default_config_path

    if base is not None:
        return str(Path(base).resolve())
    default = default_config_path()
    return str(default) if default is not None else "the in-code mock rig"


# -- the figures -----------------------------------------------------------------------------------------

def _percentiles(values_ms: np.ndarray, qs=(50, 95, 99)) -> dict[str, float | None]:
    if len(values_ms) == 0:
        return {f"p{q}_ms": None for q in qs} | {"max_ms": None}
    return {f"p{q}_ms": round(float(np.percentile(values_ms, q)), 2) for q in qs} | {
        "max_ms": round(float(values_ms.max()), 2)}


def _delay_ms(rows: np.ndarray) -> np.ndarray:
    """Arrival minus stamp of (stamp, arrival, ...) rows, ms."""
    return (rows[:, 1] - rows[:, 0]) * 1e-6 if len(rows) else np.array([])


def _since_stamp_ms(rows: np.ndarray, column: int) -> np.ndarray:
    """A node's own stamp (in `column`) minus the frame's stamp, ms; rows without it (a node that
    does not stamp, 0) are left out."""
    if len(rows) == 0 or rows.shape[1] <= column:
        return np.array([])
    kept = rows[rows[:, column] > 0]
    return (kept[:, column] - kept[:, 0]) * 1e-6


def _in(rows: list[tuple], window: tuple[int, int] | None) -> np.ndarray:
    a = np.array(rows, dtype=np.int64).reshape(-1, len(rows[0]) if rows else 1)
    if window is None or len(a) == 0:
        return a
    return a[(a[:, 0] >= window[0]) & (a[:, 0] <= window[1])]


def _counter_delta(meter: LiveMeter, node: str, key: str, window: tuple[int, int] | None) -> int | None:
    """A health counter's growth over the window, read between its samples at the window's ends.

    Each node publishes its health once a second at its own phase, so the first and last samples in
    the window are up to a second off its ends, differently for each node: the emulated US machine's
    frames sent and the grabber's frames delivered differed by 41 in soak 29, none lost."""
    samples = np.array([(t, c[key]) for t, _, c in meter.health.get(node, []) if key in c], dtype=float)
    if len(samples) < 2:
        return None
    if window is None:
        return int(samples[-1, 1] - samples[0, 1])
    start, end = np.interp(window, samples[:, 0], samples[:, 1])  # ends beyond the samples: clamped
    return round(float(end - start))


def live_figures(meter: LiveMeter, window: tuple[int, int] | None) -> dict:
    """Latency per stage, rates and drops over the live-tracking window (frame stamps inside it)."""
    frames, motions, poses = _in(meter.frames, window), _in(meter.motions, window), _in(meter.poses, window)
    bends = _in(meter.bends, window)
    span_s = (window[1] - window[0]) * 1e-9 if window else 0.0
    out: dict = {"window_s": round(span_s, 2), "frames": len(frames), "motions": len(motions),
                 "poses": len(poses)}
    total_ms = (poses[:, 1] - poses[:, 0]) * 1e-6 if len(poses) else np.array([])
    out["frame_to_pose_latency_p50_ms"] = _percentiles(total_ms)["p50_ms"]
    out["frame_to_pose_latency_p95_ms"] = _percentiles(total_ms)["p95_ms"]
    out["frame_to_pose_latency_p99_ms"] = _percentiles(total_ms)["p99_ms"]
    out["frame_to_pose_latency_max_ms"] = _percentiles(total_ms)["max_ms"]
    if len(poses) >= 2:
        out["tracking_hz"] = round(float((len(poses) - 1) / ((poses[-1, 0] - poses[0, 0]) * 1e-9)), 2)
    else:
        out["tracking_hz"] = 0.0
    out["us_frame_hz"] = round(len(frames) / span_s, 2) if span_s > 0 else None
    out["stages_ms"] = {  # arrivals in this process: each includes one more bus hop
        "grabber_to_bus": _percentiles(_delay_ms(frames)),
        "frame_to_motion": _percentiles(_delay_ms(motions)),
        "frame_to_poses_published": _percentiles(total_ms),
    }
    # where a frame's latency goes, by the nodes' own stamps: each figure is from the frame's stamp to
    # that event (cumulative), so a stage's share is the step from the figure before
    out["stages_by_node_ms"] = {
        "grabber_published": _percentiles(_since_stamp_ms(frames, 3)),
        "perception_received": _percentiles(_since_stamp_ms(motions, 3)),
        "motion_published": _percentiles(_since_stamp_ms(motions, 4)),
        "fusion_received": _percentiles(_since_stamp_ms(poses, 3)),
        "poses_published": _percentiles(total_ms),
    }
    untracked = untracked_frames(bends)
    out["frames_not_tracked"] = int(untracked[:, 1].sum()) if len(bends) > 1 else None
    span_frames = int(bends[-1, 1] - bends[0, 1]) if len(bends) > 1 else 0
    out["frames_not_tracked_fraction"] = (round(out["frames_not_tracked"] / max(1, span_frames), 4)
                                          if len(bends) > 1 else None)
    out["counters"] = {node: {k: _counter_delta(meter, node, k, window) for k in keys}
                       for node, keys in NODE_HEALTH_KEYS.items()}
    robot = out["counters"]["robot"]
    if robot.get("replies"):
        out["fri_late_fraction"] = round(robot["late_replies"] / robot["replies"], 6)
        out["fri_lost_fraction"] = round(robot["lost_packets"] / robot["replies"], 6)
    else:
        out["fri_late_fraction"] = out["fri_lost_fraction"] = None
    out["per_minute"] = per_minute(poses, frames, untracked)
    # the most the recorder's writer ever had waiting (a starved writer's queue is held memory), and
    # how often a drained backlog's heap was handed back
    recorder = [c for _, _, c in meter.health.get("recorder", []) if "max_queued_kb" in c]
    out["recorder_max_queued_kb"] = recorder[-1]["max_queued_kb"] if recorder else None
    out["recorder_heap_trims"] = recorder[-1].get("heap_trims") if recorder else None
    return out


def untracked_frames(bends: np.ndarray) -> np.ndarray:
    """(stamp ns, frames) of every gap in fusion/bend's frame counters: the frames between two bend
    estimates that never became one, stamped with the frame after the gap."""
    if len(bends) < 2:
        return np.zeros((0, 2), dtype=np.int64)
    missing = np.diff(bends[:, 1]) - 1
    at = np.nonzero(missing > 0)[0]
    return np.stack([bends[at + 1, 0], missing[at]], axis=1).astype(np.int64)


def per_minute(poses: np.ndarray, frames: np.ndarray, untracked: np.ndarray | None = None) -> list[dict]:
    """Latency p99, rates and (given `untracked_frames`) frames not tracked per minute (by frame stamp):
    where in a long run the drops were.

    The last minute is partial: both rates count up to the last pose only (frames grabbed after it
    once gave a last minute of 541 frames/s)."""
    if len(poses) == 0:
        return []
    t0 = poses[0, 0]
    rows = []
    for k in range(int((poses[-1, 0] - t0) // 60e9) + 1):
        lo, hi = t0 + int(k * 60e9), min(t0 + int((k + 1) * 60e9), poses[-1, 0] + 1)
        p = poses[(poses[:, 0] >= lo) & (poses[:, 0] < hi)]
        f = frames[(frames[:, 0] >= lo) & (frames[:, 0] < hi)] if len(frames) else frames
        span = min(60.0, (hi - lo) * 1e-9) or 1.0
        lat = (p[:, 1] - p[:, 0]) * 1e-6
        rows.append({"minute": k, "poses": len(p), "tracking_hz": round(len(p) / span, 2),
                     "us_frame_hz": round(len(f) / span, 2),
                     "latency_p50_ms": round(float(np.percentile(lat, 50)), 2) if len(lat) else None,
                     "latency_p99_ms": round(float(np.percentile(lat, 99)), 2) if len(lat) else None})
        if untracked is not None:
            in_minute = (untracked[:, 0] >= lo) & (untracked[:, 0] < hi)
            rows[-1]["frames_not_tracked"] = int(untracked[in_minute, 1].sum())
    return rows


def add_error_per_minute(rows: list[dict], trials: list[dict]) -> None:
    """Adds `error_median_mm` (median over that minute's sampled poses of their median vertebra
    error, or None) to `per_minute`'s rows: how tracking drifts over a long hold. Minutes count from
    the first sampled pose, which is the first tracked one (per_minute's own start, give or take the
    neutral model's message)."""
    if not rows or not trials:
        return
    t0 = min(t["stamp_ns"] for t in trials if "stamp_ns" in t)
    by_minute: dict[int, list[float]] = {}
    for t in trials:
        by_minute.setdefault(int((t["stamp_ns"] - t0) // 60e9), []).append(t["overall"]["median_mm"])
    for row in rows:
        errors = by_minute.get(row["minute"])
        row["error_median_mm"] = round(float(np.median(errors)), 3) if errors else None


class _Periodic:
    """Calls `_sample()` in a daemon thread now and every `period_s` until `stop()`."""

    def __init__(self, name: str) -> None:
        self._name = name
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def _sample(self) -> None:
        raise NotImplementedError

    def _every(self, period_s: float) -> None:
        def loop() -> None:
            while True:
                self._sample()
                if self._stop.wait(period_s):
                    return

        self._thread = threading.Thread(target=loop, name=self._name, daemon=True)
        self._thread.start()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=5.0)


class RssSampler(_Periodic):
    """Resident memory and CPU time of every node process from /proc at a fixed period (own thread).

    VmRSS and RssAnon both: VmRSS also counts mapped file pages (libraries, models), which reclaim may
    drop and faults bring back (the shared test VM runs DAMON pageout), so it moves without the heap
    changing; RssAnon is the heap (malloc, Python, numpy, upb arenas), where a leak shows.
    """

    def __init__(self) -> None:
        super().__init__("rss-sampler")
        # node -> (time ns, rss bytes, cpu ns, anonymous rss bytes)
        self.samples: dict[str, list[tuple[int, int, int, int]]] = {}
        self._pids: dict[str, int] = {}

    def start(self, pids: dict[str, int], period_s: float) -> None:
        self._pids = dict(pids)
        self._every(period_s)

    def _sample(self) -> None:
        now = time.time_ns()
        for name, pid in self._pids.items():
            rss, cpu, anon = proc_rss_bytes(pid), proc_cpu_ns(pid), proc_rss_bytes(pid, "RssAnon")
            rows = self.samples.setdefault(name, [])
            if rss is not None and cpu is not None and anon is not None and len(rows) < 100_000:
                rows.append((now, rss, cpu, anon))

    def figures(self, window: tuple[int, int] | None, warmup_s: float = 0.0) -> dict[str, dict]:
        """Per node: RSS at the start and end of the window (after `warmup_s` in it: the first frames
        allocate the flow, the observer table, buffers filling to their bound), growth, the fitted
        slope per minute, the same for RssAnon (`anon_*`), and the CPU the node used over the window
        (percent of one core)."""
        out = {}
        for name, samples in self.samples.items():
            a = np.array(samples, dtype=np.int64)
            if window is not None:
                start = window[0] + int(warmup_s * 1e9)
                inside = a[(a[:, 0] >= start) & (a[:, 0] <= window[1])]
                a = inside if len(inside) >= 2 else a
            if len(a) < 2:
                continue
            minutes = (a[:, 0] - a[0, 0]) / 60e9
            out[name] = {"start_mb": round(a[0, 1] / 2**20, 1), "end_mb": round(a[-1, 1] / 2**20, 1),
                         "growth_mb": round((a[-1, 1] - a[0, 1]) / 2**20, 1),
                         "slope_mb_per_min": round(_slope_mb_per_min(minutes, a[:, 1]), 3),
                         "anon_growth_mb": round((a[-1, 3] - a[0, 3]) / 2**20, 1),
                         "anon_slope_mb_per_min": round(_slope_mb_per_min(minutes, a[:, 3]), 3),
                         "samples": len(a),
                         "cpu_percent": round(100.0 * (a[-1, 2] - a[0, 2]) / max(1, a[-1, 0] - a[0, 0]), 1)}
        return out


class SpeedProbe(_Periodic):
    """How fast the machine ran: the CPU time of one fixed piece of numpy work, every `period_s`.

    The shared VM's speed swings from one run to the next (the same nodes take 155 or 190 % of a
    core for the same frames) without any steal time in /proc/stat, so two runs compare fairly only
    at a similar probe time. The work is single-threaded numpy (no pool to share), timed in this
    thread's CPU time, so waiting for a core does not count; the least of three repeats is kept."""

    def __init__(self) -> None:
        super().__init__("speed-probe")
        rng = np.random.default_rng(0)
        self._values = rng.standard_normal(100_000)
        self._image = rng.random((256, 256)).astype(np.float32)
        self.samples: list[tuple[int, float]] = []  # (time ns, ms)

    def work_ms(self) -> float:
        best = np.inf
        for _ in range(3):
            start = time.thread_time_ns()
            np.sort(self._values)
            for _ in range(4):
                np.log10(np.maximum(self._image, np.float32(1e-6)))
                np.sqrt(self._image * self._image + self._image)
            best = min(best, (time.thread_time_ns() - start) / 1e6)
        return float(best)

    def start(self, period_s: float = 5.0) -> None:
        self._every(period_s)

    def _sample(self) -> None:
        if len(self.samples) < 100_000:
            self.samples.append((time.time_ns(), self.work_ms()))

    def figures(self, window: tuple[int, int] | None) -> dict:
        """The probe's median, least and most over the window (ms; lower is a faster machine)."""
        ms = np.array([v for t, v in self.samples if window is None or window[0] <= t <= window[1]])
        if len(ms) == 0:
            return {"samples": 0}
        return {"samples": len(ms), "p50_ms": round(float(np.median(ms)), 2),
                "min_ms": round(float(ms.min()), 2), "max_ms": round(float(ms.max()), 2)}

    def per_minute(self, rows: list[dict], t0_ns: int) -> None:
        """Adds `speed_probe_ms` (the median) to each per-minute row that started at `t0_ns`."""
        for k, row in enumerate(rows):
            lo, hi = t0_ns + int(k * 60e9), t0_ns + int((k + 1) * 60e9)
            ms = [v for t, v in self.samples if lo <= t < hi]
            row["speed_probe_ms"] = round(float(np.median(ms)), 2) if ms else None


def _slope_mb_per_min(minutes: np.ndarray, nbytes: np.ndarray) -> float:
    """Least-squares growth rate of a memory series (0 for a series without time span)."""
    return float(np.polyfit(minutes, nbytes / 2**20, 1)[0]) if minutes[-1] > 0 else 0.0


def proc_cpu_ns(pid: int) -> int | None:
    """User + system CPU time of a process from /proc/<pid>/stat; None once it has gone."""
    try:
        with open(f"/proc/{pid}/stat") as stat:
            fields = stat.read().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) * 1_000_000_000 // os.sysconf("SC_CLK_TCK")
    except (OSError, ValueError, IndexError):
        return None


def proc_rss_bytes(pid: int, field: str = "VmRSS") -> int | None:
    """VmRSS (or another kB field: RssAnon) of a process from /proc/<pid>/status; None once it has gone."""
    try:
        with open(f"/proc/{pid}/status") as status:
            for line in status:
                if line.startswith(field + ":"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError):
        return None
    return None
