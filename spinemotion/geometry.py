"""SE(3) over numpy, in the project's `T_a_b` convention.

`T_a_b` is a 4x4 homogeneous matrix mapping coordinates in frame `b` to frame `a`, so
`T_a_c = T_a_b @ T_b_c` and `p_a = T_a_b @ p_b`. Quaternions are (x, y, z, w), scalar last, as in
scipy and the Foxglove schemas. Rotations use scipy's `Rotation`, which is well tested; only the
SE(3) exp/log (closed form, not in scipy) is written here.
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field

import numpy as np
from scipy.spatial.transform import Rotation

_EPS = 1e-9


def make_T(R: np.ndarray | None = None, t: Sequence[float] | np.ndarray | None = None) -> np.ndarray:
    """Homogeneous transform from a 3x3 rotation and a translation (metres)."""
    T = np.eye(4)
    if R is not None:
        T[:3, :3] = R
    if t is not None:
        T[:3, 3] = t
    return T


def inv(T: np.ndarray) -> np.ndarray:
    """Inverse of a rigid transform (cheaper and exacter than np.linalg.inv)."""
    R, t = T[:3, :3], T[:3, 3]
    Ti = np.eye(4)
    Ti[:3, :3] = R.T
    Ti[:3, 3] = -R.T @ t
    return Ti


def compose(*Ts: np.ndarray) -> np.ndarray:
    """`compose(T_a_b, T_b_c, ...)` = `T_a_b @ T_b_c @ ...`."""
    out = np.eye(4)
    for T in Ts:
        out = out @ T
    return out


def transform_points(T_a_b: np.ndarray, points_b: np.ndarray) -> np.ndarray:
    """Map an (N, 3) array of points from frame b to frame a."""
    points_b = np.asarray(points_b, dtype=float)
    return points_b @ T_a_b[:3, :3].T + T_a_b[:3, 3]


def transform_vectors(T_a_b: np.ndarray, vectors_b: np.ndarray) -> np.ndarray:
    """Rotate (N, 3) direction vectors from frame b to frame a (no translation)."""
    return np.asarray(vectors_b, dtype=float) @ T_a_b[:3, :3].T


def from_quat(q_xyzw: Sequence[float], t: Sequence[float] = (0.0, 0.0, 0.0)) -> np.ndarray:
    """Transform from a unit quaternion (x, y, z, w) and a translation."""
    return make_T(Rotation.from_quat(q_xyzw).as_matrix(), t)


def to_quat(T: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(quaternion xyzw with w >= 0, translation) of a transform."""
    return np.array(quat_xyzw(np.asarray(T, dtype=float)[:3, :3].tolist())), T[:3, 3].copy()


def quat_xyzw(R: list[list[float]], canonical: bool = True) -> tuple[float, float, float, float]:
    """Unit quaternion (x, y, z, w) of a rotation matrix given as nested lists, bit for bit what
    scipy's `Rotation.from_matrix(R).as_quat()` gives (with `canonical`, w >= 0 as `to_quat`).

    Shepperd's method on plain floats, scipy's branch order and arithmetic: scipy's `from_matrix`
    takes 130-155 us a call (scipy 1.17), which every pose on the bus paid: the robot emulator at
    200 Hz (`sim/probe`), the tracker per tool, fusion per vertebra.
    """
    trace = R[0][0] + R[1][1] + R[2][2]
    decision = (R[0][0], R[1][1], R[2][2], trace)
    choice = decision.index(max(decision))
    if choice == 3:
        q = [R[2][1] - R[1][2], R[0][2] - R[2][0], R[1][0] - R[0][1], 1 + trace]
    else:
        i, j, k = choice, (choice + 1) % 3, (choice + 2) % 3
        q = [0.0, 0.0, 0.0, R[k][j] - R[j][k]]
        q[i] = 1 - trace + 2 * R[i][i]
        q[j] = R[j][i] + R[i][j]
        q[k] = R[k][i] + R[i][k]
    norm = math.sqrt(q[0] * q[0] + q[1] * q[1] + q[2] * q[2] + q[3] * q[3])
    if canonical and q[3] < 0:
        norm = -norm
    return q[0] / norm, q[1] / norm, q[2] / norm, q[3] / norm


