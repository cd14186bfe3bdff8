"""A node's CPU priority from its config (`nodes: - name: perception, args: {nice: -5}`).

The live-tracking path (grabber -> perception -> fusion) has a deadline per frame; on a PC shared with
other work (the mock rig's emulators, other jobs) the fair scheduler gives it a fair share, not what
it needs when it needs it. A lower nice value asks the kernel to run it first. Lowering nice needs
CAP_SYS_NICE: without it the node runs at its normal priority and says so (never fails).

With the kernel's autogroup scheduling on (`/proc/sys/kernel/sched_autogroup_enabled`, the default of
most desktop distributions), nice only orders threads of one session: the launcher starts each node
in a session of its own, so every node is an equal-weight group and a node's nice alone changes
nothing between nodes (measured: two CPU-bound processes, nice -10 and 0 in their own sessions on one
core, 2.07 s and 2.06 s of CPU in 4 s). A node that leads its session therefore also gives its
autogroup the same nice (`/proc/self/autogroup`, sched(7)): then -10 against 0 gets 3.68 s to 0.46 s.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from pathlib import Path

from spinemotion.config import RigConfig

log = logging.getLogger(__name__)

AUTOGROUP = Path("/proc/self/autogroup")


def apply_node_nice(config: RigConfig, name: str) -> str:
    """Sets this process's nice value to the node's `nice` arg (if any); returns what happened."""
    args = config.node(name).args if any(spec.name == name for spec in config.nodes) else {}
    if "nice" not in args:
        return "nice: not requested"
    try:
        wanted = int(args["nice"])
    except (TypeError, ValueError):
        log.warning("%s: args.nice must be an integer, got %r; priority left alone", name, args["nice"])
        return f"nice: bad value {args['nice']!r}"
    try:
        got = os.nice(wanted - os.nice(0))
    except (PermissionError, OSError) as err:
        log.warning("%s: nice %d not permitted (%s); running at nice %d", name, wanted, err, os.nice(0))
        return f"nice {wanted}: not permitted"
    note = f"nice {got}" + set_session_nice(wanted)
    log.info("%s: running at %s", name, note)
    return note


def set_session_nice(wanted: int, autogroup: Path = AUTOGROUP) -> str:
    """Gives this process's autogroup nice `wanted` when the process leads its own session (a node the
    launcher started); a node run from a shell leaves the shell's session alone. Returns a note for
    the log: '' where there is no autogroup, else what was done."""
    if not autogroup.exists():
        return ""  # not Linux, or a kernel without autogroups: nice alone is what counts
    if os.getsid(0) != os.getpid():
        return ", session not its own (autogroup left alone)"
    try:
        write_autogroup_nice(autogroup, wanted)
    except OSError as err:  # EACCES: lowering it needs CAP_SYS_NICE, as nice does
        log.warning("autogroup nice %d not permitted (%s): other nodes share the CPU equally", wanted, err)
        return f", autogroup nice {wanted} not permitted"
    return f", autogroup nice {autogroup_nice(autogroup)}"


def write_autogroup_nice(autogroup: Path, wanted: int, tries: int = 10) -> None:
    """Writes the autogroup's nice. Without CAP_SYS_ADMIN the kernel takes one such write per 100 ms
    from the whole system and answers EAGAIN to the rest: the launcher starts the live path's nodes
    together, so a refused write waits its turn."""
    for attempt in range(tries):
        try:
            autogroup.write_text(str(wanted))
            return
        except BlockingIOError:
            if attempt == tries - 1:
                raise
            time.sleep(0.11)


def autogroup_nice(autogroup: Path = AUTOGROUP) -> int | None:
    """This process's autogroup nice ('/autogroup-283 nice -5'), or None where it has none: the file
    reads empty in the kernel's default group, which every process shares that no session leader
    since boot started (a container's processes, CI's), and where nice alone orders them."""
    fields = autogroup.read_text().split() if autogroup.exists() else []
    return int(fields[-1]) if len(fields) == 3 and fields[1] == "nice" else None


def lower_this_thread(by: int) -> str:
    """Raises the calling thread's nice value by `by` (Linux nice is per thread): background work of
    a live-path node (the perception node's U-Net) then yields to the node's deadline thread, which
    the fair scheduler would otherwise share the cores with equally. Raising nice needs no privilege."""
    tid = threading.get_native_id()
    try:
        now = os.getpriority(os.PRIO_PROCESS, tid)
        os.setpriority(os.PRIO_PROCESS, tid, min(now + by, 19))
    except (AttributeError, OSError) as err:  # not Linux, or a sandbox that forbids it
        log.warning("thread %s: nice +%d not applied (%s)", threading.current_thread().name, by, err)
        return f"nice +{by}: not applied"
    return f"nice {os.getpriority(os.PRIO_PROCESS, tid)}"
