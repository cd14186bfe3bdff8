"""`spinemotion bench fri`: the FRI client against the robot emulator, each in its own process.

The client process runs the robot node's loop as the node runs it (FriClient in a thread with the
Ruckig trajectory controller moving the arm back and forth, the state estimator after each send,
a decimated state message built as for `robot/state`); the emulator process plays the controller
and measures, for every monitoring message, the time until the kernel received the answer
(SO_TIMESTAMPNS). Figures are taken over `duration_s` once the session is COMMANDING_ACTIVE.
"""

from __future__ import annotations

import multiprocessing as mp
import os
import threading
import time
from typing import Any

import numpy as np

WARMUP_S = 1.0


def _client_main(conn: Any, sunrise: tuple[str, int], period_s: float, priority: int,
                 cpus: list[int]) -> None:
    """Child process: the robot loop, moving until the parent says stop; then its statistics."""
    from spinemotion.control.kinematics import LbrModel
    from spinemotion.drivers.kuka.client import FriClient
    from spinemotion.drivers.kuka.controllers import JointTrajectoryController, StateEstimator
    from spinemotion.drivers.kuka.node import _fill_pose
    from spinemotion.drivers.kuka.realtime import apply_realtime, prefer_loop_thread
    from spinemotion.drivers.kuka.sunrise import SunriseChannel
    from spinemotion.msgs import RobotState

    if priority > 1:  # the main thread holds the interpreter lock at times: keep it from being preempted
        apply_realtime(priority - 1)
    model = LbrModel()
    trajectory = JointTrajectoryController(model.v_max, velocity_scale=0.5)
    client = FriClient(port=0, controller_host="127.0.0.1", controllers=[trajectory],
                       max_joint_step_rad=2.0 * period_s, q_min=model.q_min, q_max=model.q_max).open()
    estimator = StateEstimator(LbrModel())
    client.add_estimator(estimator)
    message = RobotState()

    def build_state(state: Any, command: Any) -> None:  # what the node does before its Zenoh put
        message.stamp_ns = state.stamp_ns
        message.joint_position[:] = state.q_measured.tolist()
        message.external_torque[:] = state.tau_external.tolist()
        _fill_pose(message.T_R_F, estimator.T_R_F)
        message.SerializeToString()

    client.add_observer(build_state, every=10)
    stop = threading.Event()
    notes: list[str] = []

    def loop() -> None:
        prefer_loop_thread()
        notes.extend(apply_realtime(priority, cpus))
        client.run(stop)

    thread = threading.Thread(target=loop, name="fri-loop", daemon=True)
    thread.start()
    client.wait_ready()
    error = ""
    with SunriseChannel(*sunrise) as channel:
        try:
            channel.fri_start("127.0.0.1", client.port, period_s, timeout_s=20.0)
        except Exception as err:  # reported to the parent, which prints it
            error = str(err)
        conn.send({"active": not error, "error": error})
        home = client.state.q_measured.copy()
        targets = [home + np.radians([20.0, 10.0, -15.0, 10.0, 20.0, -15.0, 30.0]), home]
        i = 0
        while not error and not conn.poll(0.05):
            if not trajectory.moving and client.active:
                trajectory.request(targets[i % 2])
                i += 1
        if not error:
            conn.recv()
        stop.set()
        thread.join(timeout=2.0)
        stats = client.stats
        conn.send({
            "client_processing_us": dict(zip(("p50", "p99", "p999"), stats.processing_percentiles_us(),
                                             strict=True)),
            "client_counters": stats.counters(), "client_realtime": notes, "moves": i,
        })


def run_period(period_ms: int, duration_s: float, priority: int, pin: bool) -> dict[str, Any]:
    """One period: emulator and client processes, the measured window, the figures."""
    from spinemotion.mock_hw.kuka.process import EmulatorOptions, EmulatorProcess

    emulator_cpus, client_cpus = ([0], [1]) if pin and (os.cpu_count() or 1) > 1 else ([], [])
    ctx = mp.get_context("spawn")
    with EmulatorProcess(EmulatorOptions(realtime_priority=priority, cpus=emulator_cpus)) as emulator:
        conn, child = ctx.Pipe()
        proc = ctx.Process(target=_client_main, name="fri-client",
                           args=(child, emulator.sunrise_address, period_ms * 1e-3, priority, client_cpus))
        proc.start()
        try:
            started = conn.recv() if conn.poll(60.0) else {"active": False, "error": "client did not start"}
            if not started["active"]:
                return {"period_ms": period_ms, "error": started["error"]}
            time.sleep(WARMUP_S)
            emulator.stats(reset=True)
            load_before = os.getloadavg()
            time.sleep(duration_s)
            stats = emulator.stats()
            load_after = os.getloadavg()
            conn.send("stop")
            client = conn.recv() if conn.poll(30.0) else {}
        finally:
            proc.join(timeout=10.0)
            if proc.is_alive():
                proc.kill()
    return _figures(period_ms, duration_s, stats, client, load_before, load_after)


