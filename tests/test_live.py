"""The live-tracking meter behind `bench pipeline` and `bench soak`: figures from stamped messages and
per-node /proc samples (the graph run itself is tested in tests/test_demo.py, on the short demo)."""

from __future__ import annotations

import os
import time

import pytest

from spinemotion.control.live import (
    LiveMeter,
    RssSampler,
    SpeedProbe,
    add_error_per_minute,
    live_figures,
    per_minute,
    proc_cpu_ns,
    proc_rss_bytes,
    untracked_frames,
)

MS = 1_000_000


def test_figures_from_stamps_counters_and_gaps() -> None:
    meter, t0 = LiveMeter(), 1_000_000 * 10**9
    for i in range(0, 300):  # 10 s of frames at 30 Hz; every third frame tracked, 40 ms after its stamp
        stamp = t0 + i * 33 * MS
        # the grabber publishes 1 ms after the stamp; perception receives at 3 ms, publishes at 25 ms
        # (and one in ten at 95 ms); fusion receives the motion at 29 ms
        meter.frames.append((stamp, stamp + 2 * MS, i, stamp + 1 * MS))
        if i % 3 == 0:
            done = (95 if i % 30 == 0 else 25) * MS
            meter.motions.append((stamp, stamp + 30 * MS, i, stamp + 3 * MS, stamp + done))
            meter.poses.append((stamp, stamp + 40 * MS, stamp + 41 * MS, stamp + 29 * MS))
            meter.bends.append((stamp, i))
    for k, (late, replies) in enumerate([(0, 0), (1, 2000)]):
        meter.health.setdefault("robot", []).append((t0 + k * 9 * 10**9, 0, {
            "replies": replies, "late_replies": late, "lost_packets": 0, "timeouts": 0, "cycles": replies}))
    for k, (timeouts, samples) in enumerate([(2, 100), (5, 2500)]):
        meter.health.setdefault("ft", []).append((t0 + k * 9 * 10**9, 0, {
            "ft_samples": samples, "ft_missing": 0, "ft_timeouts": timeouts, "ft_reconnects": 0}))
    out = live_figures(meter, (t0, t0 + 299 * 33 * MS))
    assert out["frame_to_pose_latency_p50_ms"] == pytest.approx(40.0)
    assert out["stages_ms"]["grabber_to_bus"]["p95_ms"] == pytest.approx(2.0)
    by_node = out["stages_by_node_ms"]
    assert by_node["grabber_published"]["p50_ms"] == pytest.approx(1.0)
    assert by_node["perception_received"]["p50_ms"] == pytest.approx(3.0)
    assert by_node["motion_published"]["p50_ms"] == pytest.approx(25.0)
    assert by_node["motion_published"]["max_ms"] == pytest.approx(95.0)
    assert by_node["fusion_received"]["p95_ms"] == pytest.approx(29.0)
    assert by_node["poses_published"]["p50_ms"] == pytest.approx(40.0)
    assert out["tracking_hz"] == pytest.approx(1000 / 99, rel=0.02)
    assert out["frames_not_tracked"] == 2 * 99
    assert out["frames_not_tracked_fraction"] == pytest.approx(2 / 3, rel=0.01)
    assert out["fri_late_fraction"] == pytest.approx(1 / 2000)
    assert out["counters"]["us"]["us_dropped"] is None  # no us health heard: unknown, not zero
    assert out["counters"]["ft"] == {"ft_samples": 2400, "ft_missing": 0, "ft_timeouts": 3,
                                     "ft_reconnects": 0}
    assert out["per_minute"][0]["poses"] == 100
    assert out["per_minute"][0]["frames_not_tracked"] == 2 * 99  # where the drops were, by minute


def test_counters_of_two_nodes_are_read_at_the_same_window_ends() -> None:
    """The emulated US machine and the grabber count the same 30 Hz frames but publish their health
    at different phases of their seconds: read at the window's ends, they agree to a frame (their
    first and last samples inside the window are 27 frames apart)."""
    meter, t0 = LiveMeter(), 1_000_000 * 10**9
    for k in range(12):
        for node, key, phase_s in (("mock_us", "sent", 0.0), ("us", "us_frames", 0.9)):
            t = t0 + int((k + phase_s) * 1e9)
            meter.health.setdefault(node, []).append((t, 0, {key: round((t - t0) * 30e-9)}))
    out = live_figures(meter, (t0 + int(1.5e9), t0 + int(10.5e9)))
    assert out["counters"]["mock_us"]["sent"] == 270
    assert abs(out["counters"]["us"]["us_frames"] - 270) <= 1


