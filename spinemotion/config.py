"""Rig configuration: pydantic models with the mock rig as the defaults in code; YAML only overrides.

`load_config(path)` reads a YAML file from `configs/` (or anywhere) and validates it; any problem
raises ConfigError naming the file, the line, the field and what was expected, so that an operator
editing `configs/lab.yaml` sees exactly what to fix. Lengths are metres, angles radians, forces
newtons, times seconds, as everywhere else in the code.
"""

from __future__ import annotations

import reprlib
from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator

from spinemotion.errors import ConfigError

BEND_DIRECTIONS = ("left_lateral", "right_lateral", "flexion")
MAX_CONFIG_BYTES = 1 << 20   # a rig config is a few kB; anything this large is not one
MAX_PROBLEMS = 20            # validation problems listed in one error (the rest are counted)
_repr = reprlib.Repr()  # bounded reprs of bad values in error messages
_repr.maxstring, _repr.maxother, _repr.maxlist, _repr.maxdict, _repr.maxlevel = 80, 80, 6, 6, 3
_short = _repr.repr


class Section(BaseModel):
    """Base of every config section: unknown keys are errors (a typo must not pass silently), and so
    are `.nan` and `.inf` (a limit of .inf would switch a safety check off)."""

    model_config = ConfigDict(extra="forbid", frozen=False, validate_assignment=True, allow_inf_nan=False)


class ZenohSettings(Section):
    """How a node joins the bus. Default: peer mode on loopback, multicast scouting off.

    The first process of a rig binds `hub`; every later one listens on an ephemeral loopback port and
    connects to the hub, and Zenoh's gossip links the peers directly. `config_file` (a full Zenoh
    JSON5 config such as configs/zenoh-remote.json5, with TLS and access control) replaces all of this.
    """

    config_file: Path | None = None
    overrides: dict[str, Any] = Field(default_factory=dict)  # Zenoh config paths → values, applied last
    mode: Literal["peer", "client"] = "peer"
    hub: str = "tcp/127.0.0.1:7447"
    connect: list[str] = Field(default_factory=list)
    multicast_scouting: bool = False

    @field_validator("hub")
    @classmethod
    def _endpoint(cls, value: str) -> str:
        if "/" not in value or not value.split("/", 1)[0]:
            raise ValueError(f"expected a Zenoh endpoint like tcp/127.0.0.1:7447, got {value!r}")
        return value


class NodeSpec(Section):
    """One process of the node graph."""

    name: str
    restart: Literal["never", "on-failure"] = "never"
    args: dict[str, Any] = Field(default_factory=dict)


class RobotConfig(Section):
    """KUKA LBR iiwa 14 over FRI (UDP) and the Sunrise application's TCP channel."""

    controller_host: str = "127.0.0.1"        # the KUKA controller (KONI interface on a rig)
    fri_port: int = Field(30200, ge=1, le=65535)  # the UDP port this PC binds for FRI
    sunrise_port: int = Field(30001, ge=1, le=65535)
    send_period_s: float = Field(0.001, ge=0.001, le=0.1)
    state_decimation: int = Field(10, ge=1)   # publish every n-th state on robot/state
    realtime_priority: int = Field(0, ge=0, le=99)  # SCHED_FIFO priority when allowed; 0 = off
    cpu_affinity: list[int] = Field(default_factory=list)
    client_host: str = "127.0.0.1"            # this PC's address towards the controller (FRI binds it)
    control_mode: Literal["position", "joint_imp", "cart_imp"] = "position"
    joint_stiffness: tuple[float, ...] = (1000.0,) * 7   # Nm/rad, joint_imp only
    joint_damping: tuple[float, ...] = (0.7,) * 7        # damping ratio, joint_imp only
    tool_xyz: tuple[float, float, float] = (0.0, 0.0, 0.20)  # probe face in the flange frame, m
    tool_rpy: tuple[float, float, float] = (0.0, 0.0, 0.0)   # its orientation, rad (x-y-z fixed axes)
    sunrise_timeout_s: float = Field(5.0, gt=0)


class UsConfig(Section):
    """Ultrasound frame grabber: `url` is `device:N`, an http(s)/rtsp stream, or `igtl://host:port`."""

    url: str = "http://127.0.0.1:8090/stream.mjpg"
    roi: tuple[int, int, int, int] | None = None   # x, y, width, height of the B-mode area, pixels
    spacing: tuple[float, float] = (0.15e-3, 0.25e-3)  # m per pixel along columns, along depth
    expected_rate_hz: float = Field(30.0, gt=0)
    latency_s: float = 0.0                     # calibrated grabber latency, subtracted from stamps


