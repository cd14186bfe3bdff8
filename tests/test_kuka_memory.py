"""The FRI decoders hold no memory from one datagram to the next (issue 10's soak: the robot node grew
11 MB/min, mock_kuka 1.8 MB/min, by about 0.9 kB and 0.18 kB per parse into a reused upb message).

The arena memory is native (malloc), invisible to tracemalloc, so the RSS is what is checked: in a
fresh child process, as in this one pytest's freed memory could absorb the growth and hide it.
"""

from __future__ import annotations

import json
import subprocess
import sys

CHILD = r"""
import json, os, time
import numpy as np
from spinemotion.drivers.kuka.protocol import (CommandDecoder, CommandEncoder, MonitoringDecoder,
    MonitoringEncoder, MonitoringFields, MonitoringSample)

def rss():
    with open("/proc/self/statm") as statm:
        return int(statm.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")

def growth(decode, n):
    for _ in range(1000):  # warm-up: first-use allocations are not growth
        decode()
    before = rss()
    for _ in range(n):
        decode()
    return rss() - before

q = np.linspace(-1.0, 1.0, 7)
fields = MonitoringFields(7, 7, 4, 3, 5, 1, 0, 1, 0, 1, 1, 1, 1.0, q, q, q, q, q, q, time.time_ns())
monitoring = MonitoringEncoder().encode(fields)
command = CommandEncoder().encode(3, 7, q, torque=q, wrench=np.zeros(6))
mon_decoder, sample, cmd_decoder = MonitoringDecoder(), MonitoringSample.for_joints(7), CommandDecoder()
print(json.dumps({
    "monitoring": growth(lambda: mon_decoder.decode(monitoring, sample), 30000),
    "command": growth(lambda: cmd_decoder.decode(command), 30000),
    "check": float(sample.q_measured[6]),
}))
"""


def test_fri_decoders_do_not_grow_per_datagram() -> None:
    out = subprocess.run([sys.executable, "-c", CHILD], capture_output=True, text=True, timeout=120,
                         check=True)
    grown = json.loads(out.stdout.strip().splitlines()[-1])
    assert grown["check"] == 1.0  # the loop really decoded
    # 30 000 datagrams: ~27 MB (monitoring) and ~6 MB (command) with a reused message; 2 MB leaves
    # room for the allocator's page granularity, never for a per-datagram cost of 70 bytes or more
    assert grown["monitoring"] < 2 * 2**20, grown
    assert grown["command"] < 2 * 2**20, grown


SWEEP_LOG_CHILD = r"""
import json, os
import numpy as np
from spinemotion.control.sweep import Phase, SweepLog
from spinemotion.drivers.kuka.client import FriClientStats

def anon():
    with open("/proc/self/status") as status:
        return next(int(line.split()[1]) * 1024 for line in status if line.startswith("RssAnon:"))

log, stats = SweepLog(1 << 16), FriClientStats()
before, p, q = anon(), np.zeros(3), np.zeros(7)
for i in range(1 << 16):
    log.append(Phase.HOLD, 5.0, 5.0, 0.001, p, 0.0, q)
    stats.processing_ns[i] = 1000
print(json.dumps({"growth": anon() - before, "rows": log.n}))
"""


def test_loop_buffers_are_resident_before_the_loop_fills_them() -> None:
    """The sweep log (8 MB) and the reply-time ring are faulted in when made, not cycle by cycle in the
    loop (which a soak read as 1.5 MB/min of growth at the mock rig's 200 Hz)."""
    out = subprocess.run([sys.executable, "-c", SWEEP_LOG_CHILD], capture_output=True, text=True, timeout=120,
                         check=True)
    result = json.loads(out.stdout.strip().splitlines()[-1])
    assert result["rows"] == 1 << 16
    assert result["growth"] < 2**20, result  # 8.5 MB when the pages are first touched by the loop
