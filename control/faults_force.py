"""The F/T sensor as the robot's force source (`scan.force_source: ft`) failing while the probe presses on the
gelatin: CAN bus-off and a gauge-fault status mid-sweep.

The robot node then has no force it may trust; the supervisor must notice the stale reading within
`max_force_age_s` (0.1 s) while in contact and lift the probe off (`safe_stop` with retract). The rig: the
KUKA emulator process also serving the flange F/T sensor (socketcand; it reads the arm's true contact
force in that process, `EmulatorOptions.ft_port`), and the real robot and ft nodes in threads.
"""

from __future__ import annotations

import threading
import time
from contextlib import ExitStack
from typing import Any

import numpy as np

from spinemotion.control.fault_rigs import (
    COMMANDING_ACTIVE,
    IDLE_CONTROLLERS,
    PLANE_Z,
    R_PROBE_DOWN,
    START_XYZ,
    NodeThread,
    fresh_config,
    wait_for,
)
from spinemotion.control.faults import (
    FORCE_OVERSHOOT_N,
    STEP_TOLERANCE_RAD,
    FaultCase,
    expect,
    max_command_step,
)
from spinemotion.msgs import CommandReply, RobotState, ScanState, SimpleRequest, SweepRequest


class ForceRig:
    """KUKA emulator process with the flange F/T sensor, the robot node (force from ft/wrench) and the ft
    node in threads; a context manager."""

    def __init__(self) -> None:
        self.config = fresh_config()
        self.scan: list[ScanState] = []
        self.robot: list[RobotState] = []
        self.force_truth: list[tuple[float, float]] = []
        self._state_at = 0.0
        self._sampling = threading.Event()
        self._stack = ExitStack()

    def __enter__(self) -> ForceRig:
        try:
            self._start()
        except BaseException:
            self._stack.close()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        self._sampling.clear()
        self._stack.close()

    def _start(self) -> None:
        from spinemotion.bus import Bus, free_port
        from spinemotion.config import FtConfig, NodeSpec
        from spinemotion.control.kinematics import PROBE, LbrModel, solve_ik
        from spinemotion.drivers.kuka.node import run as run_robot
        from spinemotion.drivers.kuka.realtime import realtime_thread
        from spinemotion.geometry import make_T
        from spinemotion.launch import Launcher
        from spinemotion.mock_hw.kuka.process import EmulatorOptions, EmulatorProcess

        c = self.config
        c.ft = FtConfig(port=free_port())
        q0 = solve_ik(LbrModel(), make_T(R_PROBE_DOWN, START_XYZ),
                      np.radians([0.0, 30.0, 0.0, -60.0, 0.0, 90.0, 0.0]), PROBE).q
        self.emulator = self._stack.enter_context(EmulatorProcess(EmulatorOptions(
            plane_z=PLANE_Z, realtime_priority=50, q0=list(q0), record_commands=True, ft_port=c.ft.port,
            ft_node_id=c.ft.node_id, ft_counts_per_newton=c.ft.counts_per_newton,
            ft_counts_per_newton_metre=c.ft.counts_per_newton_metre)))
        c.robot = c.robot.model_copy(update={
            "fri_port": free_port(), "sunrise_port": self.emulator.sunrise_address[1], "send_period_s": 0.005,
            "state_decimation": 2, "realtime_priority": 50})
        c.scan = c.scan.model_copy(update={"approach_height": 0.01, "sweep_speed": 0.02,
                                           "force_source": "ft"})
        c.nodes = [NodeSpec(name="robot"), NodeSpec(name="ft", args={"tare_on_start": False})]
        # The ft node in a process of its own, as on a rig: its 1 kHz CAN decoding would otherwise share
        # the robot loop's interpreter lock (the FRI quality drops on a loaded machine).
        launcher = Launcher(c, only=["ft"])
        self._stack.callback(launcher.stop)
        launcher.start()
        self._stack.enter_context(realtime_thread(40))
        self.bus = self._stack.enter_context(Bus.from_config(c, "faults"))
        self.bus.subscriber("scan/state", ScanState, self.scan.append, maxlen=4096)
        self.bus.subscriber("robot/state", RobotState, self._on_state, maxlen=1)
        self._stack.enter_context(NodeThread(run_robot, c, "robot"))
        launcher.wait_until_up(60.0)
        if not wait_for(self.commanding, 40.0):
            raise TimeoutError("the robot node is not commanding 40 s after start")
        self._sampling.set()
        threading.Thread(target=self._sample_force, name="force-truth", daemon=True).start()

    def _sample_force(self) -> None:
        while self._sampling.is_set():
            time.sleep(0.01)
            try:
                force = np.asarray(self.emulator.stats()["force_R"])
            except Exception:  # the emulator is closing
                return
            self.force_truth.append((time.monotonic(), float(np.linalg.norm(force))))
            del self.force_truth[:-20000]

    def _on_state(self, msg: RobotState) -> None:
        self.robot[:] = [msg]
        self._state_at = time.monotonic()

    def commanding(self) -> bool:
        fresh = bool(self.robot) and time.monotonic() - self._state_at < 0.5
        return fresh and self.robot[-1].session_state == COMMANDING_ACTIVE

    def controller(self) -> str:
        return self.robot[-1].controller if self.robot else ""

    def call(self, verb: str, request: Any, timeout_s: float = 20.0) -> CommandReply:
        return self.bus.call("robot", verb, request, CommandReply, timeout_s)

    def settle(self) -> None:
        """Commanding, lifted off, the sensor's stream fresh: a clean start for the next case."""
        request = SimpleRequest(stamp_ns=time.time_ns(), reason="fault matrix: settle before the next case")
        if not self.commanding():
            self.call("reset", request, 30.0)
            wait_for(self.commanding, 10.0)
        if self.controller() not in IDLE_CONTROLLERS or float(abs(self.emulator.stats()["force_R"][2])) > 0:
            self.call("retract", request, 30.0)
        wait_for(lambda: self.commanding() and self.controller() in IDLE_CONTROLLERS, 10.0)

    def sweep_request(self, y0: float, y1: float) -> SweepRequest:
        from spinemotion.control.protocol import pose_msg
        from spinemotion.control.robot_service import image_width_m, nominal_T_F_U
        from spinemotion.drivers.kuka.node import tool_transform
        from spinemotion.geometry import inv, make_T

        T_F_probe = tool_transform(self.config.robot.tool_xyz, self.config.robot.tool_rpy)
        T_probe_U = inv(T_F_probe) @ nominal_T_F_U(T_F_probe, image_width_m(self.config))
        start, end = (make_T(R_PROBE_DOWN, (START_XYZ[0], y, PLANE_Z)) @ T_probe_U for y in (y0, y1))
        return SweepRequest(stamp_ns=time.time_ns(), start=pose_msg(start), end=pose_msg(end), speed=0.02,
                            contact_force=5.0, wait=False)


