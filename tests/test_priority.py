"""Node and thread priorities (spinemotion.priority): what the live path asks of the scheduler."""

from __future__ import annotations

import os
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from spinemotion.config import NodeSpec, RigConfig
from spinemotion.priority import apply_node_nice, lower_this_thread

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
from spinemotion.priority import apply_node_nice
config = RigConfig()
config.nodes = [NodeSpec(name="perception", args={"nice": int(sys.argv[1])})]
print(apply_node_nice(config, "perception"))
print(open("/proc/self/autogroup").read().split()[-1])
"""


def autogroup_child(nice: int, own_session: bool) -> tuple[str, int]:
    out = subprocess.run([sys.executable, "-c", AUTOGROUP_NICE, str(nice)], capture_output=True, text=True,
                         check=True, timeout=60, start_new_session=own_session).stdout.split("\n")
    return out[0], int(out[1])


@pytest.mark.skipif(not Path("/proc/self/autogroup").exists(), reason="a kernel without autogroups")
def test_a_node_leading_its_session_gives_its_autogroup_the_nice_and_one_run_from_a_shell_does_not():
    """With autogroups, nice orders only a session's own threads; the launcher starts each node in a
    session of its own, so the node's nice must reach its autogroup to count against other nodes."""
    here = int(Path("/proc/self/autogroup").read_text().split()[-1])
    wanted = min(here + 3, 19)  # raising needs no privilege
    note, group = autogroup_child(wanted, own_session=True)
    assert group == wanted and note.endswith(f"autogroup nice {wanted}"), note
    note, group = autogroup_child(wanted, own_session=False)
    assert group == here and "autogroup left alone" in note, note  # the caller's session is untouched
