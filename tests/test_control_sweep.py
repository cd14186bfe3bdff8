"""Sweep planning (Ruckig, phase-synchronised), the axial admittance, the supervisor's checks, the
protocol's sweep geometry and run control: pure functions and objects, no emulator."""

from __future__ import annotations

import math
import threading
import time

import numpy as np
import pytest

from spinemotion.control.force import AdmittanceParams, AxialAdmittance, LowPass, axial_force
from spinemotion.control.kinematics import PROBE, LbrModel
from spinemotion.control.protocol import Aborted, Reporter, RunControl, image_pose, skin_point_C
from spinemotion.control.robot_service import R_PROBE_U, nominal_T_F_U
from spinemotion.control.safety import SafetyParams, SafetySupervisor
from spinemotion.control.sweep import (
    IkStep,
    Limits,
    PoseLine,
    SweepParams,
    line_deviation,
    plan_move,
    plan_sweep,
)
from spinemotion.drivers.kuka.base import JointCommand
from spinemotion.drivers.kuka.protocol import MonitoringSample, Quality
from spinemotion.errors import CommandRejected, SafetyTrip
from spinemotion.geometry import axis_angle, make_T
from spinemotion.msgs import ScanState

HOME = np.radians([0.0, 30.0, 0.0, -60.0, 0.0, 90.0, 0.0])
DOWN = np.diag([-1.0, 1.0, -1.0])


@pytest.fixture(scope="module")
def model() -> LbrModel:
    return LbrModel()


def sampled(line: PoseLine, n: int = 400) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    T, v, a = np.eye(4), np.zeros(3), np.zeros(3)
    poses, speeds, fractions = [], [], []
    for t in np.linspace(0.0, line.duration, n):
        fractions.append(line.sample(t, T, v, a))
        poses.append(T.copy())
        speeds.append(np.linalg.norm(v))
    return np.array(poses), np.array(speeds), np.array(fractions)


def test_line_is_straight_jerk_limited_and_within_speed() -> None:
    p0, p1 = np.array([0.6, 0.09, 0.15]), np.array([0.62, -0.08, 0.14])
    line = PoseLine(make_T(DOWN, p0), make_T(DOWN, p1), Limits(0.01, 0.05, 0.5))
    poses, speeds, fractions = sampled(line)
    lateral, normal, along = line_deviation(poses[:, :3, 3], p0, p1, DOWN[:, 2])
    assert lateral.max() < 1e-9 and np.abs(normal).max() < 0.5 * 0.02  # on the line (normal: its slope)
    assert speeds.max() == pytest.approx(0.01, rel=1e-3)              # cruises at the set speed
    assert np.all(np.diff(along) >= -1e-12) and fractions[-1] == pytest.approx(1.0)
    length = np.linalg.norm(p1 - p0)
    assert line.duration == pytest.approx(length / 0.01 + 0.01 / 0.05 + 0.05 / 0.5, rel=0.05)


def test_orientation_turns_with_the_path_fraction() -> None:
    R1 = DOWN @ axis_angle([1.0, 0.0, 0.0], math.radians(20.0))[:3, :3]
    line = PoseLine(make_T(DOWN, [0.6, 0.0, 0.2]), make_T(R1, [0.6, -0.1, 0.2]), Limits(0.02, 0.1, 1.0))
    poses, _, fractions = sampled(line, 200)
    for T, s in zip(poses, fractions, strict=True):
        expected = DOWN @ axis_angle([1.0, 0.0, 0.0], math.radians(20.0) * s)[:3, :3]
        assert np.abs(T[:3, :3] - expected).max() < 1e-6


def test_retract_profile_starts_from_the_motion_in_progress() -> None:
    traj = plan_move([0.6, 0.0, 0.15], [0.0, -0.01, 0.002], [0.0, 0.0, 0.0], [0.6, -0.001, 0.18],
                     Limits(0.05, 2.0, 100.0))
    _, v, _ = traj.at_time(0.0)
    assert np.allclose(v, [0.0, -0.01, 0.002])
    p_end, v_end, _ = traj.at_time(traj.duration)
    assert np.allclose(p_end, [0.6, -0.001, 0.18]) and np.allclose(v_end, 0.0)
    assert traj.duration < 1.0


def test_admittance_holds_the_force_on_soft_to_firm_gelatin() -> None:
    """The loop of the robot: spring tissue, 10 Hz low-passed force estimate one cycle late, 1 kHz."""
    for stiffness in (300.0, 2000.0, 8000.0):
        law, force_filter = AxialAdmittance(AdmittanceParams()), LowPass(10.0, size=1)
        law.reset(offset_m=-0.005)
        measured, forces = 0.0, []
        for _ in range(8000):
            d = law.step(measured, 0.001)
            true = stiffness * max(d, 0.0)
            forces.append(true)
            measured = float(force_filter.update(np.array([true]), 0.001)[0])
        forces = np.array(forces)
        assert abs(forces[-1000:].mean() - 5.0) < 0.01, stiffness       # integral action: exact
        assert forces.max() < 5.0 + 2.5, stiffness                       # no large overshoot: stable
        assert np.ptp(forces[-1000:]) < 0.05, stiffness                  # no limit cycle


