"""A recorder killed with SIGKILL loses at most its open chunk; `recover` saves the rest."""

from __future__ import annotations

import signal
import subprocess
import sys
import time

import numpy as np
import yaml

from spinemotion.bus import Bus
from spinemotion.msgs import UsFrame
from spinemotion.recording import CHUNK_SIZE, read_recording, recover

FRAME_BYTES = 256 * 256


def test_sigkilled_recorder_loses_at_most_the_open_chunk(rig_config, tmp_path):
    config_path = tmp_path / "rig.yaml"
    config_path.write_text(yaml.safe_dump({"rig": rig_config.rig, "zenoh": {"hub": rig_config.zenoh.hub}}))
    out = tmp_path / "session.mcap"
    with Bus.from_config(rig_config, "us") as bus:  # holds the hub, so the recorder joins it
        recorder = subprocess.Popen(
            [sys.executable, "-m", "spinemotion", "record", str(out), "--config", str(config_path),
             "--keys", f"spinemotion/{rig_config.rig}/us/frame"], stderr=subprocess.PIPE)
        bus.wait_for_nodes({"recorder"}, timeout_s=30)
        pub = bus.publisher("frame", UsFrame)
        time.sleep(0.5)
        pixels = np.random.default_rng(0).integers(0, 255, FRAME_BYTES, dtype=np.uint8).tobytes()
        sent = 125  # about 8 MiB with their Foxglove views: several full chunks and an open one
        for i in range(sent):
            pub.put(UsFrame(stamp_ns=time.time_ns(), frame_counter=i, width=256, height=256, data=pixels))
            time.sleep(0.01)
        time.sleep(1.0)  # everything has reached the recorder's process
        recorder.send_signal(signal.SIGKILL)
        recorder.wait(timeout=10)

    report = recover(out, tmp_path / "recovered.mcap")
    assert not report.complete and report.error, "a killed recorder leaves no summary"
    recovered = list(read_recording(report.out))  # the copy is a sound file
    topic = f"spinemotion/{rig_config.rig}/us/frame"
    counters = [UsFrame.FromString(m.data).frame_counter for m in recovered if m.topic == topic]
    lost = sent - len(counters)
    per_chunk = CHUNK_SIZE // (2 * FRAME_BYTES) + 1  # each frame is written with its Foxglove view
    assert counters == list(range(len(counters))), "recovered messages are the first ones, in order"
    assert 0 <= lost <= per_chunk, f"lost {lost} messages, more than one chunk ({per_chunk})"
    assert len(counters) >= sent - per_chunk
    print(f"recovered {len(counters)} of {sent} frames; lost {lost} (bound {per_chunk})")