def from_rotvec(rotvec: Sequence[float], t: Sequence[float] = (0.0, 0.0, 0.0)) -> np.ndarray:
    """Transform from an axis-angle vector (axis * angle, radians) and a translation."""
    return make_T(Rotation.from_rotvec(rotvec).as_matrix(), t)


def to_rotvec(T: np.ndarray) -> np.ndarray:
    """Axis-angle vector of a transform's rotation."""
    return Rotation.from_matrix(T[:3, :3]).as_rotvec()


def axis_angle(axis: Sequence[float], angle: float) -> np.ndarray:
    """3x3 rotation about a (not necessarily unit) axis by an angle in radians.

    Rodrigues' formula (equal to scipy's Rotation.from_rotvec to 1e-15, 6x cheaper: the phantom
    builds 20 of these for every rendered frame)."""
    axis = np.asarray(axis, dtype=float)
    K = _skew(axis / np.linalg.norm(axis))
    return np.eye(3) + math.sin(angle) * K + (1.0 - math.cos(angle)) * (K @ K)


def rotation_about(axis: Sequence[float], angle: float, pivot: Sequence[float]) -> np.ndarray:
    """Transform rotating by `angle` about `axis` through the point `pivot`: [R, (I - R) p]."""
    R = axis_angle(axis, angle)
    p = np.asarray(pivot, dtype=float)
    return make_T(R, p - R @ p)


def _skew(w: np.ndarray) -> np.ndarray:
    return np.array([[0.0, -w[2], w[1]], [w[2], 0.0, -w[0]], [-w[1], w[0], 0.0]])


def exp_se3(xi: Sequence[float]) -> np.ndarray:
    """Exponential map of a twist xi = (v, w) (translation part first) to a transform."""
    xi = np.asarray(xi, dtype=float)
    v, w = xi[:3], xi[3:]
    theta = np.linalg.norm(w)
    W = _skew(w)
    if theta < 1e-8:
        V = np.eye(3) + 0.5 * W
    else:
        V = (
            np.eye(3)
            + (1.0 - np.cos(theta)) / theta**2 * W
            + (theta - np.sin(theta)) / theta**3 * (W @ W)
        )
    return make_T(Rotation.from_rotvec(w).as_matrix(), V @ v)


def log_se3(T: np.ndarray) -> np.ndarray:
    """Logarithm of a transform as a twist (v, w); inverse of `exp_se3` for angles below pi."""
    w = Rotation.from_matrix(T[:3, :3]).as_rotvec()
    theta = np.linalg.norm(w)
    W = _skew(w)
    if theta < 1e-8:
        V_inv = np.eye(3) - 0.5 * W
    else:
        half = 0.5 * theta
        V_inv = np.eye(3) - 0.5 * W + (1.0 - half / np.tan(half)) / theta**2 * (W @ W)
    return np.concatenate([V_inv @ T[:3, 3], w])


def interpolate(T0: np.ndarray, T1: np.ndarray, alpha: float) -> np.ndarray:
    """Pose between T0 (alpha=0) and T1 (alpha=1): SLERP for rotation, linear for translation.

    SLERP written as R0 exp(alpha log(R0^T R1)), the same geodesic: scipy's `Slerp` object took
    720 us a call (scipy 1.17), this 260 us, and every frame's pose lookup interpolates.
    """
    R0 = T0[:3, :3]
    step = Rotation.from_matrix(R0.T @ T1[:3, :3]).as_rotvec()
    R = R0 @ Rotation.from_rotvec(alpha * step).as_matrix()
    return make_T(R, (1.0 - alpha) * T0[:3, 3] + alpha * T1[:3, 3])


def distance(T0: np.ndarray, T1: np.ndarray) -> tuple[float, float]:
    """(translation distance in metres, rotation angle in radians) between two poses."""
    D = inv(T0) @ T1
    return float(np.linalg.norm(D[:3, 3])), float(np.linalg.norm(to_rotvec(D)))