def test_admittance_speed_is_bounded_and_contact_is_detected() -> None:
    law = AxialAdmittance(AdmittanceParams(seek_speed_m_s=0.01))
    for _ in range(2000):
        law.step(0.0, 0.001)  # free space: seek at the seek speed, no faster
    assert law.speed_m_s == pytest.approx(0.01, rel=1e-3) and not law.in_contact
    law.step(3.0, 0.001)
    assert law.in_contact
    assert axial_force(np.array([0.0, 0.0, 5.0]), DOWN[:, 2]) == pytest.approx(5.0)


def test_plan_sweep_rejects_what_cannot_be_a_sweep(model: LbrModel) -> None:
    params = SweepParams()
    start = make_T(DOWN, [0.6, 0.05, 0.15])
    with pytest.raises(CommandRejected, match="climbs"):
        plan_sweep(model, start, make_T(DOWN, [0.6, 0.05, 0.10]), HOME, params, 5.0)
    with pytest.raises(CommandRejected, match="exceeds"):
        plan_sweep(model, start, make_T(DOWN, [0.6, -0.40, 0.15]), HOME, params, 5.0)
    with pytest.raises(CommandRejected, match="unreachable"):
        plan_sweep(model, make_T(DOWN, [1.3, 0.0, 0.15]), make_T(DOWN, [1.3, -0.1, 0.15]), HOME, params, 5.0)
    tilted = DOWN @ axis_angle([1.0, 0.0, 0.0], math.radians(40.0))[:3, :3]
    with pytest.raises(CommandRejected, match="orientations differ"):
        plan_sweep(model, start, make_T(tilted, [0.6, -0.05, 0.15]), HOME, params, 5.0)
    plan = plan_sweep(model, start, make_T(DOWN, [0.6, -0.05, 0.15]), HOME, params, 5.0)
    assert plan.line is not None and plan.T_R_pre[2, 3] == pytest.approx(0.18)
    assert not plan.hold and plan_sweep(model, start, start, HOME, params, 5.0).hold


def test_one_ik_step_follows_a_moving_reference(model: LbrModel) -> None:
    ik, q = IkStep(model), HOME.copy()
    T = model.fk(HOME, PROBE).copy()
    for _ in range(200):  # 50 mm/s for 0.2 s at 1 kHz
        T[1, 3] += 5e-5
        ik(T, q)
    assert np.linalg.norm(model.fk(q, PROBE)[:3, 3] - T[:3, 3]) < 1e-6


class _Force:
    name = "test_force"

    def __init__(self) -> None:
        self.value, self.age = np.zeros(3), 0.0

    def force_R(self) -> np.ndarray:
        return self.value

    def age_s(self) -> float:
        return self.age


class _Retractor:
    def __init__(self) -> None:
        self.reasons: list[str] = []
        self.retracting = self.in_contact = self.busy = False

    def emergency_retract(self, reason: str) -> None:
        self.reasons.append(reason)
        self.retracting = True


def supervisor(model: LbrModel) -> tuple[SafetySupervisor, _Force, _Retractor, MonitoringSample,
                                         JointCommand]:
    force, retractor = _Force(), _Retractor()
    params = SafetyParams(max_joint_speed_rad_s=tuple(model.v_max * 0.5))
    sup = SafetySupervisor(model, params, force, retractor)
    state = MonitoringSample.for_joints(7)
    state.q_measured[:] = HOME
    state.quality = Quality.EXCELLENT
    command = JointCommand(q=HOME.copy())
    sup.on_activate(state, command)
    return sup, force, retractor, state, command


def test_supervisor_retracts_on_force_and_on_a_stale_reading_in_contact(model: LbrModel) -> None:
    sup, force, retractor, state, command = supervisor(model)
    sup.update(state, command, 0.001)
    force.value = np.array([0.0, 0.0, 20.0])
    for _ in range(20):
        sup.update(state, command, 0.001)
    assert len(retractor.reasons) == 1 and "above 15.0 N" in retractor.reasons[0]
    assert [(t.kind, t.action) for t in sup.trips.take(0)] == [("force", "retract")]
    sup, force, retractor, state, command = supervisor(model)
    retractor.in_contact, force.age = True, 0.5
    sup.update(state, command, 0.001)
    assert "no force reading" in retractor.reasons[0]


