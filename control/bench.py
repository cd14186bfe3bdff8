"""The closed-loop sweep rig: the real FRI client and stages against the robot emulator in its own process.

`SweepRig` is what `spinemotion bench sweep` and the control tests run: the KUKA emulator
(mock_hw.kuka, its own process, FRI over UDP and the Sunrise channel over TCP on loopback) with a
gelatin surface under the probe, and in this process the FRI client loop with the robot node's
chain (state estimator, sweep controller, safety supervisor) exactly as `ScanningStages` builds it.
The emulator's true contact force and joint positions are sampled over its test pipe for scoring
only; the controllers read the force estimated from the reported external torques.

`sweep_bench` runs one sweep over the phantom (L1 to L5, probe normal to the gelatin, axial image
plane) and scores it: force error against the true force, lateral path deviation from the line.
"""

from __future__ import annotations

import contextlib
import math
import os
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from spinemotion.control.kinematics import PROBE, LbrModel
from spinemotion.control.robot_service import LoopAccess, ScanningStages
from spinemotion.control.safety import SafetyParams
from spinemotion.control.sweep import Phase, SweepParams, line_deviation
from spinemotion.errors import DeviceTimeoutError
from spinemotion.geometry import make_T, to_quat
from spinemotion.msgs import Pose, Quaternion, SweepRequest, Vector3

RT_PRIORITY = 50
TRUTH_POLL_MAX_S = 0.005  # a truth poll's round trip, at most (measured 0.6 ms median, 1.9 ms max)
# Probe pointing down (-z_R), image columns along -x_R, elevation (out of the image plane) along -y_R:
# with the spine along y_R, that is the axial plane.
R_R_PROBE_DOWN = np.diag([-1.0, 1.0, -1.0])


def pose_msg(T: np.ndarray) -> Pose:
    q, t = to_quat(T)
    return Pose(position=Vector3(x=t[0], y=t[1], z=t[2]),
                orientation=Quaternion(x=q[0], y=q[1], z=q[2], w=q[3]))


def rt_call(fn, *args, priority: int = 10):
    """Runs fn(*args) in a SCHED_FIFO thread below the loop's priority and returns its result.

    Planning holds the GIL for milliseconds; on a busy machine a normal thread holding it can be
    descheduled, and the 1 kHz loop then waits for the GIL (priority inversion, the FRI quality drops).
    A real-time command thread is never descheduled by other processes, only by the loop itself.
    """
    from spinemotion.drivers.kuka.realtime import apply_realtime

    out: list = []

    def run() -> None:
        apply_realtime(priority)
        try:
            out.append((True, fn(*args)))
        except BaseException as err:  # handed to the caller's thread
            out.append((False, err))

    thread = threading.Thread(target=run, name="rt-call", daemon=True)
    thread.start()
    thread.join()
    ok, value = out[0]
    if not ok:
        raise value
    return value


@dataclass
class TruthLog:
    """The emulator's true state sampled over its pipe: monotonic time, force on the probe, joints."""

    t: list[float] = field(default_factory=list)
    force_R: list[np.ndarray] = field(default_factory=list)
    q: list[np.ndarray] = field(default_factory=list)
    slow_polls: int = 0  # answered later than TRUTH_POLL_MAX_S: left out, their instant is unknown

    def arrays(self) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        return np.array(self.t), np.array(self.force_R).reshape(-1, 3), np.array(self.q).reshape(-1, 7)