def test_error_per_minute_follows_the_sampled_poses() -> None:
    """Three minutes of poses, sampled poses drifting 0.5 -> 2.5 mm; the third minute has none."""
    import numpy as np

    t0 = 1_000_000 * 10**9
    stamps = t0 + np.arange(0, 170 * 10**9, 10**9, dtype=np.int64)
    poses = np.stack([stamps, stamps + 30 * MS, stamps + 31 * MS], axis=1)
    rows = per_minute(poses, poses[:, :2])
    trials = [{"stamp_ns": int(t0 + s * 10**9), "overall": {"median_mm": e}}
              for s, e in ((0, 0.5), (20, 0.7), (40, 0.6), (61, 2.5), (100, 2.1))]
    add_error_per_minute(rows, trials)
    assert [r["error_median_mm"] for r in rows] == [0.6, 2.3, None]


def test_frames_not_tracked_are_counted_in_the_minute_of_their_gap() -> None:
    """Two minutes of bends at 30 Hz: 3 frames missing at 20 s, 1 at 60 s and 2 at 90 s."""
    import numpy as np

    t0 = 1_000_000 * 10**9
    counters = np.setdiff1d(np.arange(0, 3600), [600, 601, 602, 1800, 2700, 2701])
    bends = np.stack([t0 + counters * (10**9 // 30), counters], axis=1).astype(np.int64)
    untracked = untracked_frames(bends)
    assert untracked[:, 1].tolist() == [3, 1, 2]
    assert untracked[0, 0] == bends[600, 0]  # stamped with the frame after the gap (603)
    poses = np.stack([bends[:, 0], bends[:, 0] + 30 * MS, bends[:, 0] + 31 * MS], axis=1)
    rows = per_minute(poses, poses[:, :2], untracked)
    assert [r["frames_not_tracked"] for r in rows] == [3, 3]  # the frame after 1800 is in minute 1
    assert untracked_frames(bends[:1]).shape == (0, 2)


def test_the_last_partial_minute_counts_frames_only_up_to_the_last_pose() -> None:
    """70 s of poses at 10 Hz and frames at 30 Hz, frames going on 5 s after the last pose."""
    import numpy as np

    t0 = 1_000_000 * 10**9
    pose_stamps = t0 + np.arange(0, 70 * 10**9, 10**8, dtype=np.int64)
    frame_stamps = t0 + np.arange(0, 75 * 10**9, 10**9 // 30, dtype=np.int64)
    poses = np.stack([pose_stamps, pose_stamps + 30 * MS, pose_stamps + 31 * MS], axis=1)
    rows = per_minute(poses, np.stack([frame_stamps, frame_stamps + MS], axis=1))
    assert [r["minute"] for r in rows] == [0, 1]
    for row in rows:
        assert row["tracking_hz"] == pytest.approx(10, rel=0.02)
        assert row["us_frame_hz"] == pytest.approx(30, rel=0.02)


CHILD = """
import sys, time
sys.stdin.readline()                      # go: the sampler has its first sample
blob = bytearray(40 * 2**20)
for i in range(0, len(blob), 4096):
    blob[i] = 1                           # 40 MB, touched
cpu0, deadline = time.process_time(), time.monotonic() + 10.0
while time.process_time() - cpu0 < 0.1 and time.monotonic() < deadline:
    pass                                  # 0.1 s of CPU, however long a loaded machine takes to give it
print("done", flush=True)
sys.stdin.readline()
"""


def test_proc_samples_of_a_live_process_and_its_figures() -> None:
    """A fresh child process (in this one, pytest's earlier tests leave freed memory that a new
    allocation reuses without growing the RSS) allocates 40 MB and burns CPU while it is sampled."""
    import subprocess
    import sys

    assert proc_rss_bytes(os.getpid()) > 10 * 2**20 and proc_cpu_ns(os.getpid()) > 0
    assert proc_rss_bytes(2**22 + 12345) is None  # no such process
    child = subprocess.Popen([sys.executable, "-c", CHILD], stdin=subprocess.PIPE, stdout=subprocess.PIPE,
                             text=True)
    try:
        sampler = RssSampler()
        sampler.start({"child": child.pid}, period_s=0.05)
        deadline = time.monotonic() + 30.0
        while not sampler.samples.get("child") and time.monotonic() < deadline:
            time.sleep(0.01)
        child.stdin.write("go\n")
        child.stdin.flush()
        assert child.stdout.readline().strip() == "done"
        time.sleep(0.2)  # samples after it
        sampler.stop()
    finally:
        child.communicate("end\n", timeout=30)
    fig = sampler.figures(None)["child"]
    assert fig["growth_mb"] >= 30 and fig["slope_mb_per_min"] > 0 and fig["cpu_percent"] > 0, fig
    assert fig["anon_growth_mb"] >= 30 and fig["anon_slope_mb_per_min"] > 0, fig  # a heap allocation


def _finished_demo_run(root, track_segment_every: int):
    """A source as a finished demo leaves it, as far as live_config reads it: rig.yaml, calibration,
    the tracked direction's registration and the model's frames.json (contents are not read here)."""
    from spinemotion.config import dump_config
    from spinemotion.control.demo import DemoOptions, derived_config

    config = derived_config(DemoOptions(out=root, directions=["left_lateral"], free_ports=True), root)
    config.perception.track_segment_every = track_segment_every  # the source build's own setting
    for name in ("T_C_O", "T_O_R", "T_F_U"):
        path = root / "calibration" / f"{name}.json"
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text("{}")
        setattr(config.calibration, name, path)
    (root / "scan").mkdir()
    (root / "scan" / "registration_left_lateral.json").write_text("{}")
    (root / "model").mkdir()
    (root / "model" / "frames.json").write_text("{}")
    (root / "rig.yaml").write_text(dump_config(config))
    return root


def test_a_live_run_takes_its_settings_from_the_base_config_not_the_source(tmp_path) -> None:
    """bench pipeline/soak --source DIR [--base-config FILE]: DIR lends its calibration, model and
    registration; the rig's settings are configs/mock.yaml's, or FILE's when given."""
    from spinemotion.config import dump_config, load_config
    from spinemotion.control.live import LiveOptions, live_config
    from spinemotion.errors import ConfigError

    source = _finished_demo_run(tmp_path / "source", track_segment_every=7)
    default = live_config(LiveOptions(source=source), tmp_path / "a")
    mock = load_config("configs/mock.yaml")
    assert default.perception.track_segment_every == mock.perception.track_segment_every
    assert default.calibration.T_F_U == tmp_path / "a" / "calibration" / "T_F_U.json"
    registration = tmp_path / "a" / "scan" / "registration_left_lateral.json"
    assert default.fusion.registrations == {"left_lateral": registration}

    base = mock
    base.perception.track_segment_every = 5
    (tmp_path / "base.yaml").write_text(dump_config(base))
    chosen = live_config(LiveOptions(source=source, base_config=tmp_path / "base.yaml"), tmp_path / "b")
    assert chosen.perception.track_segment_every == 5
    assert chosen.zenoh.hub != default.zenoh.hub  # still its own loopback endpoints

    with pytest.raises(ConfigError, match=r"missing\.yaml: base rig config not found"):
        live_config(LiveOptions(source=source, base_config=tmp_path / "missing.yaml"), tmp_path / "c")


def test_the_speed_probe_times_its_work_and_reports_it_per_window_and_minute() -> None:
    """The probe's own timing is real CPU time; its figures keep to the window and the minutes."""
    speed = SpeedProbe()
    assert 0.1 < speed.work_ms() < 1000.0
    speed.start(period_s=0.01)
    time.sleep(0.2)
    speed.stop()
    assert len(speed.samples) >= 3 and all(ms > 0 for _, ms in speed.samples)
    t0 = 5 * 60 * 10**9
    speed.samples = [(t0 + k * 10**10, ms) for k, ms in enumerate([4.0, 4.0, 9.0, 5.0, 6.0, 7.0, 20.0])]
    assert speed.figures((t0, t0 + 55 * 10**9)) == {"samples": 6, "p50_ms": 5.5, "min_ms": 4.0, "max_ms": 9.0}
    assert speed.figures((0, 1)) == {"samples": 0}
    rows = [{"minute": 0}, {"minute": 1}, {"minute": 2}]
    speed.per_minute(rows, t0)
    assert [r["speed_probe_ms"] for r in rows] == [5.5, 20.0, None]