def is_rigid(T: np.ndarray, tol: float = 1e-6) -> bool:
    """True when T is a proper rigid transform (orthonormal rotation, det +1, last row 0 0 0 1)."""
    T = np.asarray(T, dtype=float)
    if T.shape != (4, 4) or not np.isfinite(T).all():
        return False
    R = T[:3, :3]
    # np.allclose(a, b, atol=tol) written out (|a - b| <= tol + 1e-5 |b|): it cost 4x as much, and
    # every rendered frame and pose lookup checks its transforms
    return bool(
        (np.abs(R.T @ R - _EYE3) <= tol + 1e-5 * _EYE3).all()
        and abs(np.linalg.det(R) - 1.0) < tol
        and (np.abs(T[3] - _LAST_ROW) <= tol + 1e-5 * _LAST_ROW).all()
    )


_EYE3 = np.eye(3)
_LAST_ROW = np.array([0.0, 0.0, 0.0, 1.0])


class PoseBuffer:
    """A bounded, time-ordered history of one transform, looked up at any stamp by interpolation.

    Used for the robot flange pose and tracked tools, so that a frame stamped between two pose
    samples gets the pose at its own acquisition time (DESIGN.md, "Frames, units, time").

    The samples live in two numpy arrays (stamps, 4x4 poses) that double as they fill, up to
    `max_samples`, and then wrap as a ring: 136 bytes a sample, and no allocation once full. A
    deque of 4x4 arrays took 305 bytes a sample, and the perception node's 20 000-sample flange
    history (17 minutes of robot states at 20 Hz) grew by 5.8 MB as it filled: a soak read it as
    a slow leak.
    """

    def __init__(self, max_samples: int = 4096, max_extrapolation_ns: int = 0) -> None:
        if max_samples < 1:
            raise ValueError(f"a pose buffer holds at least one sample, not {max_samples}")
        self.max_samples = max_samples
        self.max_extrapolation_ns = max_extrapolation_ns
        size = min(max_samples, 64)
        self._stamps = np.zeros(size, dtype=np.int64)
        self._poses = np.zeros((size, 4, 4))
        self._count = 0
        self._head = 0  # physical index of the oldest sample (non-zero once the ring wrapped)

    def __len__(self) -> int:
        return self._count

    def _at(self, i: int) -> int:
        """Physical index of the i-th oldest sample (negative i from the newest)."""
        return (self._head + i % self._count) % len(self._stamps)

    def add(self, stamp_ns: int, T: np.ndarray) -> None:
        T = np.asarray(T, dtype=float)
        if T.shape != (4, 4):
            raise ValueError(f"a pose is a 4x4 transform, not an array of shape {T.shape}")
        if self._count:
            newest = int(self._stamps[self._at(-1)])
            if stamp_ns == newest:
                self._poses[self._at(-1)] = T
                return
            if stamp_ns < newest:
                raise ValueError(f"pose stamp {stamp_ns} is older than the last one {newest}")
        if self._count == len(self._stamps) < self.max_samples:  # full, still below the bound: grow
            size = min(2 * len(self._stamps), self.max_samples)  # the head is 0 until the ring wraps
            stamps, poses = np.empty(size, dtype=np.int64), np.empty((size, 4, 4))
            stamps[: self._count], poses[: self._count] = self._stamps, self._poses
            self._stamps, self._poses = stamps, poses
        if self._count < len(self._stamps):
            slot = self._count
            self._count += 1
        else:  # the ring: overwrite the oldest
            slot, self._head = self._head, (self._head + 1) % len(self._stamps)
        self._stamps[slot] = stamp_ns
        self._poses[slot] = T

    def span_ns(self) -> tuple[int, int]:
        if not self._count:
            raise LookupError("pose buffer is empty")
        return int(self._stamps[self._head]), int(self._stamps[self._at(-1)])

    def lookup(self, stamp_ns: int) -> np.ndarray:
        """Pose at `stamp_ns`; raises LookupError outside the buffered span (plus tolerance)."""
        first, last = self.span_ns()
        tol = self.max_extrapolation_ns
        if stamp_ns < first - tol or stamp_ns > last + tol:
            raise LookupError(f"stamp {stamp_ns} outside buffered poses [{first}, {last}] (+/-{tol} ns)")
        if stamp_ns <= first:
            return self._poses[self._head].copy()
        if stamp_ns >= last:
            return self._poses[self._at(-1)].copy()
        # the ring is two sorted runs, [head:] (older) then [:head]: search the run that holds it
        newer_run = self._head and stamp_ns >= self._stamps[0]
        start, end = (0, self._head) if newer_run else (self._head, self._count)
        j = start + int(np.searchsorted(self._stamps[start:end], stamp_ns, side="right"))
        i1 = j % len(self._stamps)  # first sample after the stamp; the one before it precedes it
        i0 = (i1 - 1) % len(self._stamps)
        t0, t1 = int(self._stamps[i0]), int(self._stamps[i1])
        return interpolate(self._poses[i0], self._poses[i1], (stamp_ns - t0) / (t1 - t0))


