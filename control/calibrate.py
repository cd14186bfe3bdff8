"""Hand–eye calibration on a running rig: the robot visits poses while the tracker reports the probe marker.

The same procedure for the mock rig (`spinemotion demo`) and a real one (`spinemotion calibrate hand-eye`):
the robot node moves the flange (`robot/cmd/move_to`, planned and limited by the robot node itself) to tilts
about the probe tip around the start pose; at each target it waits until flange and marker are both still,
averages them, and fusion's `hand_eye` (OpenCV) solves T_O_R and T_F_M from the pairs, with residuals.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque

import numpy as np

from spinemotion.config import RigConfig
from spinemotion.errors import SpinemotionError
from spinemotion.geometry import from_quat, from_rotvec, make_T

log = logging.getLogger(__name__)

COMMANDING_ACTIVE = 4  # FriSessionState


def pose_T(pose) -> np.ndarray:
    """4x4 from a msgs Pose (quaternion xyzw + position)."""
    q, p = pose.orientation, pose.position
    return from_quat([q.x, q.y, q.z, q.w], [p.x, p.y, p.z])


def hand_eye_poses(T_R_F0: np.ndarray, tip_F: np.ndarray, count: int, rng: np.random.Generator,
                   max_tilt_deg: float = 12.0) -> list:
    """Flange targets around the start pose: tilts of max/2..max about the probe tip, lifted 1-2 cm
    (hand-eye needs rotations about different axes; the tip pivot keeps the probe over the table)."""
    targets = []
    tip_R = T_R_F0[:3, :3] @ tip_F + T_R_F0[:3, 3]
    for k in range(count):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        angle = np.radians(max_tilt_deg * (0.5 + 0.5 * (k % 3) / 2.0))
        R = from_rotvec(axis * angle)
        lift = make_T(t=[0.0, 0.0, 0.01 + 0.01 * (k % 2)])
        pivot = make_T(t=tip_R) @ R @ make_T(t=-tip_R)
        targets.append(lift @ pivot @ T_R_F0)
    return targets


def calibrate_hand_eye(bus, config: RigConfig, count: int, stop: threading.Event, rearm: bool = False,
                       marker: str = "probe", max_tilt_deg: float = 12.0,
                       seed: int = 7) -> tuple[np.ndarray, dict]:
    """(T_O_R, residuals) from paired flange poses and tracked marker poses, collected over the bus.

    `rearm`: reset the robot once if it is not commanding (the unattended mock rig); an operator's rig
    must be commanding already, and this raises with the reason instead."""
    from spinemotion.control.protocol import pose_msg
    from spinemotion.drivers.kuka.node import tool_transform
    from spinemotion.fusion.calibration import hand_eye
    from spinemotion.msgs import CommandReply, MoveToRequest, RobotState, TrackerTools

    flange: deque = deque(maxlen=500)
    markers: deque = deque(maxlen=500)

    def on_state(msg: RobotState) -> None:
        if msg.HasField("T_R_F"):
            flange.append((int(msg.stamp_ns), pose_T(msg.T_R_F)))

    def on_tools(msg: TrackerTools) -> None:
        for tool in msg.tools:
            if tool.name == marker and tool.status == 0:  # TOOL_OK
                markers.append((int(msg.stamp_ns), pose_T(tool.T_O_T)))

    states = bus.subscriber("robot/state", RobotState, on_state, maxlen=64)
    tools = bus.subscriber("tracker/tools", TrackerTools, on_tools, maxlen=64)
    notes: list[str] = []
    try:
        start = wait_commanding(bus, states, stop, notes, rearm=rearm)
        T_R_F0 = pose_T(start.T_R_F)
        tip_F = tool_transform(config.robot.tool_xyz, config.robot.tool_rpy)[:3, 3]
        pairs_R_F, pairs_O_M, skipped = [], [], []
        rng = np.random.default_rng(seed)
        targets = [*hand_eye_poses(T_R_F0, tip_F, count, rng, max_tilt_deg), T_R_F0]
        for i, T in enumerate(targets):
            if stop.is_set():
                break
            request = MoveToRequest(stamp_ns=time.time_ns(), flange=pose_msg(T), velocity_scale=0.5,
                                    wait=True)
            try:
                reply = bus.call("robot", "move_to", request, CommandReply, 30.0)
            except SpinemotionError as err:
                skipped.append(f"pose {i}: {err}")
                continue
            if not (reply.accepted and reply.done):
                skipped.append(f"pose {i}: {reply.reason}")
                continue
            if i == len(targets) - 1:
                break  # back at the start pose
            pair = still_pair(flange, markers, T)
            if isinstance(pair, str):
                skipped.append(f"pose {i}: {pair}")
                continue
            pairs_R_F.append(pair[0])
            pairs_O_M.append(pair[1])
    finally:
        states.undeclare()
        tools.undeclare()
    if stop.is_set():
        raise SpinemotionError(f"hand-eye: stopped after {len(pairs_R_F)} of {count} poses")
    if len(pairs_R_F) < 3:
        raise SpinemotionError(f"hand-eye: only {len(pairs_R_F)} usable poses of {count}: "
                               f"{'; '.join(skipped)}")
    T_O_R, T_F_M, residuals = hand_eye(pairs_R_F, pairs_O_M)
    residuals["skipped"] = skipped
    residuals["notes"] = notes
    residuals["T_F_M"] = T_F_M.tolist()
    return T_O_R, residuals


def wait_commanding(bus, states, stop: threading.Event, notes: list[str], timeout_s: float = 20.0,
                    rearm: bool = False):
    """The robot's latest state once it commands; with `rearm`, one robot/cmd/reset (noted) first."""
    for attempt in range(2 if rearm else 1):
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline and not stop.is_set():
            msg = states.latest()
            if msg is not None and msg.session_state == COMMANDING_ACTIVE and msg.HasField("T_R_F"):
                return msg
            time.sleep(0.1)
        if rearm and attempt == 0:
            notes.append(rearm_robot(bus, "before hand-eye calibration"))
    msg = states.latest()
    where = f"FRI session state {msg.session_state}" if msg is not None else "no robot/state"
    raise SpinemotionError(f"hand-eye: the robot is not commanding ({where}); start the robot node and "
                           "the Sunrise application, or reset it (robot/cmd/reset)")


