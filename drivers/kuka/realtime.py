"""Real-time habits for a 1 kHz Python loop: scheduling, CPU affinity, timer slack, GC control.

None of this is required for correctness; each request is tried, and what was and was not granted
is returned as text so that the loop's owner can log it and a benchmark can report it.
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import gc
import os
import sys
from collections.abc import Iterator, Sequence
from typing import TextIO

PR_SET_TIMERSLACK = 29


def set_timer_slack(ns: int = 1000) -> bool:
    """Shrinks the kernel's timer slack for this thread (default 50 us) so sleeps wake on time."""
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c"), use_errno=True)
        return libc.prctl(PR_SET_TIMERSLACK, ctypes.c_ulong(ns), 0, 0, 0) == 0
    except (OSError, AttributeError):
        return False


def apply_realtime(priority: int = 0, cpus: Sequence[int] = ()) -> list[str]:
    """Asks for SCHED_FIFO at `priority` (0 = leave the scheduler alone) and pins to `cpus`.

    Applies to the calling thread. Returns one line per request saying what happened.
    """
    notes: list[str] = []
    if priority > 0:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
            notes.append(f"SCHED_FIFO priority {priority}: granted")
        except (PermissionError, OSError, AttributeError) as err:
            notes.append(f"SCHED_FIFO priority {priority}: not permitted ({err}); running SCHED_OTHER")
    else:
        notes.append("SCHED_FIFO: not requested")
    if cpus:
        try:
            os.sched_setaffinity(0, set(cpus))
            notes.append(f"CPU affinity {sorted(cpus)}: granted")
        except (OSError, ValueError, AttributeError) as err:
            notes.append(f"CPU affinity {sorted(cpus)}: not permitted ({err})")
    notes.append("timer slack 1 us: " + ("set" if set_timer_slack(1000) else "not available"))
    return notes


@contextlib.contextmanager
def realtime_thread(priority: int) -> Iterator[list[str]]:
    """SCHED_FIFO at `priority` for the calling thread while inside, SCHED_OTHER again after.

    For threads that share the interpreter lock with a SCHED_FIFO loop: preempted while holding the
    lock, a SCHED_OTHER thread would stall the loop behind every other process (priority inversion).
    """
    notes = apply_realtime(priority) if priority > 0 else []
    try:
        yield notes
    finally:
        if priority > 0:
            with contextlib.suppress(PermissionError, OSError, AttributeError):
                os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))


def prefer_loop_thread(switch_interval_s: float = 0.0002) -> None:
    """Shortens the GIL switch interval (default 5 ms) so a woken loop thread gets the GIL quickly."""
    sys.setswitchinterval(switch_interval_s)


@contextlib.contextmanager
def gc_paused() -> Iterator[None]:
    """Collects, freezes what survives, and disables automatic GC; the loop collects gen 0 itself."""
    was_enabled = gc.isenabled()
    gc.collect()
    gc.freeze()
    gc.disable()
    try:
        yield
    finally:
        gc.unfreeze()
        if was_enabled:
            gc.enable()


def fifo_permitted(priority: int = 1) -> bool:
    """Whether this process may run a thread under SCHED_FIFO (tried in a short-lived thread)."""
    import threading

    result: list[bool] = []

    def probe() -> None:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
            result.append(True)
        except (PermissionError, OSError, AttributeError):
            result.append(False)

    thread = threading.Thread(target=probe, name="fifo-probe")
    thread.start()
    thread.join()
    return bool(result and result[0])


class StallWatch:
    """Dumps every thread's Python stack to `file` when the loop that `arm`s it stalls `after_s`.

    The watchdog is faulthandler's C thread, so it needs no interpreter lock: a loop stuck behind
    a thread that holds the lock, or inside a call that blocks, shows where (an FRI link loss on the
    mock rig that no log explained). Re-arming starts a thread (~60 us of CPU), so `arm` re-arms
    at most every `after_s / 4`; a stall is caught from `after_s` to `1.25 x after_s` on.
    """

    def __init__(self, after_s: float, file: TextIO | None = None) -> None:
        import faulthandler

        self._faulthandler = faulthandler
        self.after_s = float(after_s)
        self.file = file or sys.stderr
        self._rearm_ns = int(self.after_s / 4 * 1e9)
        self._armed_ns = -self._rearm_ns

    def arm(self, now_ns: int) -> None:
        if now_ns - self._armed_ns >= self._rearm_ns:
            self._faulthandler.dump_traceback_later(self.after_s, repeat=False, file=self.file)
            self._armed_ns = now_ns

    def disarm(self) -> None:
        self._faulthandler.cancel_dump_traceback_later()
