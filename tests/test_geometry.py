"""Property tests of the SE(3) algebra in the T_a_b convention."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import assume, given
from hypothesis import strategies as st
from scipy.spatial.transform import Rotation

from spinemotion import geometry as g

finite = st.floats(-2.0, 2.0, allow_nan=False)
vec3 = st.tuples(finite, finite, finite).map(np.array)
angle = st.floats(-3.0, 3.0, allow_nan=False)


@st.composite
def transforms(draw) -> np.ndarray:
    q = np.array(draw(st.tuples(*[st.floats(-1, 1, allow_nan=False)] * 4)))
    if np.linalg.norm(q) < 1e-3:
        q = np.array([0.0, 0.0, 0.0, 1.0])
    return g.from_quat(q / np.linalg.norm(q), draw(vec3))


@given(transforms(), transforms(), transforms())
def test_compose_is_associative_and_inverse_undoes(A, B, C):
    assert np.allclose(g.compose(A, B, C), A @ (B @ C))
    assert np.allclose(g.inv(A) @ A, np.eye(4), atol=1e-9)
    assert np.allclose(g.inv(A @ B), g.inv(B) @ g.inv(A), atol=1e-9)
    assert g.is_rigid(A @ B)


@given(transforms(), st.lists(vec3, min_size=1, max_size=5))
def test_transform_points_matches_homogeneous_product(T, points):
    P = np.stack(points)
    expected = (T @ np.c_[P, np.ones(len(P))].T).T[:, :3]
    assert np.allclose(g.transform_points(T, P), expected)


@given(transforms())
def test_quaternion_round_trip(T):
    q, t = g.to_quat(T)
    assert q[3] >= 0
    assert np.allclose(g.from_quat(q, t), T, atol=1e-9)


@given(vec3, st.tuples(finite, finite, finite).map(np.array))
def test_exp_log_round_trip(v, w):
    w = w if np.linalg.norm(w) < 3.0 else w / np.linalg.norm(w) * 3.0
    xi = np.r_[v, w]
    T = g.exp_se3(xi)
    assert g.is_rigid(T)
    assert np.allclose(g.log_se3(T), xi, atol=1e-7)


def test_exp_of_pure_translation_and_small_angle():
    assert np.allclose(g.exp_se3([1, 2, 3, 0, 0, 0])[:3, 3], [1, 2, 3])
    xi = np.array([0.1, 0.0, 0.0, 0.0, 0.0, 1e-10])
    assert np.allclose(g.log_se3(g.exp_se3(xi)), xi, atol=1e-12)


@given(transforms(), transforms(), st.floats(0.0, 1.0))
def test_interpolate_hits_ends_and_is_rigid(A, B, alpha):
    assert np.allclose(g.interpolate(A, B, 0.0), A, atol=1e-9)
    assert np.allclose(g.interpolate(A, B, 1.0), B, atol=1e-9)
    mid = g.interpolate(A, B, alpha)
    assert g.is_rigid(mid, tol=1e-6)
    # SLERP moves the rotation at constant rate: the angle to A is alpha times the whole angle
    _, whole = g.distance(A, B)
    _, part = g.distance(A, mid)
    if whole < 3.0:
        assert part == pytest.approx(alpha * whole, abs=1e-6)


@given(angle, vec3)
def test_rotation_about_keeps_the_pivot_fixed(theta, pivot):
    T = g.rotation_about([0.3, -0.5, 1.0], theta, pivot)
    assert np.allclose(g.transform_points(T, pivot[None]), pivot[None], atol=1e-9)


def test_pose_buffer_interpolates_and_refuses_outside_its_span():
    buf = g.PoseBuffer()
    buf.add(0, g.make_T(t=[0, 0, 0]))
    buf.add(1_000_000, g.from_rotvec([0, 0, np.pi / 2], [1.0, 0, 0]))
    mid = buf.lookup(500_000)
    assert np.allclose(mid[:3, 3], [0.5, 0, 0])
    assert np.allclose(Rotation.from_matrix(mid[:3, :3]).as_rotvec(), [0, 0, np.pi / 4])
    with pytest.raises(LookupError):
        buf.lookup(2_000_000)
    with pytest.raises(ValueError):
        buf.add(10, np.eye(4))


@given(st.integers(1, 9), st.integers(1, 40), st.integers(0, 2**32 - 1))
def test_a_full_pose_buffer_keeps_the_newest_samples_and_interpolates_across_its_wrap(size, added, seed):
    rng = np.random.default_rng(seed)
    stamps = np.cumsum(rng.integers(1, 1000, size=added))
    poses = [g.from_rotvec(rng.normal(size=3) * 0.5, rng.normal(size=3)) for _ in range(added)]
    buf = g.PoseBuffer(max_samples=size)
    for stamp, T in zip(stamps, poses, strict=True):
        buf.add(int(stamp), T)
    kept = min(size, added)
    assert len(buf) == kept
    assert buf.span_ns() == (int(stamps[-kept]), int(stamps[-1]))
    for i in range(added - kept, added - 1):  # between each kept pair, and on each kept sample
        t0, t1 = int(stamps[i]), int(stamps[i + 1])
        mid = (t0 + t1) // 2
        assert np.allclose(buf.lookup(mid), g.interpolate(poses[i], poses[i + 1], (mid - t0) / (t1 - t0)))
        assert np.allclose(buf.lookup(t0), poses[i])
    assert np.allclose(buf.lookup(int(stamps[-1])), poses[-1])
    if added > size:
        with pytest.raises(LookupError):
            buf.lookup(int(stamps[-kept]) - 1)


@given(vec3, st.floats(0.0, np.pi), st.booleans())
def test_to_quat_is_bit_for_bit_scipys_quaternion(axis, angle, canonical):
    assume(np.linalg.norm(axis) > 1e-3)
    R = Rotation.from_rotvec(axis / np.linalg.norm(axis) * angle).as_matrix()
    expected = Rotation.from_matrix(R).as_quat()
    if canonical and expected[3] < 0:
        expected = -expected
    assert np.array_equal(g.quat_xyzw(R.tolist(), canonical=canonical), expected)
    if canonical:
        assert np.array_equal(g.to_quat(g.make_T(R))[0], expected)


def test_frame_graph_resolves_the_papers_chain():
    rng = np.random.default_rng(1)

    def random_T():
        return g.from_rotvec(rng.normal(size=3), rng.normal(size=3))

    T_C_O, T_O_R, T_F_U = random_T(), random_T(), random_T()
    T_R_F0, T_R_F1 = random_T(), random_T()
    graph = g.FrameGraph()
    graph.set_static("C", "O", T_C_O)
    graph.set_static("O", "R", T_O_R)
    graph.set_static("F", "U", T_F_U)
    graph.set_dynamic("R", "F", 100, T_R_F0)
    graph.set_dynamic("R", "F", 200, T_R_F1)
    expected = T_C_O @ T_O_R @ g.interpolate(T_R_F0, T_R_F1, 0.25) @ T_F_U
    assert np.allclose(graph.lookup("C", "U", 125), expected)
    assert np.allclose(graph.lookup("U", "C", 125), g.inv(expected))
    with pytest.raises(LookupError):
        graph.lookup("C", "nowhere")
    with pytest.raises(ValueError):
        graph.set_static("C", "X", np.diag([2.0, 1, 1, 1]))