def rearm_robot(bus, when: str) -> str:
    """robot/cmd/reset, as the unattended operator: on a starved 2-core machine the FRI link can miss
    its 100 ms deadline, and the robot node (rightly) waits for an operator's reset. Returns the note."""
    from spinemotion.msgs import CommandReply, SimpleRequest

    reply = bus.call("robot", "reset", SimpleRequest(stamp_ns=time.time_ns(), reason=f"demo: {when}"),
                     CommandReply, 20.0)
    note = f"the FRI session had left commanding {when}; re-armed with robot/cmd/reset"
    log.warning("demo: %s (%s)", note, reply.reason or "ok")
    return note


def mean_pose(Ts: list[np.ndarray]) -> np.ndarray:
    from scipy.spatial.transform import Rotation

    R = Rotation.from_matrix(np.stack([T[:3, :3] for T in Ts])).mean().as_matrix()
    return make_T(R, np.mean([T[:3, 3] for T in Ts], axis=0))


def spread_m(Ts: list[np.ndarray]) -> float:
    p = np.array([T[:3, 3] for T in Ts])
    return float(np.max(np.linalg.norm(p - p.mean(axis=0), axis=1)))


def still_pair(flange: deque, marker: deque, target: np.ndarray, window_s: float = 0.6,
               tries: int = 6) -> tuple[np.ndarray, np.ndarray] | str:
    """Mean flange and marker poses over a window in which both were still (by their own stamps: a
    loaded machine delivers tracker frames late), or why there was none."""
    reason = "no samples"
    for _ in range(tries):
        since = time.time_ns()
        time.sleep(window_s)
        F = [T for t, T in list(flange) if t >= since]
        M = [T for t, T in list(marker) if t >= since]
        if len(F) < 3 or len(M) < 5:
            reason = f"{len(F)} robot states and {len(M)} marker poses in {window_s} s"
            continue
        if spread_m(F) > 0.1e-3 or spread_m(M) > 1.0e-3:
            reason = f"still moving (flange {spread_m(F) * 1e3:.2f} mm, marker {spread_m(M) * 1e3:.2f} mm)"
            continue
        T_R_F = mean_pose(F)
        if np.linalg.norm(T_R_F[:3, 3] - target[:3, 3]) > 2e-3:
            return "the flange is not at the target"
        return T_R_F, mean_pose(M)
    return reason
