"""A node's memory: giving freed heap back to the OS, and opt-in diagnostics
(`SPINEMOTION_TRACEMALLOC=robot,fusion`, or `all`).

A named node starts tracemalloc and logs, every `SPINEMOTION_TRACEMALLOC_PERIOD_S` (default 30 s),
its RssAnon, the Python-traced total and the top allocation sites grown since the first report. The
two totals tell a Python-heap leak (traced grows with RssAnon) from a native one (RssAnon grows,
traced does not: C extensions' own malloc, e.g. protobuf upb arenas or Zenoh; pages of a numpy
array made earlier and first written now). The base snapshot the reports compare with stays in
memory (untraced, tens of MB), once, before the first RssAnon reading. Off by default:
tracing every allocation slows a node several-fold, so its timings mean nothing while it is on.
"""

from __future__ import annotations

import ctypes
import logging
import os
import threading
import tracemalloc
from collections.abc import Callable

log = logging.getLogger(__name__)

ENV = "SPINEMOTION_TRACEMALLOC"
ENV_PERIOD = "SPINEMOTION_TRACEMALLOC_PERIOD_S"
TOP = 8


def _glibc_malloc_trim() -> Callable[[int], int] | None:
    try:
        return ctypes.CDLL(None).malloc_trim
    except (OSError, AttributeError):  # not glibc (musl, macOS): nothing to call
        return None


_MALLOC_TRIM = _glibc_malloc_trim()


def release_freed_heap() -> bool:
    """Returns the heap's free pages to the OS (glibc `malloc_trim(0)`); False where there is no such call.

    glibc keeps freed memory in its arenas (one per thread that allocates: Zenoh's callback threads,
    a node's workers) and gives back only a free top of the main heap. Measured:
    - a recorder's drained 14 MB backlog still counted 13.3 MB of RssAnon, 0.1 MB after the trim
      (its 30-minute soak grew 28.5 MB with the queue at its 16 MB bound; 3.3 MB with the trim);
    - perception held 97 MB of RssAnon 30 s into live tracking and grew 7.0 MB in the next 5.7 min;
      trimmed every 30 s (`NodeRuntime`), 73 MB and 1.2 MB in 5.5 min (8-minute `bench pipeline`). A trim
      took 0.2 ms. Over a 30-minute soak it still grew 13.9 MB (16.2 MB untrimmed), ~0.5 MB/min for
      17 minutes and then flat: not freed heap, but its 20 000-sample flange history filling
      (`geometry.PoseBuffer`, 305 bytes a sample then, 136 since).
    """
    if _MALLOC_TRIM is None:
        return False
    _MALLOC_TRIM(0)
    return True


def wanted(name: str, env: dict[str, str] | os._Environ[str] = os.environ) -> bool:
    """Whether the environment asks for tracing of node `name`."""
    names = {n.strip() for n in env.get(ENV, "").split(",") if n.strip()}
    return "all" in names or name in names


def anon_bytes() -> int:
    """RssAnon of this process (0 where /proc has no such line)."""
    try:
        with open("/proc/self/status") as status:
            for line in status:
                if line.startswith("RssAnon:"):
                    return int(line.split()[1]) * 1024
    except OSError:
        pass
    return 0


def report(base: tracemalloc.Snapshot, anon0: int, traced0: int) -> str:
    """One report: totals since the base, then the sites grown most (file:line, size, count).

    The totals are read before the new snapshot is taken: a snapshot is built untraced and is as big
    as every live allocation's trace (tens of MB in a node), which RssAnon would otherwise count.
    """
    anon, traced = anon_bytes(), tracemalloc.get_traced_memory()[0]
    own = tracemalloc.get_tracemalloc_memory()  # tracemalloc's tables: native, in RssAnon, not traced
    lines = [f"RssAnon {(anon - anon0) / 2**20:+.2f} MB, traced {(traced - traced0) / 2**20:+.2f} MB "
             f"since the first report (tracemalloc itself {own / 2**20:.1f} MB)"]
    snap = tracemalloc.take_snapshot().filter_traces([tracemalloc.Filter(False, tracemalloc.__file__)])
    for stat in snap.compare_to(base, "lineno")[:TOP]:
        frame = stat.traceback[0]
        where = f"{frame.filename}:{frame.lineno}"
        lines.append(f"  {stat.size_diff / 1024:+9.1f} kB {stat.count_diff:+7d}  {where}")
    return "\n".join(lines)


def start(name: str, stop: threading.Event) -> threading.Thread | None:
    """Starts tracing and the reporting thread when the environment names this node."""
    if not wanted(name):
        return None
    period_s = float(os.environ.get(ENV_PERIOD, "30"))
    tracemalloc.start(1)

    def loop() -> None:
        if stop.wait(period_s):
            return
        base, anon0, traced0 = tracemalloc.take_snapshot(), anon_bytes(), tracemalloc.get_traced_memory()[0]
        while not stop.wait(period_s):
            log.info("%s memory:\n%s", name, report(base, anon0, traced0))

    thread = threading.Thread(target=loop, name="memtrace", daemon=True)
    thread.start()
    log.warning("%s: tracemalloc on (%s), a report every %.0f s; timings are not representative",
                name, ENV, period_s)
    return thread
