"""Tracker MISSING / CRC / stall, frame-grabber stall / dropped frames / disconnect, CAN missing frames /
error status / bus-off: each driver node against its emulator, which injects the fault."""

from __future__ import annotations

from collections.abc import Iterator

import pytest
from faultcase import run_and_check

from spinemotion.control.faults import FaultCase
from spinemotion.control.faults_devices import DEVICE_RIGS, ft_cases, tracker_cases, us_cases

CASES = [*tracker_cases(), *us_cases(), *ft_cases()]


@pytest.fixture(scope="module")
def rigs() -> Iterator[dict]:
    built: dict = {}
    try:
        yield built
    finally:
        for rig in built.values():
            rig.__exit__(None, None, None)


@pytest.mark.parametrize("case", CASES, ids=lambda c: c.name)
def test_device_fault(case: FaultCase, rigs: dict) -> None:
    if case.rig not in rigs:
        rigs[case.rig] = DEVICE_RIGS[case.rig]().__enter__()
    run_and_check(case, rigs[case.rig])