def ft_fault_in_contact(rig: ForceRig, inject, fault_s: float) -> dict:
    """A sweep pressing 5 N (force from the F/T sensor); the sensor fails once it sweeps in contact."""
    setup_failures: list[str] = []
    for _ in range(2):  # before any fault: a sweep that a loaded machine spoiled is started once more
        rig.settle()
        rig.emulator.stats(reset=True)  # a fresh command log
        first, t0 = len(rig.scan), time.monotonic()
        started = rig.call("sweep", rig.sweep_request(0.03, -0.03))
        in_contact = started.accepted and wait_for(lambda: rig.controller() == "sweep/sweep", 20.0)
        if in_contact:
            break
        trips = [s.trip_reason for s in rig.scan[first:] if s.trip_reason]
        setup_failures.append(f"no contact before the fault: {started.reason or rig.controller()}; "
                              f"trips {trips}")
    t_fault = time.monotonic()
    inject(rig.emulator)
    lifted = wait_for(lambda: rig.controller() in ("sweep/retract", *IDLE_CONTROLLERS, "tripped"), 3.0)
    reaction_s = round(time.monotonic() - t_fault, 3)
    wait_for(lambda: rig.controller() in (*IDLE_CONTROLLERS, "tripped"), 10.0)
    time.sleep(max(0.0, fault_s - (time.monotonic() - t_fault)) + 0.5)
    trips = [(s.status, s.trip_reason) for s in rig.scan[first:] if s.trip_reason]
    log = rig.emulator.commands()
    forces_after = [f for t, f in rig.force_truth if t >= t_fault + reaction_s + 0.5]
    out = {
        "in_contact_before_fault": in_contact, "setup_failures": setup_failures,
        "retract_started": lifted, "reaction_s": reaction_s,
        "end_controller": rig.controller(), "commanding": rig.commanding(), "trips": trips[:4],
        "max_step_rad": max_command_step(log), "max_joint_step_rad": rig.config.safety.max_joint_step,
        "peak_force_n": round(max((f for t, f in rig.force_truth if t >= t0), default=0.0), 2),
        "force_limit_n": rig.config.safety.max_contact_force,
        "force_after_retract_n": round(max(forces_after, default=0.0), 2),
    }
    reply = rig.call("retract", SimpleRequest(stamp_ns=time.time_ns(), reason="fault matrix: recover"), 30.0)
    out["retract_after"] = {"accepted": reply.accepted, "done": reply.done, "reason": reply.reason}
    out["commanding_before_new_sweep"] = rig.commanding()
    rig.settle()  # as an operator: reset if the loaded machine cost the FRI session meanwhile (recorded)
    again = rig.call("sweep", rig.sweep_request(0.01, -0.01))   # the sensor is back: scanning works
    out["new_sweep_accepted"] = again.accepted
    wait_for(lambda: rig.controller() not in IDLE_CONTROLLERS, 5.0)
    wait_for(lambda: rig.controller() in IDLE_CONTROLLERS, 20.0)
    out["new_sweep_ended"] = rig.controller()
    return out


