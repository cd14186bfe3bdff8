"""Recording when the disk refuses: an unwritable path, a file-size limit (EFBIG, a real recorder process
under RLIMIT_FSIZE) and a full disk (ENOSPC on a 2 MB tmpfs, when this machine lets the test mount one).
Each gives a clear error naming the file and the cause in the recorder's health, counted; the recorder
stays up, the rest of the bus goes on, and what was written before is recovered."""

from __future__ import annotations

import os
import resource
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest

from spinemotion.bus import Bus
from spinemotion.config import NodeSpec, RigConfig, dump_config
from spinemotion.errors import SpinemotionError
from spinemotion.msgs import NodeHealth, UsFrame
from spinemotion.node import wait_for
from spinemotion.recording import Recorder, recover, run_node

FRAME_SIDE = 128  # random pixels: incompressible, 16 kB a frame (+ its Foxglove view)


@contextmanager
def recorder_thread(config: RigConfig) -> Iterator[None]:
    stop = threading.Event()
    thread = threading.Thread(target=run_node, args=(config, "recorder", stop), daemon=True)
    thread.start()
    try:
        yield
    finally:
        stop.set()
        thread.join(timeout=15)
        assert not thread.is_alive(), "the recorder node did not stop"


def publish_frames(bus: Bus, seconds: float, rate_hz: float = 100.0) -> int:
    """Random frames on us/frame (counter 0, 1, …) for `seconds`; returns how many."""
    publisher = bus.publisher("frame", UsFrame, node="us")
    rng = np.random.default_rng(0)
    n, end = 0, time.monotonic() + seconds
    while time.monotonic() < end:
        data = rng.integers(0, 256, FRAME_SIDE * FRAME_SIDE, dtype=np.uint8).tobytes()
        publisher.put(UsFrame(stamp_ns=time.time_ns(), frame_counter=n, width=FRAME_SIDE, height=FRAME_SIDE,
                              spacing_x=1e-4, spacing_y=1e-4, data=data))
        n += 1
        time.sleep(1.0 / rate_hz)
    return n


def last_health(store: list[NodeHealth]) -> NodeHealth | None:
    return store[-1] if store else None


def check_recovered_prefix(path: Path, tmp_path: Path) -> int:
    """What the torn file still holds is a gap-free prefix of what was published."""
    report = recover(path, tmp_path / "recovered.mcap")
    from spinemotion.recording import read_recording

    counters = [UsFrame.FromString(m.data).frame_counter for m in read_recording(report.out)
                if m.topic.startswith("spinemotion/") and m.topic.endswith("/us/frame")]
    assert counters == list(range(len(counters))), counters[:20]
    return len(counters)


def test_unwritable_path_is_a_clear_counted_error_and_the_node_stays_up(rig_config, tmp_path):
    blocker = tmp_path / "not-a-folder"
    blocker.write_text("a file where the recording folder should be")
    out = blocker / "session.mcap"
    rig_config.nodes = [NodeSpec(name="recorder", args={"out": str(out)})]
    health: list[NodeHealth] = []
    frames: list[UsFrame] = []
    with Bus.from_config(rig_config, "test") as bus:
        with pytest.raises(SpinemotionError, match=r"not-a-folder/session\.mcap: cannot open for recording: "
                                                   r".*not-a-folder is a file, not a folder"):
            Recorder(bus, out)
        bus.subscriber("recorder/health", NodeHealth, health.append)
        bus.subscriber("us/frame", UsFrame, frames.append)
        with recorder_thread(rig_config):
            assert wait_for(lambda: last_health(health) is not None, 10.0)
            h = last_health(health)
            assert h.status == "error" and str(out) in h.message and "is a file, not a folder" in h.message
            assert h.counters["open_errors"] == 1
            assert "recorder" in bus.alive_nodes()          # up, saying why, not crash-looping
            sent = publish_frames(bus, 0.3)                 # the rest of the session goes on
            assert wait_for(lambda: len(frames) == sent, 5.0)


@pytest.mark.skipif(os.geteuid() == 0, reason="root ignores permission bits (the path under a file runs)")
def test_read_only_folder_is_a_clear_error(rig_config, tmp_path):
    folder = tmp_path / "ro"
    folder.mkdir()
    folder.chmod(0o500)
    try:
        with Bus.from_config(rig_config, "test") as bus, pytest.raises(SpinemotionError, match="EACCES"):
            Recorder(bus, folder / "session.mcap")
    finally:
        folder.chmod(0o700)


