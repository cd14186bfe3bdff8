"""`us` and `mock_us` nodes end to end over Zenoh: B-mode frames rendered from the probe pose on
`sim/probe` reach `us/frame` through MJPEG over HTTP and cv2.VideoCapture, or OpenIGTLink."""

from __future__ import annotations

import time

import numpy as np
import pytest

from spinemotion.bus import Bus, free_port
from spinemotion.config import NodeSpec, UsConfig
from spinemotion.drivers.us.node import run as run_us
from spinemotion.mock_hw.us.emulator import decode_stamp_strip
from spinemotion.mock_hw.us.node import run as run_mock_us
from spinemotion.msgs import Pose, Quaternion, SimProbeState, UsFrame, Vector3
from spinemotion.node import NodeThread, wait_for


@pytest.mark.parametrize("scheme", ["http", "igtl"])
def test_frames_reach_us_frame(rig_config, scheme):
    port = free_port()
    url = f"http://127.0.0.1:{port}/stream.mjpg" if scheme == "http" else f"igtl://127.0.0.1:{port}"
    rig_config.us = UsConfig(url=url, roi=(160, 80, 320, 240) if scheme == "http" else None)
    rig_config.nodes = [NodeSpec(name="mock_us", args={"source": "plane", "stamp_strip": True,
                                                       "igtl_port": free_port()})]
    frames: list[UsFrame] = []
    with Bus.from_config(rig_config, "test") as bus:
        bus.subscriber("us/frame", UsFrame, lambda m: frames.append((time.time_ns(), m)))
        sim = bus.publisher("probe", SimProbeState, node="sim")
        with NodeThread(run_mock_us, rig_config, "mock_us"), NodeThread(run_us, rig_config, "us"):
            assert wait_for(lambda: len(frames) > 3, 20.0), "no us/frame within 20 s"
            dark = frames[-1][1]
            sim.put(SimProbeState(stamp_ns=time.time_ns(), in_contact=True, contact_force=Vector3(z=5.0),
                                  T_R_F=Pose(position=Vector3(x=0.6, z=0.35), orientation=Quaternion(x=1.0))))
            start = len(frames)
            time.sleep(1.0)
            got = frames[start:]
    assert 20 <= len(got) <= 36
    received_ns, last = got[-1]
    image = np.frombuffer(last.data, np.uint8).reshape(last.height, last.width)
    assert (last.width, last.height) == ((320, 240) if scheme == "http" else (256, 256))
    assert (last.spacing_x, last.spacing_y) == pytest.approx((0.15e-3, 0.25e-3))
    assert 0 < received_ns - decode_stamp_strip(image) < 150e6  # render -> on the bus
    dark_level = np.frombuffer(dark.data, np.uint8)[16 * dark.width:].mean()
    assert image[16:].mean() > 3 * dark_level  # in contact: speckle and the bone echo
    counters = [m.frame_counter for _, m in got]
    assert counters == list(range(counters[0], counters[0] + len(got)))
    assert sum(m.dropped for _, m in got) <= 1
