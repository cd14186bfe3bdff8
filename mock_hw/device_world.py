"""What the device emulators (US, tracker, F/T) know of the simulated world, behind one tiny interface.

`WorldView` has two reads: the true probe state (flange pose, contact force) that the robot emulator
publishes on `sim/probe`, and the phantom state of `sim/phantom`. `BusWorld` is fed by the bus, as
in a running rig; `StaticWorld` is a plain in-process object for unit tests and benches, so an
emulator runs over its real socket or pty without Zenoh. `RigTruth` holds the true mounting
transforms of the mock rig (where the markers, the sensor and the probe sit); emulators use it to
turn the world into device readings, and only emulators and the scorer may read it.
"""

from __future__ import annotations

import threading
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Generic, Protocol, TypeVar

import numpy as np

from spinemotion.geometry import from_quat, inv, make_T

T = TypeVar("T")

if TYPE_CHECKING:
    from collections.abc import Callable

    from spinemotion.bus import Bus, LatestSubscriber
    from spinemotion.config import RigConfig


@dataclass(frozen=True)
class ProbeTruth:
    stamp_ns: int
    T_R_F: np.ndarray                       # true flange pose in the robot base
    contact_force_R: np.ndarray             # N, force of the gelatin on the probe, in R
    in_contact: bool


@dataclass(frozen=True)
class PhantomTruth:
    stamp_ns: int
    anatomy: str = "procedural"
    seed: int = 0
    direction: str = "neutral"
    fraction: float = 0.0
    time_s: float = 0.0


class WorldView(Protocol):
    def probe_state(self) -> ProbeTruth | None: ...

    def phantom_state(self) -> PhantomTruth | None: ...


def _R(columns: list[list[float]]) -> np.ndarray:
    return np.array(columns, dtype=float).T


def _probe_face_F() -> np.ndarray:
    """Centre of the probe face in F: the robot model's probe tool frame, when control is there."""
    try:
        from spinemotion.control.kinematics.model import default_T_F_probe

        return default_T_F_probe()[:3, 3].copy()
    except ImportError:
        return np.array([0.0, 0.0, 0.20])


def image_frame_in_flange(width_m: float) -> np.ndarray:
    """T_F_U of a linear probe `width_m` wide on the probe face: x_U along x_F, depth along z_F."""
    face = _probe_face_F()
    return make_T(_R([[1, 0, 0], [0, 0, 1], [0, -1, 0]]), face + np.array([-width_m / 2, 0.0, 0.0]))


@dataclass
class RigTruth:
    """True geometry of the mock rig (metres). Defaults: the tracker 1.4 m in front of the robot, 0.35 m up,
    looking along +y_R; the phantom prone on the table, posterior side up (+z_R), superior along +y_R;
    the probe along the flange z axis, its face where the robot model puts it (0.20 m)."""

    T_O_R: np.ndarray = field(default_factory=lambda: inv(make_T(
        _R([[1, 0, 0], [0, 0, -1], [0, 1, 0]]), [0.55, -1.4, 0.35])))
    T_R_P: np.ndarray = field(default_factory=lambda: make_T(   # axes as mock_hw.phantom places it
        np.array([[0.0, -1.0, 0.0], [0.0, 0.0, 1.0], [-1.0, 0.0, 0.0]]), [0.6, -0.11, 0.06]))
    T_F_Mp: np.ndarray = field(default_factory=lambda: make_T(t=[0.0, 0.06, 0.08]))   # probe marker
    T_P_Mr: np.ndarray = field(default_factory=lambda: make_T(t=[-0.02, 0.0, -0.12]))  # reference marker
    T_F_S: np.ndarray = field(default_factory=lambda: make_T(t=[0.0, 0.0, 0.01]))     # F/T sensor
    probe_face_F: np.ndarray = field(default_factory=lambda: _probe_face_F())
    # Image frame U: origin at the top-left pixel of a 48 mm wide image, x along x_F, depth along z_F.
    T_F_U: np.ndarray = field(default_factory=lambda: image_frame_in_flange(0.048))

    def T_O_probe_marker(self, T_R_F: np.ndarray) -> np.ndarray:
        return self.T_O_R @ T_R_F @ self.T_F_Mp

    def T_O_reference_marker(self) -> np.ndarray:
        return self.T_O_R @ self.T_R_P @ self.T_P_Mr