class SweepRig:
    """Emulator process + FRI client thread + scanning stages; a context manager."""

    def __init__(self, plane_z: float, stiffness: float = 2000.0, damping: float = 30.0,
                 period_s: float = 0.001, sweep_params: SweepParams | None = None,
                 safety_params: SafetyParams | None = None, q0: np.ndarray | None = None,
                 truth_hz: float = 20.0, torque_noise_nm: float = 0.03) -> None:
        from spinemotion.mock_hw.kuka.process import EmulatorOptions, EmulatorProcess

        options = EmulatorOptions(plane_z=plane_z, contact_stiffness=stiffness, contact_damping=damping,
                                  realtime_priority=RT_PRIORITY, torque_noise_nm=torque_noise_nm,
                                  q0=None if q0 is None else list(q0))
        self.emulator = EmulatorProcess(options)
        self.plane_z, self.stiffness, self.damping = plane_z, stiffness, damping
        self.period_s = period_s
        self.sweep_params = sweep_params or SweepParams()
        self.safety_params = safety_params
        self.truth_hz = truth_hz
        self.truth = TruthLog()
        self.errors: list[Exception] = []
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []

    def __enter__(self) -> SweepRig:
        try:
            self.start()
        except BaseException:
            self.close()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def start(self) -> None:
        """Starts everything; the calling thread runs at a real-time priority below the loop's until
        close() (see rt_call: any thread of this process holding the GIL must not be descheduled)."""
        from spinemotion.drivers.kuka.client import FriClient
        from spinemotion.drivers.kuka.controllers import StateEstimator
        from spinemotion.drivers.kuka.sunrise import SunriseChannel

        self._caller_policy = _raise_caller()
        self.emulator.start()
        self.model = LbrModel()
        self.estimator = StateEstimator(LbrModel())
        safety = self.safety_params or SafetyParams(max_joint_speed_rad_s=tuple(self.model.v_max * 0.5))
        self.client = FriClient(port=0, controller_host="127.0.0.1", q_min=self.model.q_min,
                                q_max=self.model.q_max, max_joint_step_rad=0.002)
        T_F_U = self.model.T_F_probe  # the bench plans in the probe frame: U = probe
        self.stages = ScanningStages(self.estimator.model, LbrModel(), _force_of(self.estimator),
                                     self.sweep_params, safety, T_F_U, LoopAccess.of(self.client))
        self.client.set_controllers(self.stages.controllers)
        self.client.add_estimator(self.estimator)
        self.client.open()
        self._spawn(self._loop, "fri-loop")
        self.client.wait_ready()
        self.channel = SunriseChannel(*self.emulator.sunrise_address)
        self.channel.connect()
        self._spawn(self._sample_truth, "truth")
        self._open_session()

    def reopen_session(self) -> None:
        """Closes the FRI session and opens a new one, as an operator does after the controller ended
        the overlay; the loop keeps running. A test fixture's way back to a commanding rig."""
        self.channel.fri_stop()
        self._open_session()

    def _open_session(self) -> None:
        self.channel.fri_start("127.0.0.1", self.client.port, self.period_s, timeout_s=10.0)
        deadline = time.monotonic() + 10.0
        while not self.client.active and time.monotonic() < deadline:
            time.sleep(0.01)
        if not self.client.active:
            raise DeviceTimeoutError(f"FRI commanding not active 10 s after fri_start: "
                                     f"{self.channel.status()}, client {self.client.stats.counters()}, "
                                     f"loop errors {self.errors}")

    def _spawn(self, target, name: str) -> None:
        thread = threading.Thread(target=target, name=name, daemon=True)
        thread.start()
        self._threads.append(thread)

    def _loop(self) -> None:
        from spinemotion.drivers.kuka.realtime import apply_realtime

        apply_realtime(RT_PRIORITY)
        switch = sys.getswitchinterval()
        sys.setswitchinterval(0.0002)
        try:
            self.client.run(self._stop)
        except DeviceTimeoutError as err:
            self.errors.append(err)
        finally:
            sys.setswitchinterval(switch)

    def _sample_truth(self) -> None:
        from spinemotion.drivers.kuka.realtime import apply_realtime

        apply_realtime(10)  # see rt_call: a GIL holder must not be descheduled
        period = 1.0 / self.truth_hz
        while not self._stop.wait(period):
            asked = time.monotonic()
            try:
                s = self.emulator.stats(reset=True)
            except Exception:  # the emulator is closing
                return
            answered = time.monotonic()
            if answered - asked > TRUTH_POLL_MAX_S:  # when it was read is unknown: a force rising at
                self.truth.slow_polls += 1         # touchdown looked 0.8 N off in a loaded clean clone
                continue
            self.truth.t.append(answered)
            self.truth.force_R.append(np.asarray(s["force_R"]))
            self.truth.q.append(np.asarray(s["q"]))

    def probe_pose(self) -> np.ndarray:
        """T_R_probe at the measured joints."""
        return self.model.fk(self.client.state.q_measured, PROBE)

    def start_sweep(self, T_start: np.ndarray, T_end: np.ndarray, speed: float = 0.0, force: float = 0.0):
        """Plans (in a real-time thread, as the node's command threads must) and starts a sweep."""
        return rt_call(self.stages.start_sweep, self.sweep_request(T_start, T_end, speed, force))

    def sweep_request(self, T_start: np.ndarray, T_end: np.ndarray, speed: float = 0.0,
                      force: float = 0.0) -> SweepRequest:
        return SweepRequest(stamp_ns=time.time_ns(), start=pose_msg(T_start), end=pose_msg(T_end),
                            speed=speed, contact_force=force, wait=False)

    def close(self) -> None:
        self._stop.set()
        for thread in self._threads:
            thread.join(timeout=2.0)
        with contextlib.suppress(Exception):
            self.channel.fri_stop()
        with contextlib.suppress(Exception):
            self.channel.close()
        with contextlib.suppress(Exception):
            self.client.close()
        self.emulator.close()
        _restore_caller(getattr(self, "_caller_policy", None))