def _figures(period_ms: int, duration_s: float, stats: dict[str, Any], client: dict[str, Any],
             load_before: tuple[float, ...], load_after: tuple[float, ...]) -> dict[str, Any]:
    latencies_us = stats["latencies_ns"] / 1e3
    expected = max(1, int(stats["expected"]))
    p50, p99, p999 = (np.percentile(latencies_us, [50, 99, 99.9]) if latencies_us.size else [np.nan] * 3)
    return {
        "period_ms": period_ms,
        "duration_s": duration_s,
        "cycles": int(stats["expected"]),
        "late_fraction": (expected - int(stats["in_time"])) / expected,
        "late": int(stats["late"]),
        "missing": int(stats["missing"]),
        "reply_latency_p50_us": float(p50),
        "reply_latency_p99_us": float(p99),
        "reply_latency_p999_us": float(p999),
        "reply_latency_max_us": float(latencies_us.max()) if latencies_us.size else float("nan"),
        "max_gap_ms": stats["max_command_gap_ns"] / 1e6,
        "max_send_gap_ms": stats["max_send_gap_ns"] / 1e6,
        "emulator_overruns": int(stats["overruns"]),
        "session_at_end": stats["session"],
        "session_error": stats["error"],
        "emulator_realtime": stats.get("realtime", []),
        **client,
        "loadavg_before": list(load_before),
        "loadavg_after": list(load_after),
    }


def run_bench(duration_s: float = 60.0, periods_ms: tuple[int, ...] = (1, 2, 5), priority: int = 80,
              pin: bool = False) -> dict[str, Any]:
    """All periods; the top level carries the first period's figures (the 1 ms goal)."""
    runs = [run_period(p, duration_s, priority, pin) for p in periods_ms]
    head = runs[0]
    keys = ("cycles", "late_fraction", "reply_latency_p50_us", "reply_latency_p99_us",
            "reply_latency_p999_us", "max_gap_ms")
    result: dict[str, Any] = {"bench": "fri", "period_ms": head["period_ms"]}
    result.update({k: head.get(k) for k in keys})
    result["goal"] = {"late_fraction_max": 0.001, "reply_latency_p999_us_max": 500.0, "period_ms": 1}
    if "late_fraction" in head:
        result["goal_met"] = bool(head["late_fraction"] <= 0.001 and head["reply_latency_p999_us"] <= 500.0)
    result["realtime_priority"] = priority
    result["pinned"] = pin
    result["runs"] = runs
    return result


def run_force_eval(force_n: float = 10.0, settle_s: float = 1.5, window_s: float = 2.0,
                   period_ms: int = 1, priority: int = 80) -> dict[str, Any]:
    """Probe-force estimate against a known force in the emulator: a constant 10 N on the probe, then a
    gelatin plane pressed to about the same force (its true force from the emulator, for scoring only)."""
    from spinemotion.control.kinematics import PROBE, LbrModel
    from spinemotion.drivers.kuka.base import HoldController
    from spinemotion.drivers.kuka.client import FriClient
    from spinemotion.drivers.kuka.controllers import StateEstimator
    from spinemotion.drivers.kuka.realtime import apply_realtime, prefer_loop_thread
    from spinemotion.drivers.kuka.sunrise import SunriseChannel
    from spinemotion.mock_hw.kuka.process import EmulatorOptions, EmulatorProcess

    model = LbrModel()
    estimator = StateEstimator(LbrModel())
    with EmulatorProcess(EmulatorOptions(realtime_priority=priority)) as emulator:
        client = FriClient(port=0, controller_host="127.0.0.1", controllers=[HoldController()],
                           q_min=model.q_min, q_max=model.q_max).open()
        client.add_estimator(estimator)
        stop = threading.Event()

        def loop() -> None:
            prefer_loop_thread()
            apply_realtime(priority)
            client.run(stop)

        thread = threading.Thread(target=loop, name="fri-loop", daemon=True)
        thread.start()
        client.wait_ready()
        try:
            with SunriseChannel(*emulator.sunrise_address) as channel:
                channel.fri_start("127.0.0.1", client.port, period_ms * 1e-3, timeout_s=20.0)
                applied = np.array([0.0, 0.0, force_n])
                emulator.apply_force(applied)
                constant = _sample_errors(estimator, lambda: applied, settle_s, window_s)
                probe_z = model.fk(client.state.q_measured, PROBE)[2, 3]
                emulator.set_plane(probe_z + force_n / 2500.0 * 1.1, stiffness=2500.0)
                plane = _sample_errors(estimator, lambda: emulator.stats()["force_R"], settle_s, window_s)
                truth = emulator.stats()["force_R"]
                channel.fri_stop()
        finally:
            stop.set()
            thread.join(timeout=2.0)
            client.close()
    return {
        "eval": "robot_force",
        "applied_force_n": force_n,
        "constant_force": constant,
        "gelatin_plane": {**plane, "true_force_n": float(np.linalg.norm(truth))},
        "tolerance_n": 0.5,
        "within_tolerance": bool(constant["error_max_n"] <= 0.5 and plane["error_max_n"] <= 0.5),
        "estimator": {"cutoff_hz": estimator.force.config.cutoff_hz,
                      "damping": estimator.force.config.damping,
                      "force_deadband_n": estimator.force.config.force_deadband_n},
        "period_ms": period_ms,
    }


def _sample_errors(estimator: Any, truth: Any, settle_s: float, window_s: float) -> dict[str, float]:
    """|estimate - truth| every 20 ms over the window, after settling."""
    time.sleep(settle_s)
    errors, estimates = [], []
    end = time.monotonic() + window_s
    while time.monotonic() < end:
        estimate = estimator.force.force.copy()
        errors.append(float(np.linalg.norm(estimate - np.asarray(truth()))))
        estimates.append(estimate)
        time.sleep(0.02)
    mean_estimate = np.mean(estimates, axis=0)
    return {"error_mean_n": float(np.mean(errors)), "error_max_n": float(np.max(errors)),
            "estimate_mean_n": mean_estimate.tolist(), "samples": len(errors)}
