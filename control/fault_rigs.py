"""Rigs of the fault matrix (`control/faults.py`): the product's nodes against the emulators on loopback.

`RobotRig`: the KUKA emulator in its own process (FRI over UDP, Sunrise over TCP, a gelatin plane under
the probe, recording every command it receives) and the real robot node (FRI loop, sweep controller,
safety supervisor) in a thread, reached over Zenoh as the scan protocol reaches it. The rig samples the
emulator's true contact force over its test pipe while a case runs: a measurement to judge, never an
input to the product.
"""

from __future__ import annotations

import threading
import time
import uuid
from contextlib import ExitStack
from typing import Any

import numpy as np

from spinemotion.config import NodeSpec, RigConfig, ZenohSettings
from spinemotion.msgs import CommandReply, NodeHealth, RobotState, ScanState, SimpleRequest, SweepRequest
from spinemotion.node import NodeThread, wait_for

PLANE_Z = 0.15                   # gelatin top in R (m)
R_PROBE_DOWN = np.diag([-1.0, 1.0, -1.0])
START_XYZ = (0.6, 0.0, 0.19)     # the probe 4 cm above the gelatin at the start
COMMANDING_ACTIVE = 4
IDLE_CONTROLLERS = ("sweep/idle", "hold")   # robot/state's controller when nothing moves the arm


def fresh_config() -> RigConfig:
    """A rig of its own: a free hub port and a unique rig name (nothing else on the bus hears it)."""
    from spinemotion.bus import free_port

    return RigConfig(rig=f"f{uuid.uuid4().hex[:8]}", zenoh=ZenohSettings(hub=f"tcp/127.0.0.1:{free_port()}"))


class RobotRig:
    """Emulator process + robot node + an observing bus session; a context manager."""

    def __init__(self, config: RigConfig | None = None, send_period_s: float = 0.005) -> None:
        self.config = config or fresh_config()
        self.send_period_s = send_period_s
        self.scan: list[ScanState] = []
        self.robot: list[RobotState] = []
        self.sessions: list[tuple[float, int, str]] = []   # (monotonic, session state, controller) changes
        self.health: list[NodeHealth] = []
        self.force_truth: list[tuple[float, float]] = []    # (monotonic, |F| on the probe in N)
        self._state_at = 0.0
        self._sampling = threading.Event()
        self._stack = ExitStack()

    def __enter__(self) -> RobotRig:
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
        from spinemotion.control.kinematics import PROBE, LbrModel, solve_ik
        from spinemotion.drivers.kuka.node import run as run_robot
        from spinemotion.drivers.kuka.realtime import realtime_thread
        from spinemotion.geometry import make_T
        from spinemotion.mock_hw.kuka.process import EmulatorOptions, EmulatorProcess

        q0 = solve_ik(LbrModel(), make_T(R_PROBE_DOWN, START_XYZ),
                      np.radians([0.0, 30.0, 0.0, -60.0, 0.0, 90.0, 0.0]), PROBE).q
        options = EmulatorOptions(plane_z=PLANE_Z, realtime_priority=50, q0=list(q0), record_commands=True)
        self.emulator = self._stack.enter_context(EmulatorProcess(options))
        c = self.config
        c.robot = c.robot.model_copy(update={
            "sunrise_port": self.emulator.sunrise_address[1], "fri_port": free_port(),
            "send_period_s": self.send_period_s, "state_decimation": 2, "realtime_priority": 50})
        c.scan = c.scan.model_copy(update={"approach_height": 0.01, "sweep_speed": 0.02})
        c.nodes = [NodeSpec(name="robot")]
        self.max_joint_step = c.safety.max_joint_step
        self.max_force_n = c.safety.max_contact_force
        self._stack.enter_context(realtime_thread(40))  # see control.bench.rt_call: a GIL holder
        self.bus = self._stack.enter_context(Bus.from_config(c, "faults"))
        self.bus.subscriber("scan/state", ScanState, self.scan.append, maxlen=4096)
        self.bus.subscriber("robot/state", RobotState, self._on_state, maxlen=1)
        self.bus.subscriber("robot/health", NodeHealth, self.health.append, maxlen=256)
        self._stack.enter_context(NodeThread(run_robot, c, "robot"))
        if not wait_for(self.commanding, 40.0):
            raise TimeoutError(f"the robot node is not commanding 40 s after start ({self.last_state()})")
        self._sampling.set()
        threading.Thread(target=self._sample_force, name="force-truth", daemon=True).start()
        self._stack.callback(self._sampling.clear)

    # -- observations --------------------------------------------------------------------------------

    def _on_state(self, msg: RobotState) -> None:
        if not self.robot or (msg.session_state, msg.controller) != (self.robot[-1].session_state,
                                                                     self.robot[-1].controller):
            self.sessions.append((time.monotonic(), msg.session_state, msg.controller))
        self.robot[:] = [msg]
        self._state_at = time.monotonic()

    def _sample_force(self) -> None:
        while self._sampling.is_set():
            time.sleep(0.02)  # 50 Hz over the emulator's test pipe (its threads run real-time: keep it light)
            try:
                force = np.asarray(self.emulator.stats()["force_R"])
            except Exception:  # the emulator is closing
                return
            self.force_truth.append((time.monotonic(), float(np.linalg.norm(force))))
            del self.force_truth[:-20000]

    def commanding(self) -> bool:
        """COMMANDING_ACTIVE on a fresh robot/state (a loop that ended publishes nothing more)."""
        fresh = bool(self.robot) and time.monotonic() - self._state_at < 0.5
        return fresh and self.robot[-1].session_state == COMMANDING_ACTIVE

    def controller(self) -> str:
        return self.robot[-1].controller if self.robot else ""

    def last_state(self) -> str:
        if not self.robot:
            return "no robot/state"
        s = self.robot[-1]
        return f"FRI session {s.session_state}, quality {s.quality}, controller {s.controller}"

    # -- commands --------------------------------------------------------------------------------------

    def call(self, verb: str, request: Any, timeout_s: float = 20.0) -> CommandReply:
        return self.bus.call("robot", verb, request, CommandReply, timeout_s)

    def sweep_request(self, y0: float, y1: float, force_n: float = 5.0) -> SweepRequest:
        """A sweep along y_R over the gelatin in the axial image plane (image poses T_R_U)."""
        from spinemotion.control.protocol import pose_msg
        from spinemotion.control.robot_service import image_width_m, nominal_T_F_U
        from spinemotion.geometry import inv, make_T

        T_F_probe = self._T_F_probe()
        T_probe_U = inv(T_F_probe) @ nominal_T_F_U(T_F_probe, image_width_m(self.config))
        start, end = (make_T(R_PROBE_DOWN, (START_XYZ[0], y, PLANE_Z)) @ T_probe_U for y in (y0, y1))
        return SweepRequest(stamp_ns=time.time_ns(), start=pose_msg(start), end=pose_msg(end),
                            speed=0.02, contact_force=force_n, wait=False)

    def _T_F_probe(self) -> np.ndarray:
        from spinemotion.drivers.kuka.node import tool_transform

        return tool_transform(self.config.robot.tool_xyz, self.config.robot.tool_rpy)

    def recover(self, reason: str = "fault matrix: recover") -> dict:
        """What an operator does after a fault: reset when commanding ended, then retract.
        Returns the replies (accepted/done/reason) for the case's record."""
        out: dict[str, Any] = {}
        if not self.commanding():
            reply = self.call("reset", SimpleRequest(stamp_ns=time.time_ns(), reason=reason), 30.0)
            out["reset"] = _reply(reply)
            wait_for(self.commanding, 10.0)
        lifted = self.commanding() and self.controller() in IDLE_CONTROLLERS \
            and float(abs(self.emulator.stats()["force_R"][2])) == 0.0
        if not lifted:  # a sweep that ended normally has lifted the probe itself
            reply = self.call("retract", SimpleRequest(stamp_ns=time.time_ns(), reason=reason), 30.0)
            out["retract"] = _reply(reply)
        return out

    def settle(self) -> None:
        """Back to a clean start for the next case: faults off, safety acknowledged, commanding, lifted."""
        self.emulator.set_faults(monitor_loss=0.0, command_loss=0.0, delay_s=0.0, reorder=0.0,
                                 duplicate=0.0, corrupt=0.0, silence_until_ns=0)
        self.emulator.acknowledge_safety()
        if not self.commanding() or self.controller() not in IDLE_CONTROLLERS:
            self.recover("fault matrix: settle before the next case")
        wait_for(lambda: self.commanding() and self.controller() in IDLE_CONTROLLERS, 10.0)


