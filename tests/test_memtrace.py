"""The opt-in tracemalloc report of a node: who asks for it, and that it names what grew."""

from __future__ import annotations

import tracemalloc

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