class TrackerTool(Section):
    name: str
    port_handle: str | None = None             # fixed handle, or None to take them in PHSR order
    rom_file: Path | None = None               # passive tool definition, loaded with PVWR


class TrackerConfig(Section):
    """NDI Polaris/Vega Combined API: a serial device path or `socket://host:8765`."""

    url: str = "socket://127.0.0.1:8765"
    baud: int = 115200                         # after COMM; the start-up is always 9600 8N1
    rate_hz: float = Field(50.0, gt=0)
    tools: list[TrackerTool] = Field(
        default_factory=lambda: [TrackerTool(name="probe"), TrackerTool(name="reference")]
    )


class FtConfig(Section):
    """CAN force/torque sensor through python-can."""

    interface: str = "socketcand"
    channel: str = "can0"
    host: str = "127.0.0.1"                    # socketcand only
    port: int = 29536                          # socketcand only
    node_id: int = Field(1, ge=1, le=127)
    counts_per_newton: float = 1000.0
    counts_per_newton_metre: float = 20000.0
    rate_hz: float = Field(1000.0, gt=0, le=1000)  # sample rate: the sensor's PDO event timer, whole ms

    @field_validator("interface")
    @classmethod
    def _no_multicast(cls, value: str) -> str:
        if value == "udp_multicast":
            raise ValueError("udp_multicast is not allowed: the rig uses loopback unicast only")
        return value


class CalibrationConfig(Section):
    """Calibration files (JSON with a 4x4 `T` in metres); missing files fall back to the mock's values."""

    T_F_U: Path | None = None                  # probe calibration: image frame U in the flange frame F
    T_O_R: Path | None = None                  # hand-eye: robot base R in the tracker frame O
    T_C_O: Path | None = None                  # CBCT volume C relative to the tracker O (device intrinsic)
    frame_latency_s: float = 0.0               # grabber latency relative to the robot


class PhantomConfig(Section):
    """The emulated phantom (mock rig only)."""

    anatomy: str = "procedural"                # or a folder of L*.ply/stl/obj meshes in mm
    seed: int = 0
    max_lateral_deg: float = 20.0
    max_flexion_deg: float = 15.0


class ScanConfig(Section):
    directions: list[str] = Field(default_factory=lambda: list(BEND_DIRECTIONS))
    sweep_speed: float = Field(0.01, gt=0, le=0.05)          # m/s
    contact_force: float = Field(5.0, gt=0, le=20.0)         # N
    approach_height: float = Field(0.03, gt=0)               # m above the surface before contact
    unattended: bool = True                                  # mock: the emulator bends the phantom
    sweep_acceleration: float = Field(0.05, gt=0, le=1.0)    # m/s^2 along the line (Ruckig)
    sweep_jerk: float = Field(0.5, gt=0, le=50.0)            # m/s^3
    retract_height: float = Field(0.03, gt=0, le=0.2)        # m lifted along the probe axis after a sweep
    force_damping: float = Field(200.0, gt=0)                # N s/m: admittance B (control/force.py)
    force_mass: float = Field(2.0, ge=0)                     # kg: admittance M
    force_source: Literal["estimate", "ft"] = "estimate"     # robot torque estimate or the CAN sensor
    model: Path | None = None                                # neutral CBCT spine model (cbct-model folder)
    sweep_margin: float = Field(0.015, ge=0)                 # m beyond the top and bottom level centres
    surface_cover: float = Field(0.015, ge=0)                # m of soft tissue expected over the bone
    bend_duration_s: float = Field(3.0, ge=0)                # mock: time the emulator takes to bend
    tracking_duration_s: float = Field(10.0, ge=0)           # live-tracking hold; 0 = until confirmed
    out_dir: Path = Path("runs/scan")                        # protocol results (one folder per run)

    @field_validator("directions")
    @classmethod
    def _directions(cls, value: list[str]) -> list[str]:
        bad = [d for d in value if d not in BEND_DIRECTIONS]
        if bad:
            raise ValueError(f"unknown bend direction(s) {bad}; expected some of {list(BEND_DIRECTIONS)}")
        return value


class SafetyLimits(Section):
    """Limits the safety supervisor enforces; every trip is reported with the limit's name."""

    max_contact_force: float = Field(15.0, gt=0)             # N: stop and retract above this
    workspace_min: tuple[float, float, float] = (0.2, -0.5, 0.0)   # m, probe in R
    workspace_max: tuple[float, float, float] = (0.9, 0.5, 0.8)
    joint_limit_margin: float = Field(0.05, ge=0)            # rad kept from each position limit
    velocity_scale: float = Field(0.5, gt=0, le=1.0)         # of the iiwa's joint velocity limits
    max_cartesian_speed: float = Field(0.1, gt=0)            # m/s of the probe during sweeps and holds
    max_free_space_speed: float = Field(0.5, gt=0)           # m/s of the probe in other motions (move_to)
    max_joint_step: float = Field(0.002, gt=0)               # rad per FRI cycle
    max_tracking_error: float = Field(0.05, gt=0)            # rad between command and measurement
    min_fri_quality: Literal["FAIR", "GOOD", "EXCELLENT"] = "GOOD"
    fri_timeout_s: float = Field(0.1, gt=0)                  # silence that counts as a lost link


