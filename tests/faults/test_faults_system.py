"""A node process killed with SIGKILL and restarted by the launcher; the Zenoh link between two hosts cut
through a loopback TCP proxy and restored."""

from __future__ import annotations

import pytest
from faultcase import run_and_check

from spinemotion.control.faults import FaultCase
from spinemotion.control.faults_system import SYSTEM_RIGS, system_cases


@pytest.mark.parametrize("case", system_cases(), ids=lambda c: c.name)
def test_system_fault(case: FaultCase) -> None:
    with SYSTEM_RIGS[case.rig]() as rig:
        run_and_check(case, rig)