def _raise_caller(priority: int = 10) -> tuple[int, int] | None:
    """SCHED_FIFO for the calling thread; returns its old (policy, priority), None if not permitted."""
    import os

    try:
        old = (os.sched_getscheduler(0), os.sched_getparam(0).sched_priority)
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
        return old
    except (PermissionError, OSError, AttributeError):
        return None


def _restore_caller(old: tuple[int, int] | None) -> None:
    import os

    if old is not None:
        with contextlib.suppress(PermissionError, OSError):
            os.sched_setscheduler(0, old[0], os.sched_param(old[1]))


def _force_of(estimator: object):
    from spinemotion.control.force import EstimatorForce

    return EstimatorForce(estimator)


def probe_down(p: np.ndarray) -> np.ndarray:
    return make_T(R_R_PROBE_DOWN, p)


@dataclass
class SweepScore:
    """Scores of one sweep phase against the truth (SI inside; the JSON carries mm where named)."""

    force_rms_n: float
    force_max_err_n: float
    force_rms_estimate_n: float
    path_dev_max_m: float
    path_dev_rms_m: float
    normal_offset_mean_m: float
    normal_offset_std_m: float
    duration_s: float
    samples: int
    truth_check_max_n: float      # |1 kHz reconstruction - emulator's own force| at the polled instants


def true_axial_force(rig: SweepRig, t: np.ndarray, p: np.ndarray, axis: np.ndarray) -> np.ndarray:
    """The emulator's contact law (mock_hw.kuka.contact) at the true probe motion, per loop cycle.

    The emulator reports noise-free joint positions, so the measured probe positions are the true
    ones; its force at those positions and velocities is the truth at 1 kHz, where the emulator's
    own pipe can only be polled at ~20 Hz without disturbing its loop (that poll checks this).
    """
    from spinemotion.mock_hw.kuka.contact import GelatinContact, PlaneSurface

    contact = GelatinContact(PlaneSurface(np.array([0.0, 0.0, rig.plane_z]), np.array([0.0, 0.0, 1.0])),
                             rig.stiffness, rig.damping)
    v = np.gradient(p, t, axis=0) if len(t) > 1 else np.zeros_like(p)
    return np.array([-(contact.force(pi, vi)[0] @ axis) for pi, vi in zip(p, v, strict=True)])


def score_sweep(rig: SweepRig, p0: np.ndarray, p1: np.ndarray, target_n: float) -> tuple[SweepScore, dict]:
    """Force error (true force along the probe axis) and lateral deviation during the SWEEP phase."""
    log = rig.stages.sweep.log.arrays()
    in_sweep = log["phase"] == Phase.SWEEP
    if not in_sweep.any():
        raise RuntimeError("the log holds no sweep phase")
    t_log = log["t_s"] + rig.stages.sweep.log.t0
    t0 = t_log[in_sweep][0]
    axis = R_R_PROBE_DOWN[:, 2]
    p_meas = rig.stages.sweep.log.measured_positions(rig.model)
    true_force = true_axial_force(rig, t_log, p_meas, axis)
    lateral, normal, _ = line_deviation(p_meas[in_sweep], p0, p1, axis)
    error = true_force[in_sweep] - target_n
    est_error = log["force_n"][in_sweep] - target_n
    t_poll, force_poll, _ = rig.truth.arrays()
    inside = (t_poll >= t_log[0]) & (t_poll <= t_log[-1])
    check = np.abs(np.interp(t_poll[inside], t_log, true_force) + force_poll[inside] @ axis)
    score = SweepScore(
        force_rms_n=float(np.sqrt(np.mean(error**2))), force_max_err_n=float(np.max(np.abs(error))),
        force_rms_estimate_n=float(np.sqrt(np.mean(est_error**2))),
        path_dev_max_m=float(lateral.max()), path_dev_rms_m=float(np.sqrt(np.mean(lateral**2))),
        normal_offset_mean_m=float(normal.mean()), normal_offset_std_m=float(normal.std()),
        duration_s=float(t_log[in_sweep][-1] - t0), samples=int(in_sweep.sum()),
        truth_check_max_n=float(check.max()) if check.size else float("nan"),
    )
    series = {"t": t_log - t0, "true_force": true_force, "log": log, "lateral_t": t_log[in_sweep] - t0,
              "lateral": lateral, "t_poll": t_poll[inside] - t0, "force_poll": -(force_poll[inside] @ axis)}
    return score, series


