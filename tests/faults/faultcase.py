"""Runs one matrix case on its rig and records it for the session summary (conftest)."""

from __future__ import annotations

from conftest import RESULTS

from spinemotion.control.faults import FaultCase, run_case


def run_and_check(case: FaultCase, rig: object) -> None:
    result = run_case(case, rig, long=False)
    RESULTS.append(result)
    assert result["pass"], f"{case.name}: {result['failures']}\nobserved: {result['observed']}"