@pytest.mark.parametrize(("change", "kind"), [
    (lambda s, c: c.q.__setitem__(1, math.radians(118.0)), "joint_limit"),
    (lambda s, c: c.q.__setitem__(0, c.q[0] + 0.01), "joint_speed"),
    (lambda s, c: s.q_measured.__setitem__(3, s.q_measured[3] + 0.06), "tracking"),
    (lambda s, c: setattr(s, "quality", Quality.FAIR), "fri_quality"),
])
def test_supervisor_holds_on_every_other_limit(model: LbrModel, change, kind: str) -> None:
    sup, _, _, state, command = supervisor(model)
    change(state, command)
    with pytest.raises(SafetyTrip):
        sup.update(state, command, 0.001)
    assert sup.trips.last.kind == kind and sup.trips.last.action == "hold"


def test_supervisor_workspace_and_software_stop(model: LbrModel) -> None:
    sup, _, _, state, command = supervisor(model)
    sup.params.workspace_max_m = (0.9, 0.5, 0.3)
    sup.__init__(model, sup.params, sup.force, sup.retractor)  # the box is read at construction
    sup.on_activate(state, command)
    with pytest.raises(SafetyTrip, match="workspace"):
        sup.update(state, command, 0.001)  # the home pose's probe is at z = 0.40 m
    sup, _, _, state, command = supervisor(model)
    sup.request_stop("operator")
    with pytest.raises(SafetyTrip, match="software stop"):
        sup.update(state, command, 0.001)


def test_image_pose_is_axial_and_puts_the_face_on_the_point() -> None:
    T = image_pose(np.array([0.6, 0.05, 0.15]), np.array([0.0, 0.0, -1.0]), np.array([0.0, -1.0, 0.0]), 0.04)
    R = T[:3, :3]
    assert np.allclose(R.T @ R, np.eye(3)) and np.linalg.det(R) == pytest.approx(1.0)
    assert np.allclose(R[:, 1], [0, 0, -1])  # depth: down into the body
    assert np.allclose(R[:, 2], [0, -1, 0])  # elevation: along the sweep
    assert np.allclose(T[:3, :3] @ [0.02, 0, 0] + T[:3, 3], [0.6, 0.05, 0.15])
    T_F_probe = make_T(t=[0.0, 0.0, 0.2])
    T_F_U = nominal_T_F_U(T_F_probe, 0.04)
    assert np.allclose((T_F_U @ [0.02, 0, 0, 1])[:3], [0, 0, 0.2]) and np.allclose(T_F_U[:3, :3], R_PROBE_U)


def test_skin_point_is_above_the_most_posterior_bone() -> None:
    import trimesh

    class Model:
        class axes:  # noqa: N801  (a namespace standing in for SpineAxes)
            anterior = np.array([1.0, 0.0, 0.0])

        @staticmethod
        def centroid_C(level: str) -> np.ndarray:
            return np.zeros(3)

        @staticmethod
        def mesh_C(level: str):
            return trimesh.creation.box(extents=(0.04, 0.03, 0.03))

    p = skin_point_C(Model(), "L1", 0.015)
    assert np.allclose(p, [-0.035, 0.0, 0.0])


def test_run_control_pause_resume_abort() -> None:
    control, paused = RunControl(), []
    control.pause()
    threading.Timer(0.2, control.resume).start()
    started = time.monotonic()
    control.wait_while_paused(lambda: paused.append(True))
    assert paused == [True] and time.monotonic() - started >= 0.15
    threading.Timer(0.1, control.abort, args=("test",)).start()
    with pytest.raises(Aborted, match="test"):
        control.sleep(5.0)


def test_reporter_publishes_changes_and_throttles_progress() -> None:
    published: list[ScanState] = []
    report = Reporter(published.append)
    report.update(step="a", status="running")
    for i in range(50):
        report.update(progress=i / 50)
    report.update(status="done")
    assert published[0].status == "running" and published[-1].status == "done"
    assert len(published) < 10 and all(m.stamp_ns > 0 for m in published)


def test_ft_stream_force_is_rotated_into_the_base_and_ages() -> None:
    from spinemotion.control.force import StreamForce
    from spinemotion.msgs import Vector3, Wrench

    R_R_F = DOWN  # flange pointing down
    source = StreamForce(np.eye(3), lambda: R_R_F)
    assert source.age_s() == float("inf")
    source.on_wrench(Wrench(force=Vector3(x=0.0, y=0.0, z=-5.0), valid=True))  # pushed back along -z_F
    assert np.allclose(source.force_R(), [0.0, 0.0, 5.0]) and source.age_s() < 0.1
    assert axial_force(source.force_R(), DOWN[:, 2]) == pytest.approx(5.0)
    source.on_wrench(Wrench(force=Vector3(x=0.0, y=0.0, z=-50.0), valid=False))  # invalid: ignored
    assert np.allclose(source.force_R(), [0.0, 0.0, 5.0])
