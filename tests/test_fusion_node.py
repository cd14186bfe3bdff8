"""The fusion node on a real Zenoh bus: robot state + tracked L1 motion in, bend and vertebra poses out."""

from __future__ import annotations

import json
import os
import threading
import time

import numpy as np
import pytest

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
from spinemotion.msgs import (
    BendState,
    CommandReply,
    NodeHealth,
    RegionMotion,
    RobotState,
    TrackingModelRequest,
    Vector3,
    VertebraPoses,
)


@pytest.mark.parametrize("loaded_by", ["config", "command"])
def test_fusion_node_publishes_bend_and_poses(rig_config, tmp_path, loaded_by: str) -> None:
    """With the registration in the config at start, or sent later by the scan protocol (fusion/cmd/load)."""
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
                model_dir=tmp_path / "model",
                registrations={"left_lateral": tmp_path / "reg.json"} if loaded_by == "config" else {},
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
            if loaded_by == "command":
                load_over_the_bus(bus, tmp_path)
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


def load_over_the_bus(bus: Bus, tmp_path) -> None:
    """Without a registration the node says so in its health; a bad file is refused, a good one loads."""
    health = bus.subscriber("fusion/health", NodeHealth)
    deadline = time.monotonic() + 10.0
    while (msg := health.get(timeout_s=10.0)).status != "waiting" and time.monotonic() < deadline:
        pass
    assert msg.status == "waiting" and "fusion/cmd/load" in msg.message
    bad = bus.call("fusion", "load", TrackingModelRequest(registration=str(tmp_path / "missing.json")),
                   CommandReply, 10.0)
    assert not bad.accepted and "missing.json" in bad.reason
    good = bus.call("fusion", "load", TrackingModelRequest(registration=str(tmp_path / "reg.json")),
                    CommandReply, 10.0)
    assert good.accepted and "left_lateral" in good.reason
    assert "already loaded" not in good.reason
    # a re-armed hold loads the same files again: kept, not rebuilt; a changed file is read again
    again = bus.call("fusion", "load", TrackingModelRequest(registration=str(tmp_path / "reg.json")),
                     CommandReply, 10.0)
    assert again.accepted and "left_lateral" in again.reason and "already loaded" in again.reason
    stat = (tmp_path / "reg.json").stat()
    os.utime(tmp_path / "reg.json", ns=(stat.st_atime_ns, stat.st_mtime_ns + 1_000_000_000))
    changed = bus.call("fusion", "load", TrackingModelRequest(registration=str(tmp_path / "reg.json")),
                       CommandReply, 10.0)
    assert changed.accepted and "already loaded" not in changed.reason
