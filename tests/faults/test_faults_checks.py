"""The matrix's own checks fail on the faults they exist for (a test that cannot fail proves nothing)."""

from __future__ import annotations

import numpy as np

from spinemotion.control.faults import all_cases, max_command_step, run_case
from spinemotion.control.faults_devices import degrade_check
from spinemotion.control.faults_robot import check_continue, check_safe_stop
from spinemotion.control.faults_system import check_kill, check_link


def log(qs: list[float], seqs: list[int]) -> list:
    return [(s, s, np.full(7, q), 0) for q, s in zip(qs, seqs, strict=True)]


def test_step_is_per_client_cycle_across_lost_commands_and_restarts() -> None:
    assert max_command_step(log([0.0, 0.002, 0.004], [1, 2, 3])) == 0.002
    assert max_command_step(log([0.0, 0.004], [1, 3])) == 0.002          # one command lost in between
    assert max_command_step(log([0.0, 0.005], [1, 2])) == 0.005          # a jump is seen
    assert max_command_step(log([0.5, 0.0, 0.001], [90, 1, 2])) == 0.001  # a new client starts a run


ROBOT_OK = {"in_contact_before_fault": True, "max_step_rad": 0.0004, "max_joint_step_rad": 0.002,
            "peak_force_n": 5.0, "force_limit_n": 15.0, "left_commanding": False, "trips": [],
            "left_commanding_in_window": False, "trips_in_window": [], "ended_normally": True,
            "end_controller": "hold", "health": {"status": "ok", "message": ""}, "lifted_off": True,
            "session_changes": [],
            "commanding_after_recovery": True,
            "recovery": {"retract": {"accepted": True, "done": True, "reason": ""}}}


def test_robot_checks_catch_steps_forces_silent_stops_and_failed_recovery() -> None:
    assert check_continue(ROBOT_OK) == []
    assert check_continue({**ROBOT_OK, "link_changes": {}}, "dropped")  # nothing was injected
    assert check_continue({**ROBOT_OK, "link_changes": {"dropped": 3}}, "dropped") == []
    assert check_continue({**ROBOT_OK, "max_step_rad": 0.0021})
    assert check_continue({**ROBOT_OK, "peak_force_n": 18.5})
    assert check_continue({**ROBOT_OK, "trips_in_window": ["fri_session: quality FAIR"]})
    assert check_continue({**ROBOT_OK, "left_commanding_in_window": True})
    assert check_continue({**ROBOT_OK, "ended_normally": False})
    stopped = {**ROBOT_OK, "left_commanding": True, "end_controller": "mirror"}
    check = check_safe_stop(("quality",))
    assert check(stopped)  # no trip, health "ok": an unreported stop fails
    reported = {**stopped, "trips": [("safety_held", "fri_session: quality FAIR")],
                "trips_in_window": ["fri_session: quality FAIR"],
                "health": {"status": "error", "message": "FRI commanding ended: quality FAIR"}}
    assert check(reported) == []
    assert check({**reported, "recovery": {"retract": {"accepted": False, "done": False, "reason": "x"}}})


def test_sensor_system_checks_catch_uncounted_unreported_unrecovered() -> None:
    ok = {"counter_changes": {"tracker_timeouts": 3}, "health_seen": [("degraded", "no reply within 0.3 s")],
          "flagged_during_fault": 0, "good_published_during_fault": 0, "recovered": True}
    check = degrade_check("tracker_timeouts", ("within",))
    assert check(ok) == []
    assert check({**ok, "counter_changes": {}})
    assert check({**ok, "health_seen": [("ok", "")]})
    assert check({**ok, "recovered": False})
    link = {"received_while_cut": 0, "published_while_cut": 100, "publish_errors": [],
            "ping_while_cut": "timeout", "ping_while_cut_s": 1.0, "resumed": True, "resumed_after_s": 1.0,
            "ping_after_restore": "ok"}
    assert check_link(link) == [] and check_link({**link, "received_while_cut": 3})
    kill = {"liveliness_lost": True, "restarted": True, "restarts": 1, "new_pid": 2, "killed_pid": 1,
            "alive_again": True, "other_node_alive_throughout": True, "other_node_pids": [5],
            "other_node_pid_before": 5}
    assert check_kill(kill) == [] and check_kill({**kill, "restarts": 0})


def test_every_case_is_documented_and_a_harness_error_fails_the_case() -> None:
    from pathlib import Path

    doc = (Path(__file__).resolve().parents[2] / "docs" / "faults.md").read_text()
    cases = all_cases()
    assert len({c.name for c in cases}) == len(cases)
    missing = [c.name for c in cases if f"`{c.name}`" not in doc]
    assert not missing, f"docs/faults.md lacks {missing}"
    broken = run_case(cases[0].__class__(**{**cases[0].__dict__, "inject": lambda rig, long: 1 / 0}), None)
    assert not broken["pass"] and "ZeroDivisionError" in broken["observed"]["harness_error"]
