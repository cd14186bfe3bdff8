"""The scan protocol over Zenoh against the real robot node, the KUKA emulator (its own process, with fault
hooks) and the phantom emulator node: the whole sequence, pause/resume/abort, and a lost FRI link mid-sweep.

The neutral model is made from the phantom's meshes (fast; the CBCT path is `spinemotion scan`'s
mock inputs) and the calibration files from the mock rig's truth."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from spinemotion.bus import Bus, free_port
from spinemotion.cli import build_app
from spinemotion.config import NodeSpec, RigConfig, dump_config
from spinemotion.control.kinematics import PROBE, LbrModel, solve_ik
from spinemotion.control.protocol import run_scan
from spinemotion.drivers.kuka.node import run as run_robot
from spinemotion.drivers.kuka.realtime import realtime_thread
from spinemotion.fusion.calibration import save_calibration
from spinemotion.fusion.spine_model import model_from_meshes_C, save_model
from spinemotion.geometry import inv, make_T
from spinemotion.mock_hw.device_world import RigTruth, image_frame_in_flange
from spinemotion.mock_hw.kuka.process import EmulatorOptions, EmulatorProcess
from spinemotion.mock_hw.phantom import phantom_from_config
from spinemotion.mock_hw.phantom_node import run as run_phantom
from spinemotion.msgs import CommandReply, RobotState, ScanState, SimpleRequest
from spinemotion.node import NodeThread, wait_for

R_P_C = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # CBCT axes in the phantom frame
# The arm starts 4 cm above the phantom's top instead of the home pose (the approach is then short).
START_Q = solve_ik(LbrModel(), make_T(np.diag([-1.0, 1.0, -1.0]), [0.6, 0.0, 0.19]),
                   np.radians([0.0, 30.0, 0.0, -60.0, 0.0, 90.0, 0.0]), PROBE).q


# The shared meshes load in a second; the procedural anatomy (the fallback) takes far longer to make.
SHARED = Path(__file__).resolve().parents[2] / "shared" / "anatomy" / "lumbar-L1-L5"
ANATOMY = str(SHARED) if SHARED.is_dir() else "procedural"


@pytest.fixture(scope="module")
def lab(tmp_path_factory) -> dict[str, Path]:
    """Model folder and calibration files of the mock rig (what a lab has before a scan)."""
    out = tmp_path_factory.mktemp("lab")
    config = RigConfig()
    config.phantom.anatomy = ANATOMY
    phantom = phantom_from_config(config.phantom)
    truth = RigTruth()
    T_C_P = inv(make_T(R_P_C, 0.5 * (phantom.bone_min_P + phantom.bone_max_P)))
    meshes_C = {}
    for level in phantom.levels:
        mesh = phantom.anatomy.mesh_in_P(level)
        mesh.apply_transform(T_C_P)
        meshes_C[level] = mesh
    save_model(model_from_meshes_C(meshes_C, R_P_C.T @ np.array([1.0, 0.0, 0.0])), out / "model")
    T_C_O = T_C_P @ inv(truth.T_O_R @ phantom.T_R_P)
    width = 256 * config.us.spacing[0]
    paths = {"model": out / "model"}
    for name, T in (("T_C_O", T_C_O), ("T_O_R", truth.T_O_R), ("T_F_U", image_frame_in_flange(width))):
        paths[name] = save_calibration(out / f"{name}.json", "test truth", {}, T)
    return paths


@pytest.fixture
def rig(rig_config: RigConfig, lab: dict[str, Path], tmp_path: Path) -> Iterator[dict]:
    """The KUKA emulator process (gelatin at the phantom's surface), the robot and phantom nodes."""
    with EmulatorProcess(EmulatorOptions(plane_z=0.15, realtime_priority=50, q0=list(START_Q))) as emulator:
        rig_config.robot = rig_config.robot.model_copy(update={
            "sunrise_port": emulator.sunrise_address[1], "fri_port": free_port(), "send_period_s": 0.005,
            "state_decimation": 2, "realtime_priority": 50})
        rig_config.safety = rig_config.safety.model_copy(update={"max_joint_step": 0.01})
        for name in ("T_C_O", "T_O_R", "T_F_U"):
            setattr(rig_config.calibration, name, lab[name])
        rig_config.scan = rig_config.scan.model_copy(update={
            "model": lab["model"], "directions": ["left_lateral"], "sweep_speed": 0.04,
            "approach_height": 0.01, "bend_duration_s": 0.3, "tracking_duration_s": 1.5, "out_dir": tmp_path})
        rig_config.phantom = rig_config.phantom.model_copy(update={"anatomy": ANATOMY})
        rig_config.nodes = [NodeSpec(name="mock_phantom"), NodeSpec(name="robot")]
        states: list[ScanState] = []
        robot: list[RobotState] = []
        with realtime_thread(40), Bus.from_config(rig_config, "test") as bus:
            bus.subscriber("scan/state", ScanState, states.append)
            bus.subscriber("robot/state", RobotState, lambda m: robot.__setitem__(slice(None), [m]))
            with (NodeThread(run_phantom, rig_config, "mock_phantom"),
                  NodeThread(run_robot, rig_config, "robot")):
                deadline = time.monotonic() + 30
                while not (robot and robot[0].session_state == 4) and time.monotonic() < deadline:
                    time.sleep(0.05)
                assert robot and robot[0].session_state == 4, "robot not commanding"
                yield {"config": rig_config, "bus": bus, "states": states, "robot": robot,
                       "emulator": emulator}


def scan_in_thread(config: RigConfig, steps: list | None = None) -> tuple[threading.Thread, list[dict]]:
    out: list[dict] = []
    thread = threading.Thread(target=lambda: out.append(run_scan(config, steps=steps)), daemon=True)
    thread.start()
    return thread, out


def wait_state(states: list[ScanState], predicate, timeout_s: float, start: int = 0) -> ScanState:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        for msg in states[start:]:
            if predicate(msg):
                return msg
        time.sleep(0.05)
    seen = [(s.step, s.status, s.message) for s in states]
    raise AssertionError(f"no scan/state as expected; seen: {list(dict.fromkeys(seen))}")


def resume_until(rig: dict, predicate, timeout_s: float) -> int:
    """scan/cmd/resume, then waits for `predicate`; when the scan pauses again asking for a reset (the
    FRI session dropped on its own while paused: a starved 2-core CI machine, stop 23), gives the
    robot/cmd/reset and the resume an operator gives. Returns how many resets that took."""
    bus, states = rig["bus"], rig["states"]
    for resets in range(3):
        n = len(states)
        bus.call("scan", "resume", SimpleRequest(), CommandReply, 5.0)
        seen = wait_state(states, lambda s: predicate(s) or asks_for_a_reset(s), timeout_s, start=n)
        if predicate(seen):
            return resets
        print(f"the scan asked for a reset: {seen.message}")
        reset_robot(rig)
    raise AssertionError("the scan asked for a reset three times")


def asks_for_a_reset(state: ScanState) -> bool:
    return state.status == "paused" and "robot-cmd reset" in state.message


def seeking_again(state: ScanState) -> bool:
    return state.step == "sweep_left_lateral" and "sweep/seek" in state.message


def reset_robot(rig: dict) -> None:
    """robot/cmd/reset, and the robot commanding again (a fresh state: a loop that ended leaves its last)."""
    reply = rig["bus"].call("robot", "reset", SimpleRequest(reason="operator test"), CommandReply, 20.0)
    assert reply.accepted, reply.reason
    rig["robot"].clear()
    assert wait_for(lambda: rig["robot"] and rig["robot"][0].session_state == 4, 20.0), "not commanding"


def probe_z(rig: dict) -> float:
    q = np.array(rig["robot"][0].joint_position)
    return float(LbrModel().fk(q, PROBE)[2, 3])


def test_whole_protocol_runs_unattended_and_ends_retracted(rig: dict) -> None:
    summary = run_scan(rig["config"])
    assert summary["status"] == "done", summary
    steps = [s.step for s in rig["states"] if s.status == "running" and s.step != "robot"]
    assert list(dict.fromkeys(steps)) == [
        "calibration_check", "load_model", "bend_left_lateral", "sweep_left_lateral", "compound_left_lateral",
        "register_left_lateral", "bend_neutral", "live_tracking"]
    warnings = " ".join(summary["warnings"])
    assert "perception node not running" in warnings and "compound_left_lateral skipped" in warnings
    sweep = summary["results"]["left_lateral"]["sweep"]
    assert 150 < sweep["length_mm"] < 260  # L1..L5 of a lumbar spine plus margins
    assert summary["results"]["tracking"]["duration_s"] >= 1.5
    final = rig["states"][-1]
    assert final.status == "done" and final.overall_progress == pytest.approx(1.0)
    assert rig["emulator"].stats()["force_R"][2] == 0.0 and probe_z(rig) > 0.16  # off the gelatin
    assert (Path(summary["out_dir"]) / "scan.json").exists()


def test_pause_retracts_resume_redoes_the_sweep_and_abort_retracts(rig: dict) -> None:
    bus, states = rig["bus"], rig["states"]
    thread, out = scan_in_thread(rig["config"])
    wait_state(states, lambda s: s.step == "sweep_left_lateral" and "sweep/sweep" in s.message, 40.0)
    bus.call("scan", "pause", SimpleRequest(reason="test"), CommandReply, 5.0)
    wait_state(states, lambda s: s.status == "paused" and "retracted" in s.message, 20.0)
    assert rig["emulator"].stats()["force_R"][2] == 0.0
    resume_until(rig, seeking_again, 30.0)
    bus.call("scan", "abort", SimpleRequest(reason="operator test"), CommandReply, 5.0)
    thread.join(30.0)
    assert out and out[0]["status"] == "aborted" and "operator test" in out[0]["message"]
    time.sleep(0.3)
    assert rig["emulator"].stats()["force_R"][2] == 0.0
    assert rig["robot"][0].controller in ("sweep/idle", "sweep/retract", "hold")


def test_a_resume_while_the_robot_does_not_command_pauses_again_until_a_reset(rig: dict) -> None:
    """An FRI drop while the scan is paused: the resume does not send the redo to a robot that would
    reject it (which ended the scan); the scan stays paused and says to reset, then goes on."""
    bus, states, emulator = rig["bus"], rig["states"], rig["emulator"]
    thread, out = scan_in_thread(rig["config"])
    wait_state(states, lambda s: s.step == "sweep_left_lateral" and "sweep/sweep" in s.message, 40.0)
    bus.call("scan", "pause", SimpleRequest(reason="test"), CommandReply, 5.0)
    wait_state(states, lambda s: s.status == "paused" and "retracted" in s.message, 20.0)
    emulator.set_faults(silence_s=0.4)
    wait_state(states, lambda s: s.step == "robot" and s.status == "safety_held", 10.0)  # on the monitor
    n = len(states)
    bus.call("scan", "resume", SimpleRequest(), CommandReply, 5.0)
    wait_state(states, asks_for_a_reset, 10.0, start=n)
    time.sleep(0.5)
    assert thread.is_alive() and not out
    n = len(states)
    reset_robot(rig)
    assert resume_until(rig, seeking_again, 30.0) == 0
    trips = [s.message for s in states[n:] if s.step == "robot"]
    assert not trips, f"the reset's new FRI session was reported as a trip: {trips}"
    bus.call("scan", "abort", SimpleRequest(reason="operator test"), CommandReply, 5.0)
    thread.join(30.0)
    assert out and out[0]["status"] == "aborted"
    assert any("not commanding" in w for w in out[0]["warnings"]), out[0]["warnings"]


def test_lost_fri_mid_sweep_ends_in_a_clear_error_with_the_robot_held(rig: dict, tmp_path: Path) -> None:
    states, emulator = rig["states"], rig["emulator"]
    thread, out = scan_in_thread(rig["config"])
    wait_state(states, lambda s: s.step == "sweep_left_lateral" and "sweep/sweep" in s.message, 40.0)
    emulator.set_faults(silence_s=0.4)
    thread.join(30.0)
    assert out, "the protocol did not end"
    summary = out[0]
    assert summary["status"] == "error"
    assert "sweep_left_lateral failed" in summary["message"] and "FRI" in summary["message"]
    final = states[-1]
    assert final.status == "error" and "FRI" in final.message
    time.sleep(0.5)  # the robot node also halts the arm over the Sunrise channel; it settles on that
    first = emulator.stats()
    time.sleep(0.3)
    second = emulator.stats()
    assert first["session"] in ("MONITORING_WAIT", "MONITORING_READY")  # the controller holds the arm
    assert np.abs(second["q"] - first["q"]).max() < 1e-5
    # the operator re-arms it from a terminal
    config_file = tmp_path / "rig.yaml"
    config_file.write_text(dump_config(rig["config"]))
    result = CliRunner().invoke(build_app(), ["robot-cmd", "reset", "--config", str(config_file)])
    assert result.exit_code == 0 and "reset: accepted" in result.output, result.output
    deadline = time.monotonic() + 20.0
    while rig["robot"][0].session_state != 4 and time.monotonic() < deadline:
        time.sleep(0.1)
    assert rig["robot"][0].session_state == 4, "not commanding again after robot-cmd reset"


def test_a_check_does_not_wait_for_or_warn_about_a_node_a_later_step_starts(rig: dict) -> None:
    """The demo's fusion node starts once the registrations exist: its calibration check waited out its
    whole 30 s start-up window for it, in every `make demo`, and warned that fusion was not running."""
    from spinemotion.control.steps import CalibrationCheck

    config = rig["config"].model_copy(deep=True)
    config.nodes = [*config.nodes, NodeSpec(name="fusion")]
    started = time.monotonic()
    summary = run_scan(config, steps=[CalibrationCheck(started_later=("fusion",))])
    assert summary["status"] == "done", summary
    assert time.monotonic() - started < 15.0
    assert not any("fusion" in w for w in summary["warnings"]), summary["warnings"]


def test_the_demo_sweeps_again_after_an_fri_drop_once_reset_and_retracted(rig: dict) -> None:
    """`make demo`'s unattended operator: an FRI quality drop mid-sweep (20 % loss each way until the
    controller ends commanding) holds the robot; the sweep is done again after a reset and a retract,
    with the trip in the warnings, and the scan ends done with the probe lifted off."""
    from spinemotion.control.demo import ContactSweep, EnsureCommanding
    from spinemotion.control.steps import CalibrationCheck, LoadModel

    states, emulator = rig["states"], rig["emulator"]
    steps = [CalibrationCheck(), LoadModel(), EnsureCommanding("sweep_left_lateral"),
             ContactSweep("left_lateral")]
    thread, out = scan_in_thread(rig["config"], steps)
    wait_state(states, lambda s: s.step == "sweep_left_lateral" and "sweep/sweep" in s.message, 40.0)
    emulator.set_faults(monitor_loss=0.2, command_loss=0.2)
    dropped = wait_for(lambda: rig["robot"][0].session_state != 4, 10.0)
    emulator.set_faults(monitor_loss=0.0, command_loss=0.0)
    assert dropped, "20 % FRI loss did not end commanding"
    thread.join(120.0)
    assert out, "the scan did not end"
    summary = out[0]
    assert summary["status"] == "done", summary
    warnings = " ".join(summary["warnings"])
    print("warnings:", *summary["warnings"], sep="\n  ")
    assert "sweep_left_lateral interrupted" in warnings and "fri_session" in warnings, warnings
    assert "re-armed with robot/cmd/reset" in warnings, warnings
    assert summary["results"]["left_lateral"]["sweep"]["attempts"] == 2
    assert emulator.stats()["force_R"][2] == 0.0 and probe_z(rig) > 0.16  # off the gelatin


def test_only_an_fri_drop_is_swept_again() -> None:
    from spinemotion.control.demo import interrupted_by_fri
    from spinemotion.control.protocol import ScanError

    assert interrupted_by_fri(ScanError("sweep_flexion failed: FRI session MONITORING_WAIT, quality FAIR",
                                        "fri_session: FRI commanding ended by the controller"))
    assert interrupted_by_fri(ScanError("sweep_flexion failed", "fri_link: no monitoring message for 101 ms"))
    assert not interrupted_by_fri(ScanError("sweep_left_lateral failed: contact force 15.8 N",
                                            "contact_force: contact force 15.8 N above 15.0 N"))
    assert not interrupted_by_fri(ScanError("perception/cmd/sweep_stop rejected: no sweep is being recorded"))


def test_live_tracking_is_re_armed_after_an_fri_drop_and_never_after_a_force_trip() -> None:
    from spinemotion.control.demo import hold_interrupted_by_fri
    from spinemotion.control.protocol import ScanError

    ended = "the hold on the tracked vertebra ended: the robot tripped"
    assert hold_interrupted_by_fri(ScanError(ended, "fri_link: no monitoring message for 101 ms"))
    assert hold_interrupted_by_fri(ScanError("robot/cmd/sweep rejected: a sweep is in progress"))
    assert hold_interrupted_by_fri(ScanError("the robot is not commanding after 30 s (MONITORING_WAIT)"))
    # the same hold's end with a force trip: re-arming it would hide the trip (a soak once re-armed any)
    assert not hold_interrupted_by_fri(ScanError(ended, "contact_force: contact force 15.8 N above 15.0 N"))
    assert not hold_interrupted_by_fri(ScanError("fusion/cmd/load rejected: no such registration"))


@pytest.mark.parametrize("ending", ["trip", "silence"])
def test_the_live_tracking_hold_ends_when_the_robot_trips_or_falls_silent(rig_config, tmp_path, ending):
    """The hold watches the robot: a trip on scan/state, or robot/state stopping (the robot node publishes
    none once FRI has dropped), ends it with the reason (a soak tracked a safety-held robot for 23 min)."""
    from spinemotion.control.protocol import Reporter, RobotLink, RunControl, ScanContext, ScanError
    from spinemotion.control.steps import LiveTracking

    rig_config.scan.tracking_duration_s = 30.0
    with Bus.from_config(rig_config, "control") as bus, Bus.from_config(rig_config, "robot") as robot_bus:
        state = robot_bus.publisher("state", RobotState)
        trip = robot_bus.publisher("state", ScanState, node="scan")
        ctx = ScanContext(rig_config, bus, RobotLink(bus), Reporter(lambda _m: None), RunControl(), tmp_path)
        holding = threading.Event()

        def robot() -> None:  # holds at 20 Hz for a second, then trips or falls silent
            started = time.monotonic()
            while not holding.is_set() and time.monotonic() - started < 10.0:
                state.put(RobotState(stamp_ns=time.time_ns(), controller="sweep/hold", session_state=4))
                if time.monotonic() - started > 1.0:
                    if ending == "trip":
                        trip.put(ScanState(stamp_ns=time.time_ns(), step="robot", status="safety_held",
                                           trip_reason="fri_link: no monitoring message for 101 ms"))
                    return
                time.sleep(0.05)

        publisher = threading.Thread(target=robot, daemon=True)
        publisher.start()
        started = time.monotonic()
        with pytest.raises(ScanError, match="the hold on the tracked vertebra ended") as ended:
            LiveTracking._hold_until_done(ctx, started)
        holding.set()
    if ending == "trip":
        assert "tripped" in str(ended.value) and "101 ms" in ended.value.trip_reason
    else:
        assert "no robot/state" in str(ended.value)


def test_a_robot_whose_states_stopped_at_commanding_is_reset_before_the_next_step(rig_config, tmp_path):
    """A robot node whose FRI loop ended publishes no more robot/state, and its last one says
    COMMANDING_ACTIVE: the unattended operator must see a robot that is not live and reset it (a soak
    re-armed live tracking 31 times against such a robot without a reset)."""
    from spinemotion.control.demo import EnsureCommanding
    from spinemotion.control.protocol import Reporter, RobotLink, RunControl, ScanContext

    with Bus.from_config(rig_config, "control") as bus, Bus.from_config(rig_config, "robot") as robot_bus:
        state = robot_bus.publisher("state", RobotState)
        resets: list[str] = []
        live = threading.Event()

        def reset(request: SimpleRequest) -> CommandReply:
            resets.append(request.reason)
            live.set()
            return CommandReply(stamp_ns=time.time_ns(), accepted=True, done=True)

        robot_bus.serve("reset", SimpleRequest, CommandReply, reset)
        link = RobotLink(bus)
        ctx = ScanContext(rig_config, bus, link, Reporter(lambda _m: None), RunControl(), tmp_path)

        done = threading.Event()

        def robot() -> None:  # commanding at 20 Hz for 0.5 s, silent until reset, then commanding again
            started = time.monotonic()
            while not done.wait(0.05):
                if time.monotonic() - started < 0.5 or live.is_set():
                    state.put(RobotState(stamp_ns=time.time_ns(), controller="idle", session_state=4))

        publisher = threading.Thread(target=robot, daemon=True)
        publisher.start()
        try:
            assert wait_for(lambda: link.state is not None, 5.0)
            time.sleep(1.5)  # the loop has "ended": the last state is stale
            assert link.state.session_state == 4 and not link.commanding()
            EnsureCommanding("live_tracking").run(ctx)
            assert resets == ["demo: before live_tracking"] and link.commanding()
        finally:
            done.set()
            publisher.join()
