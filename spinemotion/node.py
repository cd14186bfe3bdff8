"""What every node process shares: its bus, its health stream and a clean stop on SIGINT/SIGTERM."""

from __future__ import annotations

import faulthandler
import logging
import os
import resource
import signal
import threading
import time
from collections.abc import Callable

from spinemotion import memtrace
from spinemotion.bus import Bus
from spinemotion.config import RigConfig
from spinemotion.msgs import NodeHealth
from spinemotion.nodes import node_entry

STACKS_SIGNAL = signal.SIGUSR1  # a node writes every thread's stack to its stderr on it

log = logging.getLogger(__name__)

HEALTH_PERIOD_S = 1.0
# Freed heap is handed back to the OS this often (`memtrace.release_freed_heap`, which gives the figures)
HEAP_TRIM_PERIOD_S = 30.0


def rss_bytes() -> int:
    """Resident memory of this process (Linux /proc; falls back to the peak from getrusage)."""
    try:
        with open("/proc/self/statm") as statm:
            return int(statm.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")
    except OSError:
        return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024


class NodeRuntime:
    """A node's bus plus a health publisher thread; `status`/`message` and `counters` feed it.

    The same thread trims the heap every `heap_trim_s` (None: never). The real-time nodes opt out: a
    trim holds each malloc arena's lock in turn (~0.2 ms), and their loop must never wait on one.
    """

    def __init__(self, config: RigConfig, name: str, counters: Callable[[], dict[str, int]] | None = None,
                 heap_trim_s: float | None = HEAP_TRIM_PERIOD_S):
        self.config = config
        self.name = name
        self.status = "starting"
        self.message = ""
        self._extra_counters = counters
        self._started = time.monotonic()
        self._stop = threading.Event()
        self.heap_trim_s = heap_trim_s
        self.heap_trim_max_us = 0  # the longest trim so far, in health
        self.bus = Bus.from_config(config, name)
        self._health = self.bus.publisher("health", NodeHealth)
        self._thread = threading.Thread(target=self._publish_health, name=f"{name}-health", daemon=True)
        self._thread.start()

    def _publish_health(self) -> None:
        last_trim = time.monotonic()
        while not self._stop.wait(HEALTH_PERIOD_S):
            if self.heap_trim_s is not None and time.monotonic() - last_trim >= self.heap_trim_s:
                t0 = time.perf_counter_ns()
                if memtrace.release_freed_heap():
                    self.heap_trim_max_us = max(self.heap_trim_max_us, (time.perf_counter_ns() - t0) // 1000)
                last_trim = time.monotonic()
            self.publish_health()

    def publish_health(self) -> None:
        counters = {**self.bus.counters.as_dict(), "heap_trim_max_us": self.heap_trim_max_us}
        if self._extra_counters is not None:
            counters.update(self._extra_counters())
        self._health.put(NodeHealth(
            stamp_ns=time.time_ns(), node=self.name, pid=os.getpid(), status=self.status,
            message=self.message, uptime_s=time.monotonic() - self._started, rss_bytes=rss_bytes(),
            counters={k: int(v) for k, v in counters.items()},
        ))

    def close(self) -> None:
        self.status = "stopping"
        self._stop.set()
        self._thread.join(timeout=2.0)
        self.bus.close()

    def __enter__(self) -> NodeRuntime:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


STOP_SIGNALS = (signal.SIGINT, signal.SIGTERM)


def stop_on_signals(on_stop: Callable[[int], None] | None = None) -> threading.Event:
    """An Event set by SIGINT or SIGTERM (call from the main thread); `on_stop(signum)` runs first.

    The work is done by a watcher thread that `signal.set_wakeup_fd` wakes, never in a Python signal
    handler. CPython runs those in the main thread between bytecodes, which went wrong twice:
    - a main thread blocked in a plain `Event.wait()` never ran it when the kernel handed the SIGTERM
      to another thread (Zenoh's runtime has a dozen): nodes sat out the launcher's grace and were
      SIGKILLed (exit -9 in the soak test);
    - it can run while the main thread holds that very Event's lock, inside `wait()`, where `set()`
      deadlocks (a tracker node again SIGKILLed, its stacks in `Event.set` under `Event.wait`).
    The wakeup byte is written by the C-level handler in whichever thread took the signal.
    """
    stop = threading.Event()
    read_fd, write_fd = os.pipe()
    os.set_blocking(write_fd, False)

    def watch() -> None:
        while not stop.is_set():
            for signum in os.read(read_fd, 64):
                if signum in STOP_SIGNALS and not stop.is_set():
                    if on_stop is not None:
                        on_stop(signum)
                    stop.set()

    for signum in STOP_SIGNALS:
        signal.signal(signum, lambda *_: None)  # the default would end the process; the watcher acts
    signal.set_wakeup_fd(write_fd, warn_on_full_buffer=False)
    threading.Thread(target=watch, name="stop-signals", daemon=True).start()
    return stop


def run_node(name: str, config: RigConfig) -> None:
    """Runs one node in this process until SIGINT or SIGTERM."""
    entry = node_entry(name)

    def on_signal(signum: int) -> None:
        log.info("%s: %s, stopping", name, signal.Signals(signum).name)
        # a node that is not out in 3 s (the launcher kills at 5 s) says where it is stuck
        faulthandler.dump_traceback_later(3.0, exit=False)

    stop = stop_on_signals(on_signal)
    # answered in C, so it works even where no Python handler gets to run: the launcher sends it
    # before its SIGKILL
    faulthandler.register(STACKS_SIGNAL, all_threads=True)
    log.info("%s: starting (rig %s, pid %d)", name, config.rig, os.getpid())
    memtrace.start(name, stop)  # only where SPINEMOTION_TRACEMALLOC names this node
    entry(config, name, stop)
    faulthandler.cancel_dump_traceback_later()
    log.info("%s: stopped", name)


def wait_for(predicate: Callable[[], object], timeout_s: float, period_s: float = 0.02) -> bool:
    """Polls `predicate` until it is true or `timeout_s` has passed; its last value, as a bool."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(period_s)
    return bool(predicate())


class NodeThread:
    """A node's entry point in a thread of this process (tests, fault rigs), stopped and joined on exit.

    A node that is still running 10 s after its stop is an error (unless one is already on its way)."""

    JOIN_S = 10.0

    def __init__(self, entry: Callable[[RigConfig, str, threading.Event], None], config: RigConfig,
                 name: str) -> None:
        self.name = name
        self.stop = threading.Event()
        self.thread = threading.Thread(target=entry, args=(config, name, self.stop), name=name, daemon=True)

    def __enter__(self) -> NodeThread:
        self.thread.start()
        return self

    def __exit__(self, exc_type: object, *exc: object) -> None:
        self.stop.set()
        self.thread.join(timeout=self.JOIN_S)
        if self.thread.is_alive() and exc_type is None:
            raise RuntimeError(f"node {self.name} did not stop within {self.JOIN_S:.0f} s")
