"""The opt-in tracemalloc report of a node: who asks for it, and that it names what grew."""

from __future__ import annotations

import tracemalloc

import pytest

from spinemotion import memtrace


def test_wanted_by_node_name_or_all() -> None:
    assert memtrace.wanted("robot", {memtrace.ENV: "fusion, robot"})
    assert memtrace.wanted("us", {memtrace.ENV: "all"})
    assert not memtrace.wanted("robot", {memtrace.ENV: "fusion"})
    assert not memtrace.wanted("robot", {})


def test_report_names_the_site_that_grew() -> None:
    was_tracing = tracemalloc.is_tracing()
    tracemalloc.start(1)
    try:
        base, anon0 = tracemalloc.take_snapshot(), memtrace.anon_bytes()
        traced0 = tracemalloc.get_traced_memory()[0]
        kept = [bytearray(4096) for _ in range(1000)]  # 4 MB, this line
        text = memtrace.report(base, anon0, traced0)
    finally:
        if not was_tracing:
            tracemalloc.stop()
    assert len(kept) == 1000
    first_site = text.splitlines()[1]
    assert "test_memtrace.py" in first_site and float(first_site.split()[0]) >= 4000, text  # kB
    traced_mb = float(text.split("traced ")[1].split(" MB")[0])
    assert traced_mb >= 3.5, text


FREED_HEAP_CHILD = """
import sys, threading, time
from spinemotion.config import RigConfig, ZenohSettings
from spinemotion.memtrace import anon_bytes
from spinemotion.node import NodeRuntime

trim_s = None if sys.argv[3] == "none" else float(sys.argv[3])
config = RigConfig(rig=sys.argv[1], zenoh=ZenohSettings(hub=sys.argv[2]))
with NodeRuntime(config, "worker", heap_trim_s=trim_s) as runtime:
    time.sleep(0.3)
    before, kept = anon_bytes(), []

    def work():  # 2000 blocks of 16 kB in this thread's arena, freed below one that stays
        blocks = [bytes(16384) for _ in range(2000)]
        kept.append(bytes(16384))
        blocks.clear()

    worker = threading.Thread(target=work)
    worker.start(); worker.join()
    freed = anon_bytes()
    time.sleep(2.5)  # the health thread's trim: at its first tick >= trim_s after it started
    print((freed - before) / 2**20, (anon_bytes() - before) / 2**20, runtime.heap_trim_max_us)
"""


def freed_heap_kept_mb(trim: str) -> list[float]:
    import subprocess
    import sys
    import uuid

    from spinemotion.bus import free_port

    out = subprocess.run([sys.executable, "-c", FREED_HEAP_CHILD, f"t{uuid.uuid4().hex[:8]}",
                          f"tcp/127.0.0.1:{free_port()}", trim], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr[-3000:]
    return [float(v) for v in out.stdout.split()]


def test_a_nodes_runtime_hands_freed_heap_back_and_one_that_opted_out_keeps_it():
    """glibc keeps a worker thread's freed blocks in its arena (perception held 24 MB of them 30 s into
    live tracking); the node runtime's periodic trim returns them, except where a real-time node opted
    out (`heap_trim_s=None`)."""
    import platform

    if platform.libc_ver()[0] != "glibc":
        pytest.skip("malloc_trim is glibc's")
    held_mb, after_mb, trim_us = freed_heap_kept_mb("0.5")
    assert held_mb > 12, held_mb  # freed, still resident (measured 15.9 MB): what the trim is for
    assert after_mb < 0.1 * held_mb, (held_mb, after_mb)  # measured 0.04 MB
    assert 0 < trim_us < 100_000, trim_us  # measured 2.4 ms
    held_mb, after_mb, trim_us = freed_heap_kept_mb("none")
    assert after_mb > 0.9 * held_mb > 10 and trim_us == 0, (held_mb, after_mb, trim_us)
