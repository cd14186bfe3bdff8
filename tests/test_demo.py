"""The issue-9 integration test: a shorter `spinemotion demo` (one direction, a short live-tracking hold,
the neutral CBCT and its model kept in pytest's cache between runs) through the real node graph —
emulators and drivers in their own processes, talking over their wire protocols and Zenoh on
loopback, on this test's own hub, rig name and device ports — scored against the simulator's truth
and checked against the fusion issue's goals."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

from spinemotion.control.demo import DemoOptions, derived_config, run_demo

# the short demo runs the real graph: a few minutes on a shared 2-core machine
pytestmark = pytest.mark.timeout(900)

# fusion issue goals (mm): registration median <= 1.0 and mean <= 1.5 overall; motion median <= 1.2
REGISTRATION_MEDIAN_MM, REGISTRATION_MEAN_MM, MOTION_MEDIAN_MM = 1.0, 1.5, 1.2


def test_derived_config_uses_its_own_loopback_endpoints(tmp_path: Path) -> None:
    a = derived_config(DemoOptions(out=tmp_path / "a", free_ports=True, rig="a"), tmp_path / "a")
    b = derived_config(DemoOptions(out=tmp_path / "b", free_ports=True, rig="b"), tmp_path / "b")
    assert a.zenoh.hub != b.zenoh.hub and a.zenoh.hub.startswith("tcp/127.0.0.1:")
    assert a.robot.fri_port != b.robot.fri_port and a.ft.port != b.ft.port and a.us.url != b.us.url
    assert str(tmp_path / "a") in a.tracker.url
    names = [spec.name for spec in a.nodes]
    assert {"recorder", "mock_kuka", "robot", "us", "perception", "fusion"} <= set(names)
    assert a.node("recorder").args["out"] == str(tmp_path / "a" / "session.mcap")


@pytest.fixture(scope="module")
def demo(tmp_path_factory, request):
    out = tmp_path_factory.mktemp("demo")
    options = DemoOptions(out=out, directions=["left_lateral"], tracking_duration_s=15.0, free_ports=True,
                          rig=f"demotest{os.getpid()}", hand_eye_poses=6,
                          cbct_cache=Path(request.config.cache.mkdir("demo-cbct")))
    return run_demo(options)


def test_short_demo_runs_the_protocol_through_the_node_graph(demo) -> None:
    results = demo.results
    assert results["scan"]["status"] == "done", results["scan"]
    assert not {n: c for n, c in results["exit_codes"].items() if c != 0}, results["exit_codes"]
    hand_eye = results["calibration"]["hand_eye_residuals"]
    assert hand_eye["pairs"] >= 5 and hand_eye["translation_rms_mm"] < 0.5
    assert results["registration"]["overall"]["median_mm"] > 0
    tracking = results["tracking"]
    assert tracking["poses_messages"] > 10, tracking.get("error")
    assert tracking["overall"]["median_mm"] > 0
    assert any(d["contact_mean_N"] > 1.0 for d in results["forces"].values()), results["forces"]


def test_short_demo_meets_the_fusion_goals(demo) -> None:
    """Registration and live-tracking accuracy through the whole chain, scored against the simulator."""
    registration = demo.results["registration"]["overall"]
    assert registration["median_mm"] <= REGISTRATION_MEDIAN_MM, registration
    assert registration["mean_mm"] <= REGISTRATION_MEAN_MM, registration
    tracking = demo.results["tracking"]
    assert tracking["poses_messages"] > 10, tracking.get("error")
    assert tracking["overall"]["median_mm"] <= MOTION_MEDIAN_MM, tracking["overall"]


# The rate goal of issue 9 (every 30 Hz frame tracked, frame -> poses p95 <= 50 ms) is a speed goal: it is
# measured by `spinemotion bench pipeline`, not asserted by a timed test (docs/live_tracking.md).


def test_short_demo_writes_session_results_and_a_self_contained_report(demo) -> None:
    assert demo.files["session"].stat().st_size > 100_000
    saved = json.loads(demo.files["results"].read_text())
    assert saved["registration"]["overall"] == pytest.approx(demo.results["registration"]["overall"])
    html = demo.files["report"].read_text()
    assert html.count("data:image/png;base64,") >= 4  # registration picture, s(t), latency, force
    assert "src=\"http" not in html and "Registration error per vertebra" in html


def test_short_soak_measures_memory_fri_drops_and_latency(demo, tmp_path: Path) -> None:
    """`spinemotion bench soak --minutes 0.3` through a fresh graph with this demo's calibration, model and
    registration: every figure of the JSON is measured (the goals are the 30-minute soak's to meet)."""
    import subprocess
    import sys

    out = tmp_path / "soak.json"
    cmd = [sys.executable, "-m", "spinemotion", "bench", "soak", "--minutes", "0.3",
           "--source", str(demo.out), "--out", str(tmp_path / "run"), "--no-record", "--json", str(out)]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    soak = json.loads(out.read_text())
    assert soak["scan"]["status"] == "done", soak["scan"]
    assert {"robot", "perception", "fusion", "us", "mock_us", "mock_kuka"} <= set(soak["memory"])
    for node, memory in soak["memory"].items():
        assert memory["samples"] >= 3 and memory["end_mb"] > 10 and memory["cpu_percent"] >= 0, (node, memory)
    assert isinstance(soak["max_growth_mb"], float)
    assert soak["fri"]["replies"] > 1000 and 0 <= soak["fri_late_fraction"] <= 1
    assert all(isinstance(v, int) for v in soak["drops"].values()), soak["drops"]
    assert isinstance(soak["frames"]["source_clock_skipped"], int), soak["frames"]  # the emulator's own
    assert isinstance(soak["frames"]["source_output_skipped"], int), soak["frames"]
    assert set(soak["goals_met"]) == {"memory", "fri_late", "no_frame_drops", "every_delivered_frame_tracked"}
    assert all(isinstance(row["frames_not_tracked"], int) for row in soak["per_minute"]), soak["per_minute"]
    assert soak["tracking_hz"] > 1 and soak["per_minute"] and soak["per_minute"][0]["latency_p99_ms"] > 0
    assert isinstance(soak["track_reanchors"], int), soak.get("track_reanchors")
    assert 0 < soak["per_minute"][0]["error_median_mm"] < 10, soak["per_minute"]  # scored by the truth
    assert soak["frame_to_pose_latency_p99_ms"] > 0 and soak["graph_stop_s"] < 10
    stages = soak["stages_by_node_ms"]  # stamped by the grabber, perception and fusion themselves
    assert all(stages[k]["p50_ms"] > 0 for k in stages), stages
    assert stages["grabber_published"]["p50_ms"] < stages["poses_published"]["p50_ms"], stages
    assert set(soak["recorder"]) == {"recorded", "dropped", "max_queued_kb", "heap_trims"}, soak["recorder"]
    assert not {n: c for n, c in soak["exit_codes"].items() if c != 0}, soak["exit_codes"]


def test_a_soak_stopped_by_sigterm_stops_its_graph_and_keeps_its_figures(demo, tmp_path: Path) -> None:
    """An operator's Ctrl-C or a job runner's SIGTERM mid-soak: the bench aborts the scan, stops the
    twelve nodes (they run in their own process groups, out of the signal's reach) and writes the JSON.
    Before, the bench died at once and left the graph running."""
    import signal
    import subprocess
    import sys
    import time

    out, run = tmp_path / "soak.json", tmp_path / "run"
    cmd = [sys.executable, "-m", "spinemotion", "bench", "soak", "--minutes", "5", "--source", str(demo.out),
           "--out", str(run), "--no-record", "--json", str(out)]
    with subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True) as bench:
        deadline = time.monotonic() + 180
        for line in bench.stderr:
            if "live tracking for" in line or time.monotonic() > deadline:
                break
        time.sleep(5.0)  # into the live-tracking hold
        bench.send_signal(signal.SIGTERM)
        bench.communicate(timeout=120)
    soak = json.loads(out.read_text())
    assert soak["scan"]["status"] == "aborted" and "stopped" in soak["scan"]["message"], soak["scan"]
    assert not {n: c for n, c in soak["exit_codes"].items() if c != 0}, soak["exit_codes"]
    assert soak["fri"]["replies"] > 1000  # what ran before the signal is measured
    left = subprocess.run(["pgrep", "-f", str(run / "rig.yaml")], capture_output=True, text=True)
    assert left.stdout.strip() == "", f"nodes still running: {left.stdout}"
