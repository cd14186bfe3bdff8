"""The fault matrix: every fault the emulators can inject, its documented outcome, and the check on real
measurements (issue 10; the table and its reasons are in docs/faults.md).

A `FaultCase` names the rig it needs (`robot`, `tracker`, `us`, `ft`, `launcher`, `link`), injects its
fault into the emulator over that emulator's own hooks while the product drives the device over its real
protocol, and returns what it observed; its `check` turns the observations into failures. `run_cases`
runs a list of cases on shared rigs (built once per kind) and returns one result per case:
`{"case", "fault", "expected", "observed", "pass", "failures", "seconds"}`. `tests/faults/` runs the
short versions, `spinemotion bench faults` the long ones (`long=True`: longer faults, more cycles).

Outcomes: `continue` (no effect the operator must act on), `degrade` (the device's data is missing or
flagged, the node's health says why, it recovers by itself), `pause` (the robot holds still and reports
why; the protocol can resume or abort), `safe_stop` (commanding ends, the controller halts the arm, the
reason is reported; only an operator's `reset` brings commanding back, then a retract lifts the probe).
The rigs are in `control/fault_rigs.py`; nothing here reads a simulator's truth to decide anything, the
emulators' own counters and logs are only the measurements the checks judge.
"""

from __future__ import annotations

import itertools
import time
from collections.abc import Callable, Iterable
from contextlib import ExitStack
from dataclasses import dataclass
from typing import Any

import numpy as np

OUTCOMES = ("continue", "degrade", "pause", "safe_stop", "continue_or_safe_stop")
# Force above the supervisor's limit that a trip may still let through: its 40 Hz low-pass and the first
# cycles of the retract at the stiffest gelatin (docs/control: a 50 ms reaction). See docs/faults.md.
FORCE_OVERSHOOT_N = 3.0
STEP_TOLERANCE_RAD = 1e-9  # the encoded doubles round-trip exactly; this is only float slack


@dataclass(frozen=True)
class FaultCase:
    """One row of the matrix: `inject(rig, long)` applies the fault and returns the observations,
    `check(observed)` the failures (empty: the documented outcome happened)."""

    name: str
    rig: str
    fault: str
    expected: str
    why: str
    inject: Callable[[Any, bool], dict]
    check: Callable[[dict], list[str]]


def run_case(case: FaultCase, rig: Any, long: bool = False) -> dict:
    """Runs one case; an exception in the harness is a failed case with its error, never a crash."""
    started = time.monotonic()
    try:
        observed = case.inject(rig, long)
        failures = case.check(observed)
    except Exception as err:  # the harness reports, the next case still runs
        observed, failures = {"harness_error": f"{type(err).__name__}: {err}"}, [f"harness error: {err}"]
    return {"case": case.name, "fault": case.fault, "expected": case.expected, "why": case.why,
            "observed": observed, "pass": not failures, "failures": failures,
            "seconds": round(time.monotonic() - started, 2)}


def run_repeated(case: FaultCase, rig: Any, long: bool, repeats: int) -> dict:
    """`repeats` runs of one case as one result: it passes only when every run does."""
    runs = [run_case(case, rig, long) for _ in range(repeats)]
    if repeats == 1:
        return runs[0]
    failures = [f"run {i + 1}: {f}" for i, r in enumerate(runs) for f in r["failures"]]
    return {**runs[0], "observed": [r["observed"] for r in runs], "runs": repeats,
            "passes": sum(r["pass"] for r in runs), "pass": not failures, "failures": failures,
            "seconds": round(sum(r["seconds"] for r in runs), 2)}


def run_cases(cases: Iterable[FaultCase], rigs: dict[str, Callable[[], Any]], long: bool = False,
              on_result: Callable[[dict], None] | None = None, repeats: int = 1) -> list[dict]:
    """Runs the cases in order, each rig kind built once (from `rigs[kind]()`, a context manager);
    a rig that cannot be built fails its cases with the reason."""
    results, built = [], {}
    with ExitStack() as stack:
        for case in cases:
            if case.rig not in built:
                try:
                    built[case.rig] = stack.enter_context(rigs[case.rig]())
                except Exception as err:
                    built[case.rig] = err
            rig = built[case.rig]
            if isinstance(rig, Exception):
                result = {"case": case.name, "fault": case.fault, "expected": case.expected, "why": case.why,
                          "observed": {"rig_error": f"{type(rig).__name__}: {rig}"}, "pass": False,
                          "failures": [f"rig {case.rig} could not start: {rig}"], "seconds": 0.0}
            else:
                result = run_repeated(case, rig, long, repeats)
            results.append(result)
            if on_result is not None:
                on_result(result)
    return results


def summary(results: list[dict]) -> dict:
    """The bench's JSON: counts, then every case's expected vs observed."""
    return {"cases": len(results), "passed": sum(r["pass"] for r in results),
            "failed": [r["case"] for r in results if not r["pass"]], "results": results}


# -- checks shared by the cases ------------------------------------------------------------------------

def max_command_step(log: list[tuple[int, int, np.ndarray, int]]) -> float:
    """The largest joint step per client cycle in what the robot received: |dq| / (client sequence gap),
    so a lost command never hides a jump; a new client (its counter restarts) starts a new run."""
    worst = 0.0
    for (seq0, _, q0, _), (seq1, _, q1, _) in itertools.pairwise(log):
        gap = seq1 - seq0
        if gap <= 0:
            continue
        worst = max(worst, float(np.max(np.abs(np.asarray(q1) - np.asarray(q0)))) / gap)
    return worst


def expect(failures: list[str], ok: bool, message: str) -> None:
    if not ok:
        failures.append(message)


# -- the whole matrix -----------------------------------------------------------------------------------

def all_cases() -> list[FaultCase]:
    """Every row, grouped by rig (each rig is built once)."""
    from spinemotion.control.faults_devices import ft_cases, tracker_cases, us_cases
    from spinemotion.control.faults_force import force_cases
    from spinemotion.control.faults_robot import robot_cases, scan_cases
    from spinemotion.control.faults_system import system_cases

    return [*robot_cases(), *scan_cases(), *force_cases(), *tracker_cases(), *us_cases(), *ft_cases(),
            *system_cases()]


def all_rigs() -> dict[str, Callable[[], Any]]:
    from spinemotion.control.fault_rigs import RobotRig
    from spinemotion.control.faults_devices import DEVICE_RIGS
    from spinemotion.control.faults_force import ForceRig
    from spinemotion.control.faults_system import SYSTEM_RIGS

    return {"robot": RobotRig, "robot_ft": ForceRig, **DEVICE_RIGS, **SYSTEM_RIGS}


def bench_faults(long: bool = True, only: list[str] | None = None, repeats: int = 3,
                 on_result: Callable[[dict], None] | None = None) -> dict:
    """`spinemotion bench faults`: the matrix (long versions, each case `repeats` times by default),
    its summary for the JSON."""
    cases = [c for c in all_cases() if not only or c.name in only or c.rig in only]
    unknown = set(only or ()) - {c.name for c in all_cases()} - {c.rig for c in all_cases()}
    if unknown:
        raise ValueError(f"unknown fault case or rig {sorted(unknown)}; known: "
                         f"{', '.join(c.name for c in all_cases())}")
    started = time.monotonic()
    results = run_cases(cases, all_rigs(), long=long, on_result=on_result, repeats=repeats)
    return {"long": long, "repeats": repeats, "seconds": round(time.monotonic() - started, 1),
            **summary(results)}
