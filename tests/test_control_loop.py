"""Closed-loop sweeps: the real FRI client, sweep controller and supervisor against the KUKA emulator in its
own process (FRI over UDP, Sunrise over TCP, gelatin contact): force regulation, a stiffness step, a
force spike (stop + retract), a software stop, a lost FRI link, and no contact."""

from __future__ import annotations

import time
import warnings
from collections.abc import Iterator

import numpy as np
import pytest

from spinemotion.control.bench import SweepRig, probe_down, rt_call, score_sweep
from spinemotion.control.force import AdmittanceParams
from spinemotion.control.sweep import Phase, SweepParams
from spinemotion.errors import CommandRejected, DeviceTimeoutError
from spinemotion.msgs import SimpleRequest

PLANE_Z = 0.36          # gelatin top in R, 4 cm under the probe of the emulator's home pose
STIFFNESS = 2000.0      # N/m, the emulator's default gelatin
TARGET_N = 5.0
SPEED = 0.02            # m/s: twice the default, to keep the suite short
# the lateral offset of the lines: the probe of the home pose is at y = 0, x = 0.61
X0 = 0.61
# The suite shares a 2-core machine with other real-time loops: a 5 ms send period keeps FRI quality
# GOOD there (the 1 ms figures come from `spinemotion bench sweep`). The controllers are period-agnostic.
PERIOD_S = 0.005


def short_params() -> SweepParams:
    return SweepParams(approach_height_m=0.01, admittance=AdmittanceParams(seek_speed_m_s=0.01))


@pytest.fixture(scope="module")
def rig() -> Iterator[SweepRig]:
    with SweepRig(plane_z=PLANE_Z, stiffness=STIFFNESS, sweep_params=short_params(), period_s=PERIOD_S) as r:
        assert r.client.active, r.errors
        yield r


@pytest.fixture
def fresh(rig: SweepRig) -> Iterator[SweepRig]:
    """The rig with the default gelatin, commanding and the probe lifted off, after each test too.

    A session the controller ended (a stall of this shared VM, or the test before) is opened again, so
    one lost overlay fails one test, not every test after it."""
    rig.emulator.set_plane(PLANE_Z, STIFFNESS)
    if not rig.client.active and not rig.errors:
        warnings.warn(f"FRI overlay had ended ({rig.channel.status()}); opening a new session", stacklevel=1)
        rig.reopen_session()
        rt_call(rig.stages.handle_retract, SimpleRequest(reason="test set-up: new session"))  # re-arms
    yield rig
    rig.emulator.set_plane(PLANE_Z, STIFFNESS)
    if rig.client.active and (rig.stages.sweep.busy or rig.client.command.source == "tripped"):
        rt_call(rig.stages.handle_retract, SimpleRequest(reason="test cleanup"))
    rig.stages.trips.take(0)


def line(dy0: float, dy1: float, z: float = PLANE_Z) -> tuple[np.ndarray, np.ndarray]:
    return np.array([X0, dy0, z]), np.array([X0, dy1, z])


def wait_phase(ticket, phase: Phase, timeout_s: float = 15.0) -> None:
    deadline = time.monotonic() + timeout_s
    while ticket.phase != phase and not ticket.done.is_set():
        assert time.monotonic() < deadline, f"phase {phase.name} not reached (now {ticket.phase.name})"
        time.sleep(0.005)
    assert not ticket.done.is_set() or ticket.ok is not False, ticket.reason


