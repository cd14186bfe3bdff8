"""`spinemotion bench bus`: publish→receive latency and throughput between two processes on loopback.

Phase 1 publishes a 256x256 uint8 frame at 60 Hz and a robot state at 1 kHz together, as the rig
does, and the subscriber process measures each message's latency from its `stamp_ns` (both
processes read the same host clock). Phase 2 publishes robot states as fast as one process can and
counts what the subscriber receives per second.
"""

from __future__ import annotations

import multiprocessing as mp
import time

import numpy as np

from spinemotion.bus import Bus, free_port
from spinemotion.config import ZenohSettings
from spinemotion.msgs import Pose, RobotState, UsFrame

RIG = "bench"


def _settings(port: int) -> ZenohSettings:
    return ZenohSettings(hub=f"tcp/127.0.0.1:{port}")


def robot_state(seq: int) -> RobotState:
    q = [0.1 * i for i in range(7)]
    return RobotState(
        stamp_ns=time.time_ns(), sequence=seq, joint_position=q, commanded_joint_position=q,
        joint_torque=q, external_torque=q, T_R_F=Pose(), session_state=4, quality=3,
    )


def _subscriber(port: int, ready: mp.Event, done: mp.Event, results: mp.Queue) -> None:
    image_lat: list[int] = []
    state_lat: list[int] = []
    flood = {"n": 0, "first": 0, "last": 0}

    def on_image(msg: UsFrame) -> None:
        image_lat.append(time.time_ns() - msg.stamp_ns)

    def on_state(msg: RobotState) -> None:
        now = time.time_ns()
        if msg.controller == "flood":
            if flood["n"] == 0:
                flood["first"] = now
            flood["n"] += 1
            flood["last"] = now
        else:
            state_lat.append(now - msg.stamp_ns)

    with Bus(_settings(port), RIG, "bench_sub") as bus:
        bus.subscriber("us/frame", UsFrame, on_image)
        bus.subscriber("robot/state", RobotState, on_state)
        ready.set()
        done.wait(timeout=600)
        time.sleep(0.3)
        results.put({"image": image_lat, "state": state_lat, "flood": flood})


def _paced(period_s: float, duration_s: float):
    start = time.perf_counter()
    n = 0
    while (elapsed := time.perf_counter() - start) < duration_s:
        yield n
        n += 1
        delay = start + n * period_s - time.perf_counter()
        if delay > 0:
            time.sleep(delay)
    del elapsed


def run(duration_s: float = 10.0, flood_s: float = 2.0) -> dict[str, float]:
    port = free_port()
    ctx = mp.get_context("spawn")
    ready, done, results = ctx.Event(), ctx.Event(), ctx.Queue()
    with Bus(_settings(port), RIG, "bench_pub") as bus:  # binds the hub
        sub = ctx.Process(target=_subscriber, args=(port, ready, done, results), daemon=True)
        sub.start()
        if not ready.wait(timeout=30):
            raise RuntimeError("bench subscriber did not start")
        image_pub = bus.publisher("frame", UsFrame, node="us")
        state_pub = bus.publisher("state", RobotState, node="robot")
        time.sleep(1.0)  # let the peers link
        pixels = np.random.default_rng(0).integers(0, 255, (256, 256), dtype=np.uint8).tobytes()
        images = 0
        for n in _paced(0.001, duration_s):
            state_pub.put(robot_state(n))
            if n % 17 == 0:  # 1000/17 ≈ 59 Hz
                image_pub.put(UsFrame(stamp_ns=time.time_ns(), frame_counter=images, width=256, height=256,
                                      spacing_x=1.5e-4, spacing_y=2.5e-4, data=pixels))
                images += 1
        time.sleep(0.5)
        flood_sent = 0
        end = time.perf_counter() + flood_s
        flood_msg = robot_state(0)
        flood_msg.controller = "flood"
        while time.perf_counter() < end:
            flood_msg.stamp_ns = time.time_ns()
            flood_msg.sequence = flood_sent
            state_pub.put(flood_msg)
            flood_sent += 1
        done.set()
        out = results.get(timeout=60)
        sub.join(timeout=10)
    image_ms = np.array(out["image"]) / 1e6
    state_ms = np.array(out["state"]) / 1e6
    flood = out["flood"]
    flood_span_s = max((flood["last"] - flood["first"]) / 1e9, 1e-9)
    return {
        "duration_s": duration_s,
        "images_sent": images,
        "images_received": int(image_ms.size),
        "image_latency_p50_ms": float(np.percentile(image_ms, 50)),
        "image_latency_p99_ms": float(np.percentile(image_ms, 99)),
        "states_received": int(state_ms.size),
        "state_latency_p50_ms": float(np.percentile(state_ms, 50)),
        "state_latency_p99_ms": float(np.percentile(state_ms, 99)),
        "state_msgs_per_s": flood["n"] / flood_span_s,
        "flood_sent": flood_sent,
        "flood_received": flood["n"],
        "goal": {"image_latency_p99_ms": 2.0, "state_latency_p99_ms": 1.0},
    }