def phantom_line(anatomy: str, seed: int, margin_m: float = 0.015) -> tuple[np.ndarray, np.ndarray, float]:
    """(p0, p1, surface z) of a sweep over L1..L5 of the mock phantom, on its gelatin top (scorer's view)."""
    from spinemotion.mock_hw.phantom import Phantom, make_anatomy

    phantom = Phantom(make_anatomy(anatomy, seed), seed=seed)
    T = phantom.T_R_P
    top, bottom = (T[:3, :3] @ phantom.body_centres_P[lv] + T[:3, 3] for lv in (phantom.levels[0],
                                                                                phantom.levels[-1]))
    along = (top - bottom) / np.linalg.norm(top - bottom)
    z = float(phantom.surface_height(top[0], 0.5 * (top[1] + bottom[1])))
    p0, p1 = top + margin_m * along, bottom - margin_m * along
    p0[2] = p1[2] = z
    return p0, p1, z


def sweep_bench_attempts(attempts: int = 3, **kwargs) -> dict:
    """`sweep_bench`, run again (a fresh rig) when the FRI overlay was lost, up to `attempts` times.

    The figures are those of the last run; the JSON lists why the earlier ones ended.
    """
    failed: list[str] = []
    result: dict | None = None
    runs = 0
    while runs < max(1, attempts):
        runs += 1
        try:
            result = sweep_bench(**kwargs)
        except DeviceTimeoutError as err:  # commanding never started: the machine stalled at start
            failed.append(str(err))
            continue
        if result["ok"] or "FRI" not in result["reason"]:
            break
        failed.append(f"{result['reason']} at {result['completed_fraction'] * 100:.0f} % of the line")
    if result is None:
        raise DeviceTimeoutError(f"no sweep could be run in {runs} attempts: {failed}")
    return {**result, "attempts": runs, "failed_attempts": failed}


def sweep_bench(anatomy: str = "procedural", seed: int = 0, speed_m_s: float = 0.01,
                force_n: float = 5.0, stiffness: float = 2000.0, plot: Path | None = None,
                friction: float = 0.2, period_s: float = 0.001, tilt_deg: float = 0.0) -> dict:
    """One force-controlled sweep L1 -> L5 over the phantom's gelatin top on the emulator, scored.

    The phantom's gelatin top is flat (mock_hw.phantom: no crown by default), so the emulator's
    contact is that plane at the phantom's surface height, with the given stiffness and friction.
    A sweep that does not complete (e.g. the FRI overlay aborted on a stall of the machine) is
    reported with `ok: false` and its reason, and scored over what it did. `tilt_deg` plans the line
    descending into the gelatin by that angle (as a line planned from the bone model is: the real
    surface is found by force), so the force law must follow a ramp.
    """
    p0, p1, z = phantom_line(anatomy, seed)
    p1[2] -= float(np.linalg.norm(p1 - p0)) * math.tan(math.radians(tilt_deg))
    started = time.monotonic()
    with SweepRig(plane_z=z, stiffness=stiffness, period_s=period_s) as rig:
        rig.emulator.set_contact(friction=friction)
        ticket = rig.start_sweep(probe_down(p0), probe_down(p1), speed_m_s, force_n)
        if not ticket.wait(120.0):
            raise DeviceTimeoutError(f"sweep did not finish in 120 s (phase {ticket.phase.name})")
        time.sleep(0.1)
        stats = rig.client.stats.counters()
        scored = rig.stages.sweep.log.arrays()["phase"] == Phase.SWEEP
        score, series = score_sweep(rig, p0, p1, force_n) if scored.any() else (None, None)
        if plot is not None and series is not None:
            series["title"] = (f"Sweep L1 to L5 over the {anatomy} phantom on the KUKA emulator: "
                               f"{speed_m_s * 1e3:.0f} mm/s, {force_n:.0f} N, gelatin {stiffness:.0f} N/m, "
                               f"friction {friction:.1f}, FRI {period_s * 1e3:.0f} ms")
            plot_sweep(series, force_n, plot)
    result: dict = {"bench": "sweep", "ok": bool(ticket.ok), "reason": ticket.reason,
                    "completed_fraction": round(ticket.progress, 4)}
    if score is not None:
        result.update({
            "force_rms_n": round(score.force_rms_n, 4),
            "force_max_err_n": round(score.force_max_err_n, 4),
            "force_rms_estimate_n": round(score.force_rms_estimate_n, 4),
            "path_dev_max_mm": round(score.path_dev_max_m * 1e3, 4),
            "path_dev_rms_mm": round(score.path_dev_rms_m * 1e3, 4),
            "normal_offset_mean_mm": round(score.normal_offset_mean_m * 1e3, 3),
            "normal_offset_std_mm": round(score.normal_offset_std_m * 1e3, 3),
            "sweep_duration_s": round(score.duration_s, 3),
            "truth_samples": score.samples, "truth_check_max_n": round(score.truth_check_max_n, 4),
            "truth_slow_polls": rig.truth.slow_polls,
        })
    result.update({
        "sweep_length_mm": round(float(np.linalg.norm(p1 - p0)) * 1e3, 1),
        "speed_mm_s": speed_m_s * 1e3, "target_force_n": force_n, "gelatin_stiffness_n_m": stiffness,
        "friction": friction, "period_ms": period_s * 1e3, "line_tilt_deg": tilt_deg,
        "force_truth": "emulator contact law at the true (noise-free measured) probe motion, every "
                       "cycle; checked against the emulator's own report (truth_check_max_n)",
        "path": "lateral deviation of the true probe position from the planned line, sweep phase only",
        "fri": {k: stats[k] for k in ("cycles", "late_replies", "lost_packets", "trips", "callback_errors")},
        "goals": {"force_rms_n": 0.5, "force_max_err_n": 1.5, "path_dev_max_mm": 1.0},
        "anatomy": anatomy, "seed": seed, "load_average": list(os.getloadavg()),
        "wall_s": round(time.monotonic() - started, 1),
    })
    return result