def test_sweep_holds_5_newtons_on_the_line(fresh: SweepRig) -> None:
    fresh.emulator.set_contact(friction=0.2)  # gel-coated probe on gelatin drags a little
    p0, p1 = line(0.04, -0.04)
    ticket = fresh.start_sweep(probe_down(p0), probe_down(p1), SPEED, TARGET_N)
    assert ticket.wait(30.0) and ticket.ok, ticket.reason
    time.sleep(0.1)
    score, _ = score_sweep(fresh, p0, p1, TARGET_N)
    print(f"\nsweep 80 mm at {SPEED * 1e3:.0f} mm/s, friction 0.2: force RMS {score.force_rms_n:.3f} N, "
          f"max error {score.force_max_err_n:.3f} N, lateral max {score.path_dev_max_m * 1e3:.3f} mm, "
          f"normal offset {score.normal_offset_mean_m * 1e3:.2f} mm, "
          f"truth check {score.truth_check_max_n:.3f} N ({fresh.truth.slow_polls} slow polls left out)")
    assert score.force_rms_n <= 0.5 and score.force_max_err_n <= 1.5
    assert score.path_dev_max_m <= 1e-3
    assert score.duration_s == pytest.approx(0.08 / SPEED, rel=0.25)
    # the probe pressed in by f/k, which is what 5 N on this gelatin means
    assert score.normal_offset_mean_m == pytest.approx(TARGET_N / STIFFNESS, abs=0.5e-3)
    assert score.truth_check_max_n < 0.3
    assert fresh.client.stats.trips == 0 and fresh.stages.trips.count == 0
    up = fresh.probe_pose()[2, 3]
    assert up > PLANE_Z + 0.02  # retracted at the end


def test_stiffness_step_is_rejected_within_half_a_second(fresh: SweepRig) -> None:
    p0, p1 = line(0.04, -0.04)
    ticket = fresh.start_sweep(probe_down(p0), probe_down(p1), SPEED, TARGET_N)
    wait_phase(ticket, Phase.SWEEP)
    time.sleep(0.8)
    t_up = time.monotonic()
    fresh.emulator.set_contact(stiffness_n_per_m=5000.0)  # a stiffer patch: 5 N -> 12.5 N at once
    time.sleep(1.0)
    t_down = time.monotonic()
    fresh.emulator.set_contact(stiffness_n_per_m=1000.0)  # a softer one
    assert ticket.wait(30.0) and ticket.ok, ticket.reason
    log = fresh.stages.sweep.log.arrays()
    t = log["t_s"] + fresh.stages.sweep.log.t0
    force = log["force_n"]
    for t_step, name in ((t_up, "stiffer"), (t_down, "softer")):
        after = (t >= t_step) & (t <= t_step + 0.9) & (log["phase"] == Phase.SWEEP)
        err = np.abs(force[after] - TARGET_N)
        settled = t[after][err > 0.5]
        settle_s = (settled[-1] - t_step) if settled.size else 0.0
        print(f"\n{name}: peak error {err.max():.2f} N, back within 0.5 N after {settle_s * 1e3:.0f} ms")
        assert settle_s < 0.5
        assert err[t[after] > t_step + 0.6].max() < 0.5
    assert fresh.stages.trips.count == 0 and force[log["phase"] == Phase.SWEEP].max() < 15.0


def test_force_spike_stops_and_retracts_within_50_ms(fresh: SweepRig) -> None:
    p0, p1 = line(0.04, -0.04)
    ticket = fresh.start_sweep(probe_down(p0), probe_down(p1), SPEED, TARGET_N)
    wait_phase(ticket, Phase.SWEEP)
    time.sleep(0.5)
    t_spike = time.monotonic()
    fresh.emulator.set_plane(PLANE_Z + 0.006, STIFFNESS)  # the body rises 6 mm: about 17 N at once
    assert ticket.wait(10.0)
    assert not ticket.ok and "contact force" in ticket.reason and "retracted" in ticket.reason
    trips = fresh.stages.trips.take(1.0)
    assert [(tr.kind, tr.action) for tr in trips] == [("force", "retract")]
    t_detect = trips[0].monotonic_s
    log = fresh.stages.sweep.log.arrays()
    t = log["t_s"] + fresh.stages.sweep.log.t0
    retract = t[log["phase"] == Phase.RETRACT]
    ref_z, meas_z = log["ref_z"], fresh.stages.sweep.log.measured_positions(fresh.model)[:, 2]
    i_detect = int(np.searchsorted(t, t_detect))
    moved = np.flatnonzero((t > t_detect) & (meas_z > meas_z[i_detect] + 0.5e-3))
    ref_y = log["ref_y"]
    stopped = np.flatnonzero((t > t_detect) & (np.abs(np.gradient(ref_y, t)) < 1e-3))
    below = np.flatnonzero((t > t_detect) & (log["force_n"] < 15.0))
    ms = {name: (value - t_detect) * 1e3 for name, value in
          (("retract", retract[0]), ("stop", t[stopped[0]]), ("up", t[moved[0]]), ("below", t[below[0]]))}
    print(f"\nspike at +0 ms: detected +{(t_detect - t_spike) * 1e3:.0f} ms; after detection: retract "
          f"command +{ms['retract']:.1f} ms, tangential stop +{ms['stop']:.0f} ms, probe 0.5 mm up "
          f"+{ms['up']:.0f} ms, force estimate below the limit +{ms['below']:.0f} ms")
    first_after = int(np.searchsorted(t, t_detect, side="right"))
    assert log["phase"][first_after] == Phase.RETRACT  # the very next cycle retracts
    assert t[stopped[0]] - t_detect < 0.05 and t[moved[0]] - t_detect < 0.05
    assert ref_z[-1] > ref_z[i_detect] + 0.025  # lifted the full retract height
    assert fresh.client.active and fresh.client.command.source != "tripped"  # held, not dropped
    time.sleep(0.2)  # the arm settles on the last command (it lags by about one send period)
    q_before = fresh.client.state.q_measured.copy()
    time.sleep(0.3)
    assert np.abs(fresh.client.state.q_measured - q_before).max() < 1e-4  # standing still
    assert fresh.emulator.stats()["force_R"][2] == 0.0  # off the surface


