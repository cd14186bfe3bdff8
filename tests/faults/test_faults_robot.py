"""FRI loss 1/5/20 %, delay, reorder, corruption, duplicates, silence and a controller safety stop while the
robot node sweeps the probe over the gelatin of the KUKA emulator (its own process): step limit, force,
trips, recovery; and the scan protocol's own sweep step under FRI loss, then run again after a reset."""

from __future__ import annotations

from collections.abc import Iterator

import pytest
from faultcase import run_and_check

from spinemotion.control.fault_rigs import RobotRig
from spinemotion.control.faults import FaultCase
from spinemotion.control.faults_robot import robot_cases, scan_cases


@pytest.fixture(scope="module")
def rig() -> Iterator[RobotRig]:
    with RobotRig() as r:
        yield r


@pytest.mark.parametrize("case", [*robot_cases(), *scan_cases()], ids=lambda c: c.name)
def test_robot_fault(case: FaultCase, rig: RobotRig) -> None:
    run_and_check(case, rig)