def plot_sweep(series: dict, target_n: float, path: Path) -> Path:
    """Force (true and estimated) with its target, the force error, and the lateral path deviation."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    log, t = series["log"], series["t"]
    fig, (ax_f, ax_e, ax_d) = plt.subplots(3, 1, figsize=(9, 8), sharex=True,
                                           gridspec_kw={"height_ratios": [3, 2, 2]})
    ax_f.plot(t, log["force_n"], lw=0.6, alpha=0.7, color="C1", label="estimate used by the controller")
    ax_f.plot(t, series["true_force"], lw=0.9, color="C0", label="true contact force")
    ax_f.plot(series["t_poll"], series["force_poll"], ".", ms=3, color="C3", label="emulator's own report")
    ax_f.plot(t, log["target_n"], "k--", lw=1.0, label="target")
    ax_f.set_ylabel("force along\nprobe axis (N)")
    ax_f.set_ylim(-0.5, max(8.0, target_n * 1.6))
    ax_f.legend(loc="center left", fontsize=7)
    sweep = log["phase"] == Phase.SWEEP
    ax_e.plot(t[sweep], series["true_force"][sweep] - target_n, lw=0.8, color="C0", label="true - target",
              zorder=3)
    ax_e.plot(t[sweep], log["force_n"][sweep] - target_n, lw=0.6, alpha=0.7, color="C1",
              label="estimate - target")
    for y in (-0.5, 0.5):
        ax_e.axhline(y, color="r", ls=":", lw=1.0)
    ax_e.set_ylabel("force error\nin the sweep (N)")
    ax_e.set_ylim(-0.6, 0.6)
    ax_e.legend(loc="lower right", fontsize=7, ncol=2)
    ax_d.plot(series["lateral_t"], series["lateral"] * 1e3, lw=0.9, color="C2")
    ax_d.axhline(1.0, color="r", ls=":", lw=1.0, label="goal 1 mm")
    ax_d.set_ylim(0.0, 1.1)
    ax_d.set_ylabel("lateral deviation\nfrom the line (mm)")
    ax_d.set_xlabel("time from the start of the line (s)")
    ax_d.legend(loc="upper right", fontsize=7)
    for phase, colour in ((Phase.APPROACH, "#f4f4f4"), (Phase.SEEK, "#eef"), (Phase.SETTLE, "#efe"),
                          (Phase.RETRACT, "#fee")):
        mask = log["phase"] == phase
        if mask.any():
            for ax in (ax_f, ax_e, ax_d):
                ax.axvspan(t[mask][0], t[mask][-1], color=colour, lw=0)
            ax_f.text(t[mask][0], ax_f.get_ylim()[1] * 0.9, phase.name.lower(), fontsize=7)
    fig.suptitle(series.get("title", "Force-controlled sweep on the KUKA emulator"), fontsize=10)
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