def check_ft_retract(o: dict) -> list[str]:
    failures: list[str] = []
    if "error" in o:
        return [o["error"]]
    expect(failures, o["in_contact_before_fault"],
           f"the sweep never reached contact: {o['setup_failures']}")
    expect(failures, o["retract_started"] and o["reaction_s"] <= 0.5,
           f"no retract within 0.5 s of the sensor failing ({o['reaction_s']} s, {o['end_controller']})")
    expect(failures, any("no force reading" in r for _, r in o["trips"]),
           f"no trip naming the stale force on scan/state: {o['trips']}")
    expect(failures, o["force_after_retract_n"] == 0.0, f"still pressing after the retract: "
                                                         f"{o['force_after_retract_n']} N")
    expect(failures, o["max_step_rad"] <= o["max_joint_step_rad"] + STEP_TOLERANCE_RAD,
           f"the robot received a joint step of {o['max_step_rad']:.5f} rad per cycle")
    expect(failures, o["peak_force_n"] <= o["force_limit_n"] + FORCE_OVERSHOOT_N,
           f"peak contact force {o['peak_force_n']} N")
    expect(failures, o["new_sweep_accepted"] and o["new_sweep_ended"] in IDLE_CONTROLLERS,
           f"scanning did not resume once the sensor was back ({o['new_sweep_ended']})")
    return failures


def force_cases() -> list[FaultCase]:
    return [
        FaultCase(
            name="ft_bus_off_in_contact", rig="robot_ft",
            fault="CAN bus-off for 1.5 s while the probe presses (force from the F/T sensor)",
            expected="safe_stop", check=check_ft_retract,
            why="with no force reading for max_force_age_s in contact the supervisor retracts the probe and "
                "reports why; scanning resumes once the sensor is back",
            inject=lambda rig, long: ft_fault_in_contact(
                rig, lambda e: e.ft_fault("bus_off", seconds=1.5), 1.5)),
        FaultCase(
            name="ft_gauge_fault_in_contact", rig="robot_ft",
            fault="F/T gauge-fault status for 1.5 s while the probe presses (force from the F/T sensor)",
            expected="safe_stop", check=check_ft_retract,
            why="flagged samples are not a force: the reading ages, the supervisor retracts and reports it",
            inject=lambda rig, long: ft_fault_in_contact(
                rig, lambda e: e.ft_fault("status", seconds=1.5), 1.5)),
    ]