def scan_config(rig: RobotRig) -> RigConfig:
    """A copy of the rig's config with a neutral model and calibration files, for the scan protocol's
    steps (made once per rig). The robot node keeps its own config: its nominal probe calibration is the
    one in the files (both are the holder's design, `image_frame_in_flange`)."""
    import tempfile
    from pathlib import Path

    if getattr(rig, "_scan_config", None) is None:
        shared = Path(__file__).resolve().parents[1].parent / "shared" / "anatomy" / "lumbar-L1-L5"
        config = rig.config.model_copy(deep=True)
        config.phantom = config.phantom.model_copy(
            update={"anatomy": str(shared) if shared.is_dir() else "procedural"})
        folder = Path(rig._stack.enter_context(tempfile.TemporaryDirectory(prefix="faults-lab-")))
        paths = lab_files(config, folder)
        for name in ("T_C_O", "T_O_R", "T_F_U"):
            setattr(config.calibration, name, paths[name])
        config.scan = config.scan.model_copy(update={
            "model": paths["model"], "directions": ["left_lateral"], "sweep_speed": 0.04,
            "out_dir": folder / "scans"})
        rig._scan_config = config
    return rig._scan_config


def _reply(reply: CommandReply) -> dict:
    return {"accepted": reply.accepted, "done": reply.done, "reason": reply.reason}


# -- the scan protocol on the robot rig --------------------------------------------------------------------

R_P_C = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # CBCT axes in the phantom frame


def lab_files(config: RigConfig, out: Any) -> dict[str, Any]:
    """The neutral model and calibration files a lab has before a scan, made from the mock phantom (its
    meshes, fast) and the mock rig's design values, as tests/test_control_protocol.py makes them."""
    from pathlib import Path

    from spinemotion.fusion.calibration import save_calibration
    from spinemotion.fusion.spine_model import model_from_meshes_C, save_model
    from spinemotion.geometry import inv, make_T
    from spinemotion.mock_hw.device_world import RigTruth, image_frame_in_flange
    from spinemotion.mock_hw.phantom import phantom_from_config

    out = Path(out)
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
    paths: dict[str, Any] = {"model": out / "model"}
    for name, T in (("T_C_O", T_C_O), ("T_O_R", truth.T_O_R), ("T_F_U", image_frame_in_flange(width))):
        paths[name] = save_calibration(out / f"{name}.json", "fault matrix: rig design values", {}, T)
    return paths