class PerceptionConfig(Section):
    """Bone segmentation, compounding and L1 flow tracking (the perception node).

    Model paths of None use the models committed in perception/models/. `raft_model` may name any
    RAFT ONNX with the same inputs and output (see perception/models/raft/MODEL_CARD.md).
    """

    segmenter: Literal["unet", "classical"] = "unet"
    unet_model: Path | None = None
    bone_threshold: float = Field(0.5, gt=0, lt=1)
    flow: Literal["raft", "dis"] = "dis"       # measured better than the committed RAFT (its model card)
    dis_preset: Literal["medium", "fast", "ultrafast"] = "medium"  # OpenCV DIS: medium is the baseline
    # overrides the preset's patch stride (None: the preset's own, medium 3); the mock rig sets 4.
    # Every preset's patches are 8 px, and a stride beyond that would leave pixels out
    dis_patch_stride: int | None = Field(None, ge=1, le=8)
    raft_model: Path | None = None
    track_level: str = "L1"                    # the vertebra the probe holds during live tracking
    track_segment_every: int = Field(3, ge=1)  # live tracking: U-Net every k-th frame, flow moves the mask
    # live tracking: frames held for the worker. A stall of fewer frame periods loses no frame (the 2-core
    # VM stalls the node for 0.1-0.26 s now and then: a hold of 2 lost 44 frames in a 30-minute soak, a
    # hold of 8 one frame at a 262 ms stall); a worker slower than the frames for good runs at most this
    # many behind (15: 0.5 s at 30 Hz) and skips the oldest, counted
    live_backlog_frames: int = Field(15, ge=1, le=90)
    voxel_size: float = Field(0.5e-3, gt=0)    # m, compounded volume
    compounding: Literal["mean", "max"] = "max"
    fill_holes: bool = True
    outlier_neighbours: int = Field(8, ge=1)   # statistical outlier removal: k nearest points
    outlier_std: float = Field(2.5, gt=0)      # drop points farther than mean + n std
    threads: int = Field(1, ge=1, le=16)       # ONNX Runtime intra-op and OpenCV threads
    output_dir: Path = Path("runs/perception")  # compounded sweeps (PLY, NRRD) land here
    sweep_max_frames: int = Field(3000, ge=10)  # frames kept for one sweep (bounded memory)


class FusionConfig(Section):
    """Registration results and live bend tracking (the fusion node); lengths m, angles rad."""

    model_dir: Path | None = None              # spine model folder from `spinemotion cbct-model`
    registrations: dict[str, Path] = Field(default_factory=dict)   # direction -> `spinemotion register` JSON
    track_direction: str = "left_lateral"      # the bend followed during live tracking
    process_accel: float = Field(0.2, gt=0)    # Kalman: variance of the white-noise acceleration of s
    displacement_sigma: float = Field(0.3e-3, gt=0)   # Kalman: noise of the tracked displacement, m
    manual_offsets: dict[str, list[float]] = Field(default_factory=dict)  # operator's driver offsets


class RigConfig(Section):
    """A whole rig: which nodes run, where each device is, calibration, scan and safety."""

    rig: str = "mock"
    zenoh: ZenohSettings = Field(default_factory=ZenohSettings)
    nodes: list[NodeSpec] = Field(default_factory=list)
    robot: RobotConfig = Field(default_factory=RobotConfig)
    us: UsConfig = Field(default_factory=UsConfig)
    tracker: TrackerConfig = Field(default_factory=TrackerConfig)
    ft: FtConfig = Field(default_factory=FtConfig)
    calibration: CalibrationConfig = Field(default_factory=CalibrationConfig)
    phantom: PhantomConfig = Field(default_factory=PhantomConfig)
    scan: ScanConfig = Field(default_factory=ScanConfig)
    safety: SafetyLimits = Field(default_factory=SafetyLimits)
    perception: PerceptionConfig = Field(default_factory=PerceptionConfig)
    fusion: FusionConfig = Field(default_factory=FusionConfig)
    source: Path | None = Field(None, exclude=True)          # the file it was read from

    @field_validator("rig")
    @classmethod
    def _rig_name(cls, value: str) -> str:
        from spinemotion.keys import check_chunk

        check_chunk(value, "rig")
        return value

    def node(self, name: str) -> NodeSpec:
        for spec in self.nodes:
            if spec.name == name:
                return spec
        raise ConfigError(f"{self.source or 'config'}: no node named {name!r} in `nodes`")