@dataclass
class _Edge:
    static: np.ndarray | None = None
    buffer: PoseBuffer | None = None


@dataclass
class FrameGraph:
    """Named frames joined by static or time-stamped transforms; resolves any chain by search.

    `set_static("C", "O", T_C_O)` then `set_dynamic("R", "F", stamp, T_R_F)` and
    `set_static("F", "U", T_F_U)` lets `lookup("C", "U", stamp)` return the paper's chain
    T_C_U = T_C_O @ T_O_R @ T_R_F(q) @ T_F_U.
    """

    max_samples: int = 4096
    _edges: dict[tuple[str, str], _Edge] = field(default_factory=dict)

    def set_static(self, parent: str, child: str, T_parent_child: np.ndarray) -> None:
        if not is_rigid(T_parent_child, tol=1e-5):
            raise ValueError(f"T_{parent}_{child} is not a rigid transform")
        self._edges[(parent, child)] = _Edge(static=np.array(T_parent_child, dtype=float))

    def set_dynamic(self, parent: str, child: str, stamp_ns: int, T_parent_child: np.ndarray) -> None:
        edge = self._edges.get((parent, child))
        if edge is None or edge.buffer is None:
            edge = _Edge(buffer=PoseBuffer(self.max_samples))
            self._edges[(parent, child)] = edge
        edge.buffer.add(stamp_ns, T_parent_child)

    def frames(self) -> set[str]:
        return {f for edge in self._edges for f in edge}

    def _neighbours(self, frame: str) -> Iterable[tuple[str, str, str, bool]]:
        for parent, child in self._edges:
            if parent == frame:
                yield child, parent, child, False
            elif child == frame:
                yield parent, parent, child, True

    def _path(self, a: str, b: str) -> list[tuple[str, str, bool]]:
        previous: dict[str, tuple[str, tuple[str, str, bool]] | None] = {a: None}
        queue = deque([a])
        while queue:
            frame = queue.popleft()
            if frame == b:
                break
            for nxt, parent, child, inverted in self._neighbours(frame):
                if nxt not in previous:
                    previous[nxt] = (frame, (parent, child, inverted))
                    queue.append(nxt)
        if b not in previous:
            raise LookupError(f"no chain of transforms from frame {a!r} to frame {b!r}")
        steps = []
        frame = b
        while previous[frame] is not None:
            frame, step = previous[frame]  # type: ignore[misc]
            steps.append(step)
        return steps[::-1]

    def lookup(self, a: str, b: str, stamp_ns: int | None = None) -> np.ndarray:
        """T_a_b, with time-stamped edges evaluated at `stamp_ns` (latest sample when None)."""
        T = np.eye(4)
        for parent, child, inverted in self._path(a, b):
            edge = self._edges[(parent, child)]
            if edge.static is not None:
                T_edge = edge.static
            else:
                assert edge.buffer is not None
                T_edge = edge.buffer.lookup(edge.buffer.span_ns()[1] if stamp_ns is None else stamp_ns)
            T = T @ (inv(T_edge) if inverted else T_edge)
        return T
