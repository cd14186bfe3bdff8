"""The perception pipeline of one rig, free of the bus: frames and robot poses in; bone masks,
compounded sweeps and the tracked vertebra's motion out. The node (`node.py`) feeds it from Zenoh;
tests and benches call it directly.

Per frame: segment (U-Net or classical), label vertebra-wise from the frame's pose and the CBCT
model's levels (when fusion has published them), keep the frame for the sweep being recorded, and,
while tracking, integrate the flow of the tracked vertebra's bone region.
"""

from __future__ import annotations

import json
import time
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from spinemotion.config import CalibrationConfig, PerceptionConfig
from spinemotion.errors import ConfigError, ProtocolError
from spinemotion.geometry import PoseBuffer, is_rigid
from spinemotion.perception.compounding import (
    CalibrationChain,
    LabelledCloud,
    compound,
    compound_volume,
    write_nrrd,
    write_ply,
)
from spinemotion.perception.flow import DisplacementTracker, TrackStep, get_flow
from spinemotion.perception.segmentation import VertebraLabeller, get_segmenter, unlabelled

MAX_RIG_DISTANCE_M = 10.0  # no two frames of a rig are farther apart; a larger translation is in mm
POSE_TOLERANCE_NS = int(20e6)  # a frame's pose: interpolated, or held at most this far past the last state
# Vertebra labels only need the frame's pose to a few mm (levels are centimetres apart), and a frame
# processed as soon as it arrives is often newer than the last robot state (20 Hz on the mock rig):
# labels may hold the last pose this long (the probe moves <= 2.5 mm in it at the sweep's 10 mm/s).
LABEL_POSE_TOLERANCE_NS = int(250e6)
TRACK_HISTORY_FRAMES = 256  # a background segmentation older than this many frames is stale


def load_transform(path: Path | None, what: str) -> np.ndarray:
    """A 4x4 rigid transform (metres) from a calibration JSON `{"T": [[...]]}`; identity for None."""
    if path is None:
        return np.eye(4)
    try:
        T = np.array(json.loads(Path(path).read_text())["T"], dtype=float)
    except (OSError, ValueError, KeyError, TypeError, OverflowError, RecursionError) as err:
        raise ConfigError(
            f"{path}: cannot read {what} (expected JSON with a 4x4 'T' in metres): {err}"
        ) from err
    if T.shape != (4, 4) or not is_rigid(T, tol=1e-4):
        raise ConfigError(f"{path}: {what} is not a rigid 4x4 transform")
    if np.linalg.norm(T[:3, 3]) > MAX_RIG_DISTANCE_M:
        raise ConfigError(f"{path}: {what} translates more than {MAX_RIG_DISTANCE_M:g} m: millimetres?")
    return T


def chain_from_config(cal: CalibrationConfig) -> CalibrationChain:
    return CalibrationChain(
        T_C_O=load_transform(cal.T_C_O, "T_C_O"),
        T_O_R=load_transform(cal.T_O_R, "T_O_R"),
        T_F_U=load_transform(cal.T_F_U, "T_F_U"),
        latency_s=cal.frame_latency_s,
    )


@dataclass
class FrameResult:
    labels: np.ndarray  # uint8 label image (0, k, 255)
    method: str
    latency_s: float
    T_C_U: np.ndarray | None  # None when no robot pose covers the frame
    motion: TrackStep | None = None
    segment_later: bool = False  # tracking with `segment_in_background`: segment this frame off the path


@dataclass
class Sweep:
    """The frames of one sweep; their poses are looked up when it is compounded (`stamps`), when the
    robot states after each frame have arrived too, so every frame is interpolated, none held."""

    images: list[np.ndarray] = field(default_factory=list)
    labels: list[np.ndarray] = field(default_factory=list)
    stamps: list[int] = field(default_factory=list)
    spacing_m: tuple[float, float] | None = None
    dropped: int = 0
    closed: bool = False  # the sweep has ended: frames processed from now on are not its own