def _limit_file_size(limit: int):
    def apply() -> None:
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    return apply


def test_file_size_limit_stops_the_recording_with_efbig_and_keeps_what_was_written(rig_config, tmp_path):
    """A real recorder process under RLIMIT_FSIZE: its writes past 2.5 MB fail with EFBIG (Python ignores
    SIGXFSZ), as a full disk fails them with ENOSPC."""
    out = tmp_path / "session.mcap"
    rig_config.nodes = [NodeSpec(name="recorder", args={"out": str(out)})]
    config_path = tmp_path / "rig.yaml"
    config_path.write_text(dump_config(rig_config))
    health: list[NodeHealth] = []
    frames: list[UsFrame] = []
    with Bus.from_config(rig_config, "test") as bus:
        bus.subscriber("recorder/health", NodeHealth, health.append)
        bus.subscriber("us/frame", UsFrame, frames.append, maxlen=10000)
        process = subprocess.Popen(
            [sys.executable, "-m", "spinemotion", "node", "recorder", "--config", str(config_path)],
            preexec_fn=_limit_file_size(2_500_000), stderr=subprocess.PIPE, text=True)
        try:
            assert wait_for(lambda: (h := last_health(health)) is not None and h.status == "ok", 60.0)
            sent = publish_frames(bus, 2.5)  # ~4 MB of frames, twice that with their Foxglove views
            assert wait_for(lambda: (h := last_health(health)) is not None and h.status == "error", 10.0)
            h = last_health(health)
            assert str(out) in h.message and "File too large (EFBIG)" in h.message, h.message
            assert h.counters["write_errors"] >= 1 and h.counters["dropped_after_error"] > 0
            assert process.poll() is None and "recorder" in bus.alive_nodes()  # still up
            assert wait_for(lambda: len(frames) == sent, 5.0)  # the bus never noticed
        finally:
            process.send_signal(signal.SIGTERM)
            _, stderr = process.communicate(timeout=30)
    assert process.returncode == 0, stderr[-2000:]
    assert stderr.count("write failed after") == 1  # logged once, not once per sample
    assert out.stat().st_size <= 2_500_000
    recovered = check_recovered_prefix(out, tmp_path)
    assert recovered >= 60, recovered  # the chunks finished before the limit: 1 MB chunks, 2 of them
    print(f"\nEFBIG: {sent} frames sent, {recovered} recovered from the {out.stat().st_size} B file")


@contextmanager
def small_tmpfs(where: Path, size: str = "2m") -> Iterator[Path]:
    where.mkdir()
    mount = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(where)],
                           capture_output=True, text=True)
    if mount.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here ({mount.stderr.strip()}); the EFBIG test covers a full disk")
    try:
        yield where
    finally:
        subprocess.run(["umount", "-l", str(where)], check=False)


@pytest.mark.skipif(os.geteuid() != 0, reason="mounting a small tmpfs needs root")
def test_full_disk_is_a_clear_error_and_the_session_goes_on(rig_config, tmp_path):
    with small_tmpfs(tmp_path / "disk") as disk:
        out = disk / "session.mcap"
        rig_config.nodes = [NodeSpec(name="recorder", args={"out": str(out)})]
        health: list[NodeHealth] = []
        frames: list[UsFrame] = []
        with Bus.from_config(rig_config, "test") as bus:
            bus.subscriber("recorder/health", NodeHealth, health.append)
            bus.subscriber("us/frame", UsFrame, frames.append, maxlen=10000)
            with recorder_thread(rig_config):
                assert wait_for(lambda: (h := last_health(health)) is not None and h.status == "ok", 10.0)
                sent = publish_frames(bus, 2.0)
                assert wait_for(lambda: (h := last_health(health)) is not None and h.status == "error", 10.0)
                h = last_health(health)
                assert str(out) in h.message and "No space left on device (ENOSPC)" in h.message, h.message
                assert h.counters["write_errors"] >= 1 and h.counters["dropped_after_error"] > 0
                assert wait_for(lambda: len(frames) == sent, 5.0)
        recovered = check_recovered_prefix(out, tmp_path)
        assert recovered >= 30, recovered  # the one 1 MB chunk that fitted
        print(f"\nENOSPC: {sent} frames sent, {recovered} recovered from the full 2 MB tmpfs")