class StaticWorld:
    """An in-process world: tests and benches set the probe and phantom states directly."""

    def __init__(self, probe: ProbeTruth | None = None, phantom: PhantomTruth | None = None) -> None:
        self._lock = threading.Lock()
        self._probe = probe
        self._phantom = phantom

    def set_probe(self, probe: ProbeTruth | None) -> None:
        with self._lock:
            self._probe = probe

    def set_phantom(self, phantom: PhantomTruth | None) -> None:
        with self._lock:
            self._phantom = phantom

    def probe_state(self) -> ProbeTruth | None:
        with self._lock:
            return self._probe

    def phantom_state(self) -> PhantomTruth | None:
        with self._lock:
            return self._phantom


def resting_probe(truth: RigTruth, force_N: float = 5.0, stamp_ns: int = 0,
                  face_R: tuple[float, float, float] = (0.6, 0.0, 0.15)) -> ProbeTruth:
    """The probe standing on the phantom's back at `face_R`, pressing with `force_N` (benches, tests)."""
    down = np.diag([1.0, -1.0, -1.0])  # flange z pointing down, -z_R
    T_R_F = make_T(down, np.asarray(face_R) - down @ truth.probe_face_F)
    return ProbeTruth(stamp_ns, T_R_F, np.array([0.0, 0.0, force_N]), force_N > 0)


def probe_truth_of(msg) -> ProbeTruth:
    """A `sim/probe` message (SimProbeState) as a ProbeTruth; an all-zero quaternion is no rotation."""
    p, q = msg.T_R_F.position, msg.T_R_F.orientation
    quat = [q.x, q.y, q.z, q.w] if (q.x, q.y, q.z, q.w) != (0, 0, 0, 0) else [0, 0, 0, 1]
    f = msg.contact_force
    return ProbeTruth(int(msg.stamp_ns), from_quat(quat, [p.x, p.y, p.z]), np.array([f.x, f.y, f.z]),
                      bool(msg.in_contact))


class BusWorld:
    """The world as the robot and phantom emulators publish it on `sim/probe` and `sim/phantom`.

    Only the newest of each is kept, and decoded when it is first read (`Bus.latest_subscriber`):
    `sim/probe` comes at 200 Hz and the US and tracker emulators read it at their frame rates
    (30, 50 Hz), so decoding every one (a scipy rotation each) was wasted work, and so was a Python
    callback for each. Until the next message arrives, every read returns the same ProbeTruth object
    (the F/T emulator keys its cache on that).
    """

    def __init__(self, bus: Bus) -> None:
        from spinemotion.msgs import SimPhantomState, SimProbeState

        self._probe = _NewestConverted(bus.latest_subscriber("sim/probe", SimProbeState), probe_truth_of)
        self._phantom = _NewestConverted(bus.latest_subscriber("sim/phantom", SimPhantomState),
                                         phantom_truth_of)

    def probe_state(self) -> ProbeTruth | None:
        return self._probe.value()

    def phantom_state(self) -> PhantomTruth | None:
        return self._phantom.value()


class _NewestConverted(Generic[T]):
    """A latest-only subscription's message, converted once per message: the same object until a
    newer message arrives."""

    def __init__(self, sub: LatestSubscriber, convert: Callable[[Any], T]) -> None:
        self._sub, self._convert = sub, convert
        self._msg: object | None = None
        self._value: T | None = None

    def value(self) -> T | None:
        msg = self._sub.latest()
        if msg is not None and msg is not self._msg:
            self._msg, self._value = msg, self._convert(msg)
        return self._value


def phantom_truth_of(msg) -> PhantomTruth:
    """A `sim/phantom` message as the emulators' PhantomTruth."""
    return PhantomTruth(int(msg.stamp_ns), msg.anatomy, int(msg.seed), msg.direction, float(msg.fraction),
                        float(msg.time_s))


def truth_for(config: RigConfig) -> RigTruth:
    """The mock rig's truth for a config: the phantom placed where `mock_hw.phantom` places it."""
    truth = RigTruth()
    try:
        from spinemotion.mock_hw.phantom import Phantom, make_anatomy

        phantom = Phantom(make_anatomy(config.phantom.anatomy, config.phantom.seed), seed=config.phantom.seed)
        truth.T_R_P = phantom.T_R_P
    except ImportError:  # the physics is optional for the device emulators
        pass
    return truth
