"""`spinemotion bench perception` prints and writes the figures the issue asks for."""

from __future__ import annotations

import json
import subprocess
import sys


def test_bench_perception_json(tmp_path):
    out = tmp_path / "bench.json"
    proc = subprocess.run(
        [sys.executable, "-m", "spinemotion", "bench", "perception", "--repeats", "2", "--json", str(out)],
        capture_output=True,
        text=True,
        timeout=240,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    result = json.loads(out.read_text())
    for key in ("seg_unet_ms", "seg_classical_ms", "flow_raft_ms", "flow_dis_ms", "compound_frames_per_s"):
        assert result[key] > 0, key
    assert result["frame"] == [256, 256] and "machine" in result
    assert json.loads(proc.stdout)["seg_unet_ms"] == result["seg_unet_ms"]