def load_config(path: str | Path | None = None) -> RigConfig:
    """Reads and validates a rig config; `None` gives the mock rig's defaults."""
    if path is None:
        return RigConfig()
    path = Path(path)
    try:
        raw = path.read_bytes()
    except OSError as err:
        raise ConfigError(f"{path}: cannot read config: {err.strerror or err}") from err
    if len(raw) > MAX_CONFIG_BYTES:
        raise ConfigError(f"{path}: {len(raw)} bytes is larger than any rig config ({MAX_CONFIG_BYTES})")
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as err:
        bad = raw[err.start:err.start + 1]
        raise ConfigError(f"{path}: not UTF-8 text (byte {err.start} is {bad!r})") from err
    try:
        data = yaml.load(text, Loader=_NoAliasLoader)
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        where = f"{path}:{mark.line + 1}" if mark is not None else str(path)
        raise ConfigError(f"{where}: not valid YAML: {getattr(err, 'problem', err)}") from err
    except RecursionError as err:
        raise ConfigError(f"{path}: YAML nested too deeply") from err
    if data is None:
        data = {}
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: expected a mapping of sections at the top, got {type(data).__name__}")
    try:
        config = RigConfig.model_validate(data)
    except ValidationError as err:
        raise ConfigError(_describe(err, path, text)) from err
    config.source = path
    _resolve_paths(config, path.parent)
    return config


class _NoAliasLoader(yaml.SafeLoader):
    """YAML without aliases: a few hundred bytes of nested aliases expand to billions of items
    ("billion laughs"), and a rig config has no need of them (anchors alone are harmless)."""

    def compose_node(self, parent: yaml.Node | None, index: object) -> yaml.Node | None:
        if self.check_event(yaml.AliasEvent):
            event = self.peek_event()
            raise yaml.composer.ComposerError(None, None, f"alias *{event.anchor} is not allowed in a rig "
                                              "config (write the value out)", event.start_mark)
        return super().compose_node(parent, index)


def _resolve_paths(config: RigConfig, base: Path) -> None:
    """Relative file paths in a config are relative to the config file's folder."""
    for section_name in ("calibration", "zenoh", "perception"):
        section = getattr(config, section_name)
        for name, value in section:
            if not isinstance(value, Path):
                continue
            if "\0" in str(value):
                raise ConfigError(f"{config.source}: {section_name}.{name}: path {_short(str(value))} "
                                  "contains a NUL byte")
            if not value.is_absolute():
                setattr(section, name, (base / value).resolve())


def _describe(err: ValidationError, path: Path, text: str) -> str:
    lines = [f"{path}: invalid config ({err.error_count()} problem(s)):"]
    problems = err.errors()
    try:
        root = yaml.compose(text, Loader=yaml.SafeLoader)  # once: composing is the slow part
    except yaml.YAMLError:
        root = None
    for problem in problems[:MAX_PROBLEMS]:
        loc = [str(p) for p in problem["loc"]]
        line = _line_of(root, problem["loc"])
        where = f"{path}:{line}" if line else str(path)
        got = problem.get("input")
        got_text = "" if problem["type"] == "missing" else f" (got {_short(got)})"
        msg = problem["msg"] if len(problem["msg"]) <= 300 else problem["msg"][:300] + "..."
        lines.append(f"  {where}: {'.'.join(loc)}: {msg}{got_text}")
    if len(problems) > MAX_PROBLEMS:
        lines.append(f"  ... and {len(problems) - MAX_PROBLEMS} more")
    return "\n".join(lines)


def _line_of(node: yaml.Node | None, loc: tuple[Any, ...]) -> int | None:
    """The 1-based line of a field in the composed YAML, or of its nearest existing parent."""
    best = None
    for key in loc:
        if isinstance(node, yaml.MappingNode):
            for key_node, value_node in node.value:
                if key_node.value == str(key):
                    best, node = key_node.start_mark.line + 1, value_node
                    break
            else:
                return best
        elif isinstance(node, yaml.SequenceNode) and isinstance(key, int) and key < len(node.value):
            node = node.value[key]
            best = node.start_mark.line + 1
        else:
            return best
    return best


def dump_config(config: RigConfig) -> str:
    """The config as YAML, as it was actually used (written beside every result)."""
    return yaml.safe_dump(config.model_dump(mode="json"), sort_keys=False)
