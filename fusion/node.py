"""`spinemotion node fusion`: live bend tracking on the bus.

Loads the spine model and the registration results named in the config's `fusion` section (or, when
the config names none yet, waits for `fusion/cmd/load`, which the scan protocol sends once the sweeps
are registered; a later load replaces the model being tracked), then turns the tracked vertebra's
integrated in-plane motion (`perception/l1_motion`, RegionMotion) into s with the Kalman filter and
publishes `fusion/bend` (s, ds/dt, variance) and `fusion/vertebrae` (every vertebra's pose in C) per
message. The held probe's image pose comes from `robot/state`
through the calibration chain, at the first motion message of a tracking run. Bad messages are
counted and skipped, never raised into the subscriber.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from pathlib import Path

import numpy as np

from spinemotion.config import RigConfig
from spinemotion.errors import CommandRejected, ConfigError, SpinemotionError
from spinemotion.geometry import from_quat, to_quat
from spinemotion.handover import Latest
from spinemotion.msgs import (
    BendState,
    CommandReply,
    Pose,
    Quaternion,
    RegionMotion,
    RobotState,
    TrackingModelRequest,
    Vector3,
    VertebraPose,
    VertebraPoses,
)
from spinemotion.node import NodeRuntime
from spinemotion.priority import apply_node_nice

from .kinematics import KinematicModel
from .spine_model import SpineModel, load_model
from .tracking import BendTracker, InPlaneObserver, KalmanParams

log = logging.getLogger(__name__)

MOTION_BATCH = 32  # motions kept for the worker (~1 s at 30 Hz): filter updates cost ~0.1 ms each


def pose_message(T: np.ndarray) -> Pose:
    q, t = to_quat(T)
    return Pose(
        position=Vector3(x=t[0], y=t[1], z=t[2]), orientation=Quaternion(x=q[0], y=q[1], z=q[2], w=q[3])
    )


def model_from_results(path: Path, spine: SpineModel) -> KinematicModel:
    """The fitted kinematic model stored in a `spinemotion register` results file."""
    try:
        k = json.loads(path.read_text())["kinematic_model"]
        return KinematicModel(
            direction=k["direction"],
            levels=tuple(k["levels"]),
            T_C_L0=dict(spine.T_C_L0),
            pivots={lv: np.asarray(p, float) for lv, p in k["pivots_m"].items()},
            u=np.asarray(k["u"], float),
            v=np.asarray(k["v"], float),
            theta_max=float(k["theta_max_rad"]),
            d_max=float(k["d_max_m"]),
            attenuation={lv: float(a) for lv, a in k["attenuation"].items()},
            s_max=float(k["s_max"]),
            residuals={lv: np.asarray(E, float) for lv, E in k["residuals"].items()},
        )
    except (OSError, KeyError, TypeError, ValueError) as err:
        raise ConfigError(f"{path}: not a registration results file with a kinematic_model: {err!r}") from err


def _resolve(config: RigConfig, path: Path) -> Path:
    base = config.source.parent if config.source is not None else Path.cwd()
    return path if path.is_absolute() else (base / path).resolve()


def load_tracking(config: RigConfig, model_dir: Path,
                  registration: Path) -> tuple[SpineModel, KinematicModel]:
    """The spine model and the fitted kinematic model of one registration (ConfigError naming the file)."""
    spine = load_model(_resolve(config, model_dir))
    return spine, model_from_results(_resolve(config, registration), spine)


def files_key(config: RigConfig, model_dir: Path, registration: Path) -> tuple:
    """What a load reads, as paths with their size and modification time: a load of the same
    unchanged files keeps the model loaded. A re-armed hold loads again, and a rebuilt model (with the
    caches its first motions fill) left 1-13 MB more resident each time (fusion grew 16 MB at a
    soak's one re-arm; in one process, three reloads and holds +25 MB, kept +0)."""
    key = []
    for path in (_resolve(config, model_dir) / "frames.json", _resolve(config, registration)):
        try:
            stat = path.stat()
            key.append((str(path), stat.st_size, stat.st_mtime_ns))
        except OSError:
            key.append((str(path), None, None))  # missing: load_tracking says so
    return tuple(key)


def run(config: RigConfig, name: str, stop: threading.Event) -> None:
    from spinemotion.fusion.calibration import CalibrationChain

    apply_node_nice(config, name)  # the live path's deadline: args.nice in the rig config
    settings = config.fusion
    loaded: tuple[SpineModel, KinematicModel] | None = None
    loaded_key: tuple | None = None
    if settings.track_direction in settings.registrations:
        if settings.model_dir is None:
            raise ConfigError("fusion: fusion.registrations is set but fusion.model_dir is not")
        registration = settings.registrations[settings.track_direction]
        loaded = load_tracking(config, settings.model_dir, registration)
        loaded_key = files_key(config, settings.model_dir, registration)
    chain = CalibrationChain.from_config(config.calibration)
    kalman = KalmanParams(
        process_accel=settings.process_accel, displacement_sigma=settings.displacement_sigma
    )
    state: dict = {"T_R_F": None, "tracker": None, "bad": 0, "loaded": loaded, "loaded_key": loaded_key}
    # motions are handled in this thread, not Zenoh's, in batches of the newest few: each one updates
    # the filter (and fusion/bend), only the newest of a batch is turned into vertebra poses; a slow
    # moment (the observer's table at the first motion) skips old motions instead of queueing them
    motions: Latest[tuple[int, RegionMotion]] = Latest(maxlen=MOTION_BATCH)  # (arrival ns, motion)

    def counters() -> dict[str, int]:
        return {"bad_messages": state["bad"], "motions": motions.put_count,
                "skipped_motions": motions.skipped}

    with NodeRuntime(config, name, counters=counters) as runtime:
        bus = runtime.bus
        bend_pub = bus.publisher("bend", BendState)
        poses_pub = bus.publisher("vertebrae", VertebraPoses)

        def on_state(msg: RobotState) -> None:
            q, p = msg.T_R_F.orientation, msg.T_R_F.position
            state["T_R_F"] = from_quat([q.x, q.y, q.z, q.w], [p.x, p.y, p.z])

        def on_motion(received_ns: int, msg: RegionMotion, newest: bool = True) -> None:
            if state["loaded"] is None:
                state["bad"] += 1
                log.warning("fusion: dropped perception/l1_motion %d: no registration loaded "
                            "(fusion/cmd/load)", msg.frame_counter)
                return
            spine, kin = state["loaded"]
            try:
                tracker = state["tracker"]
                if tracker is None or msg.frame_counter <= 1:
                    if state["T_R_F"] is None:
                        raise SpinemotionError("no robot/state yet: the held probe's pose is unknown")
                    observer = InPlaneObserver(spine, kin, chain.T_C_U(state["T_R_F"]))
                    tracker = state["tracker"] = BendTracker(observer, kalman)
                total = np.array([msg.total.x, msg.total.y]) if msg.valid else np.array([np.nan, np.nan])
                estimate = tracker.update(int(msg.stamp_ns), total)
            except (SpinemotionError, ValueError) as err:
                state["bad"] += 1
                log.warning("fusion: dropped perception/l1_motion %d: %s", msg.frame_counter, err)
                return
            bend_pub.put(
                BendState(
                    stamp_ns=estimate.stamp_ns,
                    direction=kin.direction,
                    s=estimate.s,
                    s_rate=estimate.s_rate,
                    variance=estimate.variance,
                    displacement=float(np.linalg.norm(total)) if np.all(np.isfinite(total)) else 0.0,
                    frame_counter=msg.frame_counter,
                )
            )
            if not newest:
                return
            poses = tracker.poses()
            poses_pub.put(
                VertebraPoses(
                    stamp_ns=estimate.stamp_ns,
                    published_ns=time.time_ns(),
                    received_ns=received_ns,
                    frame_id="C",
                    s=estimate.s,
                    direction=kin.direction,
                    vertebrae=[VertebraPose(level=lv, T_C_L=pose_message(T)) for lv, T in poses.items()],
                )
            )

        def publish_neutral() -> None:
            """The neutral model once, so that perception can label vertebra-wise from the start."""
            spine, kin = state["loaded"]
            poses_pub.put(
                VertebraPoses(
                    stamp_ns=time.time_ns(),
                    published_ns=time.time_ns(),
                    frame_id="C",
                    s=0.0,
                    direction=kin.direction,
                    vertebrae=[VertebraPose(level=lv, T_C_L=pose_message(T))
                               for lv, T in spine.T_C_L0.items()],
                )
            )

        def on_load(req: TrackingModelRequest) -> CommandReply:
            model_dir = Path(req.model_dir) if req.model_dir else settings.model_dir
            if model_dir is None or not req.registration:
                raise CommandRejected("load", "needs a registration file and a model_dir "
                                      "(or fusion.model_dir)")
            key = files_key(config, model_dir, Path(req.registration))
            kept = state["loaded"] is not None and key == state["loaded_key"]
            if not kept:
                try:
                    state["loaded"] = load_tracking(config, model_dir, Path(req.registration))
                except ConfigError as err:
                    raise CommandRejected("load", str(err)) from err
                state["loaded_key"] = key
            state["tracker"] = None  # either way the next motion starts a new track
            kin = state["loaded"][1]
            publish_neutral()
            runtime.status, runtime.message = "running", ""
            return CommandReply(stamp_ns=time.time_ns(), accepted=True, done=True,
                                reason=f"tracking {kin.direction} with {', '.join(kin.levels)}"
                                       + (" (already loaded, files unchanged)" if kept else ""))

        bus.subscriber("robot/state", RobotState, on_state)
        bus.subscriber("perception/l1_motion", RegionMotion, lambda m: motions.put((time.time_ns(), m)))
        bus.serve("load", TrackingModelRequest, CommandReply, on_load)
        if state["loaded"] is not None:
            publish_neutral()
            runtime.status = "running"
        else:
            runtime.status, runtime.message = "waiting", "no registration yet (fusion/cmd/load)"
        while not stop.is_set():  # checked at least every 0.2 s: the node stops well within 5 s
            batch = motions.take_all(0.2)
            for i, (received_ns, msg) in enumerate(batch):
                on_motion(received_ns, msg, newest=i == len(batch) - 1)