class PerceptionPipeline:
    def __init__(self, config: PerceptionConfig, chain: CalibrationChain) -> None:
        self.config = config
        self.chain = chain
        self.segmenter = get_segmenter(config)
        self.flange = PoseBuffer(max_samples=20000, max_extrapolation_ns=POSE_TOLERANCE_NS)
        self._label_poses = PoseBuffer(max_samples=64, max_extrapolation_ns=LABEL_POSE_TOLERANCE_NS)
        self.labeller: VertebraLabeller | None = None
        self.levels: tuple[str, ...] = ()
        self.sweep: Sweep | None = None
        self.tracker: DisplacementTracker | None = None
        self._track_pending = False
        self._flow = None
        self._seg_labels: np.ndarray | None = None  # tracking: the last segmented frame's labels,
        self._carry_px = np.zeros(2)               # and the tracked motion since it (px)
        self._since_seg = 0
        self._totals_px: dict[int, np.ndarray] = {}  # tracking: total motion at each recent frame
        # Set by a caller that segments the frames `process` marks `segment_later` in another thread
        # and hands the masks back through `adopt_segmentation` (the perception node does): the
        # tracked motion then never waits for the U-Net.
        self.segment_in_background = False
        self.counters = {
            "frames": 0,
            "bad_frames": 0,
            "no_pose": 0,
            "sweep_frames": 0,
            "track_steps": 0,
            "track_invalid": 0,
            "track_reanchors": 0,
            "stale_poses": 0,
            "segmentations_adopted": 0,
            "segmentations_stale": 0,
        }

    # --- inputs -------------------------------------------------------------------------------
    def add_flange_pose(self, stamp_ns: int, T_R_F: np.ndarray) -> None:
        try:
            self.flange.add(stamp_ns, T_R_F)
            self._label_poses.add(stamp_ns, T_R_F)
        except ValueError:  # an older sample than the last one (reordered on the bus): skip it
            self.counters["stale_poses"] += 1

    def set_model(self, T_C_L: dict[str, np.ndarray]) -> None:
        """The CBCT model's vertebra poses (top to bottom), from fusion: enables vertebra labels."""
        self.levels = tuple(T_C_L)
        self.labeller = VertebraLabeller.from_poses(T_C_L) if T_C_L else None

    def frame_pose(self, stamp_ns: int, buffer: PoseBuffer | None = None) -> np.ndarray | None:
        try:
            shift = round(self.chain.latency_s * 1e9)
            return self.chain.T_C_U((buffer or self.flange).lookup(int(stamp_ns) - shift))
        except LookupError:
            return None

    def process(self, image: np.ndarray, spacing_m: tuple[float, float], stamp_ns: int) -> FrameResult:
        """Segments, labels and (when active) records and tracks one frame; ProtocolError for bad input."""
        self.counters["frames"] += 1
        start = time.perf_counter()
        T_C_U = self.frame_pose(stamp_ns)
        labels, method = self._carried_labels(image), f"{self.segmenter.method}+flow"
        segment_later = False
        if labels is not None and self._since_seg >= self.config.track_segment_every:
            segment_later, self._since_seg = True, 0  # background only: the due frame is requested
        if labels is None:
            labels, method = self._segment(image, spacing_m, stamp_ns, T_C_U), self.segmenter.method
        motion = self._track(image, labels, spacing_m, stamp_ns)
        if method == self.segmenter.method and self.tracker is not None:  # motion from this frame on
            self._seg_labels, self._carry_px, self._since_seg = labels, np.zeros(2), 0
        self._record(image, labels, stamp_ns, spacing_m)
        return FrameResult(labels, method, time.perf_counter() - start, T_C_U, motion, segment_later)

    def _segment(self, image, spacing_m, stamp_ns: int, T_C_U: np.ndarray | None) -> np.ndarray:
        """Bone mask of the frame, labelled vertebra-wise when the model and the frame's pose are known."""
        try:
            seg = self.segmenter.segment(image, spacing_m)
        except ProtocolError:
            self.counters["bad_frames"] += 1
            raise
        return self._labelled(seg.mask, spacing_m, stamp_ns, T_C_U)

    def _labelled(self, mask, spacing_m, stamp_ns: int, T_C_U: np.ndarray | None) -> np.ndarray:
        T_label = T_C_U if T_C_U is not None else self.frame_pose(stamp_ns, self._label_poses)
        if T_label is None:
            self.counters["no_pose"] += 1
        if self.labeller is not None and T_label is not None:
            return self.labeller.label_mask(mask, T_label, spacing_m)
        return unlabelled(mask)

    def adopt_segmentation(self, mask: np.ndarray, spacing_m, stamp_ns: int) -> bool:
        """A bone mask segmented off the path for the tracked frame `stamp_ns` (`segment_later`):
        labelled, moved by the motion tracked since that frame, it replaces the carried labels.
        False (counted stale) when tracking restarted or stopped meanwhile."""
        total_then = self._totals_px.get(int(stamp_ns))
        if self.tracker is None or total_then is None:
            self.counters["segmentations_stale"] += 1
            return False
        labels = self._labelled(mask, spacing_m, stamp_ns, self.frame_pose(stamp_ns))
        latest = next(reversed(self._totals_px.values()))  # frames are tracked in stamp order
        self._seg_labels, self._carry_px = labels, latest - total_then
        self.counters["segmentations_adopted"] += 1
        return True

    def _carried_labels(self, image: np.ndarray) -> np.ndarray | None:
        """While tracking, between segmented frames (`track_segment_every`): the last segmented labels
        moved by the tracked motion since. The bone moves a pixel or two per frame and the tracked
        region is widened by a band, so the carried mask selects the same bone; the U-Net, the most
        costly step, then runs on every k-th frame only. None when this frame must be segmented."""
        every = self.config.track_segment_every
        if self.tracker is None or self._seg_labels is None:
            return None
        if self._since_seg + 1 >= every and not self.segment_in_background:
            return None
        if self._seg_labels.shape != image.shape:
            return None
        self._since_seg += 1
        dx, dy = np.round(self._carry_px)
        if dx == 0 and dy == 0:
            return self._seg_labels
        shift = np.float32([[1, 0, dx], [0, 1, dy]])
        return cv2.warpAffine(self._seg_labels, shift, image.shape[::-1], flags=cv2.INTER_NEAREST)

    # --- sweeps -------------------------------------------------------------------------------
    def start_sweep(self) -> None:
        self.sweep = Sweep()

    def _record(self, image, labels, stamp_ns: int, spacing_m) -> None:
        sweep = self.sweep
        if sweep is None or sweep.closed:
            return
        if len(sweep.images) >= self.config.sweep_max_frames:
            sweep.dropped += 1
            return
        sweep.images.append(image)
        sweep.labels.append(labels)
        sweep.stamps.append(int(stamp_ns))
        sweep.spacing_m = spacing_m
        self.counters["sweep_frames"] += 1

    def close_sweep(self) -> None:
        """Ends the sweep's recording; `stop_sweep` compounds it (a caller may finish earlier frames
        between the two)."""
        if self.sweep is not None:
            self.sweep.closed = True

    def stop_sweep(
        self, name: str = "sweep", out_dir: Path | None = None
    ) -> tuple[LabelledCloud, dict[str, Path]]:
        """Compounds the recorded sweep; writes `<name>.ply` (labelled cloud) and `<name>.nrrd`."""
        sweep, self.sweep = self.sweep, None
        found = [(self.frame_pose(t), k) for k, t in enumerate(sweep.stamps)] if sweep is not None else []
        posed = [(T, k) for T, k in found if T is not None]
        self.counters["no_pose"] += len(found) - len(posed)
        if not posed:
            raise ConfigError("no sweep frames with a robot pose were recorded (was a sweep started?)")
        c = self.config
        poses = np.array([T for T, _ in posed])
        labels = np.array([sweep.labels[k] for _, k in posed])
        cloud = compound(None, labels, poses, sweep.spacing_m, c.outlier_neighbours, c.outlier_std)
        out_dir = Path(out_dir or c.output_dir)
        paths = {"cloud": write_ply(cloud, out_dir / f"{name}.ply")}
        masks = (labels > 0).astype(np.uint8) * 255
        volume = compound_volume(masks, poses, sweep.spacing_m, c.voxel_size, c.compounding, c.fill_holes)
        paths["volume"] = write_nrrd(volume, out_dir / f"{name}.nrrd")
        return cloud, paths

    # --- tracking -----------------------------------------------------------------------------
    def start_tracking(self) -> None:
        """Tracking starts at the next frame (which brings the spacing); the total restarts at zero."""
        self.tracker = None
        self._track_pending = True

    def stop_tracking(self) -> np.ndarray | None:
        tracker, self.tracker, self._track_pending = self.tracker, None, False
        self._seg_labels = None
        self._totals_px.clear()
        return None if tracker is None else tracker.total_m

    def tracked_index(self) -> int | None:
        """1-based index of the tracked level, when the model's levels are known."""
        level = self.config.track_level
        return self.levels.index(level) + 1 if level in self.levels else None

    def _track(self, image, labels, spacing_m, stamp_ns) -> TrackStep | None:
        if self._track_pending:
            if self._flow is None:
                self._flow = get_flow(self.config)
            self.tracker = DisplacementTracker(self._flow, spacing_m)
            self._track_pending = False
            self._totals_px.clear()
        if self.tracker is None:
            return None
        k = self.tracked_index()
        # with labels, the tracked vertebra's bone only; without, all bone (the probe sits on it)
        region = labels == k if k is not None else labels > 0
        step = self.tracker.update(image, region, stamp_ns)
        if step is not None:
            self.counters["track_steps"] += 1
            self.counters["track_invalid"] += int(not step.valid)
            self.counters["track_reanchors"] += int(step.anchored)
            self._carry_px += step.step_m / np.asarray(spacing_m, dtype=float)
        total_px = self.tracker.total_m / np.asarray(spacing_m, dtype=float)
        self._totals_px[int(stamp_ns)] = total_px
        if len(self._totals_px) > TRACK_HISTORY_FRAMES:
            del self._totals_px[next(iter(self._totals_px))]
        return step
