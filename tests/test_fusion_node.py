"""The fusion node on a real Zenoh bus: robot state + tracked L1 motion in, bend and vertebra poses out."""

from __future__ import annotations

import json
import threading
import time

import numpy as np

from spinemotion.bus import Bus
from spinemotion.config import CalibrationConfig, FusionConfig
from spinemotion.fusion import simulated as sim
from spinemotion.fusion.calibration import save_calibration
from spinemotion.fusion.evaluation import EvalSettings, registration_trial
from spinemotion.fusion.instability import instability_report
from spinemotion.fusion.node import pose_message
from spinemotion.fusion.node import run as run_fusion
from spinemotion.fusion.spine_model import save_model
from spinemotion.fusion.tracking import InPlaneObserver
from spinemotion.msgs import BendState, RegionMotion, RobotState, Vector3, VertebraPoses


def test_fusion_node_publishes_bend_and_poses(rig_config, tmp_path) -> None:
    settings = EvalSettings(anatomy="procedural:L3-L5", seeds=[0], directions=["left_lateral"], noise="none")
    _, result, world = registration_trial(settings, 0, "left_lateral")
    model, rig, phantom = world["model"], world["rig"], world["phantom"]
    save_model(model, tmp_path / "model")
    doc = {
        **result.as_dict(),
        "instability": instability_report(model.T_C_L0, {"left_lateral": result.poses}),
    }
    (tmp_path / "reg.json").write_text(json.dumps(doc))
    T_C_R = rig.T_C_R_believed
    files = {
        "T_C_O": save_calibration(tmp_path / "T_C_O.json", "T_C_O", {}, T_C_R),
        "T_O_R": save_calibration(tmp_path / "T_O_R.json", "T_O_R", {}, np.eye(4)),
        "T_F_U": save_calibration(tmp_path / "T_F_U.json", "T_F_U", {}, rig.T_F_U_believed),
    }
    config = rig_config.model_copy(
        update={
            "calibration": CalibrationConfig(**files),
            "fusion": FusionConfig(
                model_dir=tmp_path / "model", registrations={"left_lateral": tmp_path / "reg.json"}
            ),
        }
    )
    T_R_F = sim.hold_pose_R(phantom, rig, phantom.levels[0])
    observer = InPlaneObserver(model, result.kinematic_model, rig.T_C_U_believed(T_R_F))
    stop = threading.Event()
    node = threading.Thread(target=run_fusion, args=(config, "fusion", stop), daemon=True)
    node.start()
    try:
        with Bus.from_config(config, "tester") as bus:
            bends = bus.subscriber("fusion/bend", BendState)
            poses = bus.subscriber("fusion/vertebrae", VertebraPoses)
            bus.wait_for_nodes({"fusion"}, timeout_s=30.0)
            state = bus.publisher("state", RobotState, node="robot")
            motion = bus.publisher("l1_motion", RegionMotion, node="perception")
            time.sleep(0.3)
            state.put(RobotState(stamp_ns=time.time_ns(), T_R_F=pose_message(T_R_F)))
            time.sleep(0.2)
            stamp = time.time_ns()
            for k in range(1, 81):  # 0.6 of the bend, reached and held
                d = observer.displacement(0.6 * min(k / 20, 1.0))
                motion.put(
                    RegionMotion(
                        stamp_ns=stamp + k * 33_000_000,
                        frame_counter=k,
                        level="L3",
                        total=Vector3(x=d[0], y=d[1]),
                        valid=True,
                    )
                )
            motion.put(RegionMotion(stamp_ns=stamp + 82 * 33_000_000, frame_counter=82, valid=False))
            deadline, last = time.monotonic() + 20.0, None
            while time.monotonic() < deadline:
                last = bends.get(timeout_s=20.0)
                if last.frame_counter == 82:
                    break
            assert last is not None and last.frame_counter == 82
            assert abs(last.s - 0.6) < 0.03 and last.variance > 0 and last.direction == "left_lateral"
            deadline = time.monotonic() + 10.0
            while (msg := poses.get(timeout_s=10.0)).s < 0.5 and time.monotonic() < deadline:
                pass
            assert {v.level for v in msg.vertebrae} == {"L3", "L4", "L5"} and msg.frame_id == "C"
    finally:
        stop.set()
        node.join(timeout=10.0)
    assert not node.is_alive()