def test_software_stop_holds_and_retract_rearms(fresh: SweepRig) -> None:
    p0, p1 = line(0.03, -0.03)
    ticket = fresh.start_sweep(probe_down(p0), probe_down(p1), SPEED, TARGET_N)
    wait_phase(ticket, Phase.SWEEP)
    fresh.stages.handle_stop(SimpleRequest(reason="operator pressed stop"))
    assert ticket.wait(2.0) and not ticket.ok and "software stop" in ticket.reason
    assert fresh.client.command.source == "tripped"
    trips = fresh.stages.trips.take(1.0)
    assert trips[-1].kind == "stop" and trips[-1].action == "hold"
    time.sleep(0.2)
    q_held = fresh.client.state.q_measured.copy()
    time.sleep(0.3)
    assert np.abs(fresh.client.state.q_measured - q_held).max() < 1e-4
    with pytest.raises(CommandRejected, match="held after a safety trip"):
        rt_call(fresh.stages.start_sweep, fresh.sweep_request(probe_down(p0), probe_down(p1)))
    z_before = fresh.probe_pose()[2, 3]
    reply = rt_call(fresh.stages.handle_retract, SimpleRequest(reason="after stop"))
    assert reply.accepted and reply.done, reply.reason
    assert fresh.probe_pose()[2, 3] > z_before + 0.025 and fresh.client.command.source != "tripped"


def test_no_contact_found_retracts_with_a_reason(fresh: SweepRig) -> None:
    fresh.emulator.clear_contact()
    p0, p1 = line(0.02, -0.02)
    ticket = fresh.start_sweep(probe_down(p0), probe_down(p1), SPEED, TARGET_N)
    assert ticket.wait(15.0) and not ticket.ok
    assert "no contact within 20 mm" in ticket.reason and "retracted" in ticket.reason


def test_lost_fri_link_mid_sweep_leaves_the_robot_held() -> None:
    with SweepRig(plane_z=PLANE_Z, stiffness=STIFFNESS, sweep_params=short_params(), period_s=PERIOD_S) as r:
        assert r.client.active
        p0, p1 = line(0.03, -0.03)
        ticket = r.start_sweep(probe_down(p0), probe_down(p1), SPEED, TARGET_N)
        wait_phase(ticket, Phase.SWEEP)
        r.emulator.set_faults(silence_s=0.3)
        assert ticket.wait(2.0) and not ticket.ok
        assert "FRI link lost" in ticket.reason or "FRI session" in ticket.reason
        time.sleep(0.5)
        assert r.errors and isinstance(r.errors[0], DeviceTimeoutError)
        assert "stopped commanding" in str(r.errors[0])
        first = r.emulator.stats()
        time.sleep(0.3)
        second = r.emulator.stats()
        assert first["session"] in ("MONITORING_WAIT", "MONITORING_READY")
        assert np.abs(second["q"] - first["q"]).max() < 1e-5   # the controller holds the arm
        assert 0.0 < second["force_R"][2] < 12.0                # still on the gelatin, not pushing on
        assert not r.client.active and r.stages.sweep.phase == Phase.IDLE
