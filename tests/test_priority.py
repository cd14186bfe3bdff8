"""Node and thread priorities (spinemotion.priority): what the live path asks of the scheduler."""

from __future__ import annotations

import os
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from spinemotion.config import NodeSpec, RigConfig
from spinemotion.priority import apply_node_nice, autogroup_nice, lower_this_thread, write_autogroup_nice

pytestmark = pytest.mark.skipif(not hasattr(os, "getpriority"), reason="per-thread nice is Linux's")


def in_thread(work):
    out = {}

    def run() -> None:
        tid = threading.get_native_id()
        before = os.getpriority(os.PRIO_PROCESS, tid)
        out["note"] = work()
        out["change"] = os.getpriority(os.PRIO_PROCESS, tid) - before
        out["process"] = os.getpriority(os.PRIO_PROCESS, os.getpid())

    thread = threading.Thread(target=run)
    thread.start()
    thread.join()
    return out


def test_lower_this_thread_leaves_the_rest_of_the_process_alone():
    process_before = os.getpriority(os.PRIO_PROCESS, os.getpid())
    if process_before > 19 - 3:
        pytest.skip("already at the lowest priority")
    out = in_thread(lambda: lower_this_thread(3))
    assert out["change"] == 3 and out["note"] == f"nice {process_before + 3}"
    assert out["process"] == process_before  # the main thread (the process's id) is unchanged


def test_node_nice_from_the_config_and_a_bad_value_is_named(monkeypatch):
    monkeypatch.setattr(os, "getsid", lambda _pid: -1)  # never this test run's autogroup (below)
    config = RigConfig()
    config.nodes = [NodeSpec(name="perception", args={"nice": "fast"}), NodeSpec(name="fusion")]
    assert in_thread(lambda: apply_node_nice(config, "fusion"))["note"] == "nice: not requested"
    assert in_thread(lambda: apply_node_nice(config, "perception"))["note"] == "nice: bad value 'fast'"
    here = os.getpriority(os.PRIO_PROCESS, os.getpid())
    config.nodes[0].args = {"nice": min(here + 2, 19)}
    out = in_thread(lambda: apply_node_nice(config, "perception"))  # raising nice needs no privilege
    assert out["note"].startswith(f"nice {min(here + 2, 19)}") and out["change"] == min(here + 2, 19) - here


AUTOGROUP_NICE = """
import os, sys
from spinemotion.config import NodeSpec, RigConfig
from spinemotion.priority import apply_node_nice, autogroup_nice
config = RigConfig()
config.nodes = [NodeSpec(name="perception", args={"nice": int(sys.argv[1])})]
print(apply_node_nice(config, "perception"))
print(autogroup_nice())
"""


def autogroup_child(nice: int, own_session: bool) -> tuple[str, int | None]:
    out = subprocess.run([sys.executable, "-c", AUTOGROUP_NICE, str(nice)], capture_output=True, text=True,
                         check=True, timeout=60, start_new_session=own_session).stdout.split("\n")
    return out[0], None if out[1] == "None" else int(out[1])


def test_the_autogroup_nice_is_read_and_the_kernels_default_group_has_none(tmp_path):
    file = tmp_path / "autogroup"
    file.write_text("/autogroup-283 nice -5\n")
    assert autogroup_nice(file) == -5
    file.write_text("")  # the default group (a container, CI): the kernel shows nothing
    assert autogroup_nice(file) is None
    assert autogroup_nice(tmp_path / "absent") is None


class RateLimitedAutogroup:
    """/proc/self/autogroup as the kernel answers a process without CAP_SYS_ADMIN that writes within
    100 ms of another's write: EAGAIN, `refusals` times."""

    def __init__(self, refusals: int) -> None:
        self.refusals, self.written = refusals, []

    def write_text(self, text: str) -> None:
        if self.refusals:
            self.refusals -= 1
            raise BlockingIOError(11, "Resource temporarily unavailable")
        self.written.append(text)


def test_an_autogroup_write_the_kernel_rate_limits_waits_its_turn_and_a_lasting_refusal_is_raised():
    autogroup = RateLimitedAutogroup(refusals=2)
    write_autogroup_nice(autogroup, -5)
    assert autogroup.written == ["-5"] and autogroup.refusals == 0
    with pytest.raises(BlockingIOError):
        write_autogroup_nice(RateLimitedAutogroup(refusals=5), -5, tries=3)


@pytest.mark.skipif(not Path("/proc/self/autogroup").exists(), reason="a kernel without autogroups")
def test_a_node_leading_its_session_gives_its_autogroup_the_nice_and_one_run_from_a_shell_does_not():
    """With autogroups, nice orders only a session's own threads; the launcher starts each node in a
    session of its own, so the node's nice must reach its autogroup to count against other nodes.
    This test may run in the kernel's default group (no autogroup nice), as CI's container does."""
    here = autogroup_nice()
    wanted = min((here or 0) + 3, 19)  # raising needs no privilege; a new session's group starts at 0
    note, group = autogroup_child(wanted, own_session=True)
    assert group == wanted and note.endswith(f"autogroup nice {wanted}"), note
    note, group = autogroup_child(wanted, own_session=False)
    assert group == here and "autogroup left alone" in note, note  # the caller's session is untouched
