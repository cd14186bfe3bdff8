"""Probe (single-wall) and temporal calibration from a recorded session, as an operator runs them.

The procedure (docs/operator.md): the probe images the flat bottom of a water bath; `spinemotion record`
records `us/frame` and `robot/state` while the robot (hand-guided or by PTP moves) tilts the probe about
several axes (probe calibration) or moves it up and down along its axis (temporal calibration). Here the
bottom is found in every frame as a line of bright pixels, and fusion.calibration's solvers turn the
frames and the flange poses into T_F_U or the grabber's latency.
"""

from __future__ import annotations

from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from skimage.measure import LineModelND, ransac

from spinemotion.errors import ConfigError
from spinemotion.fusion.calibration import probe_calibration_plane, temporal_calibration
from spinemotion.geometry import PoseBuffer, from_quat

FRAME_STREAM, STATE_STREAM = "us/frame", "robot/state"
MIN_LINE_COLUMNS = 20  # a bottom seen over fewer columns is too short to fit a plane to


@dataclass
class WallFrame:
    """One frame's bottom line: points in U (metres, z = 0) and the flange pose at the frame's stamp."""

    stamp_ns: int
    points_U: np.ndarray
    T_R_F: np.ndarray


def bottom_line_px(image: np.ndarray, threshold: float = 0.5,
                   rng: np.random.Generator | None = None) -> np.ndarray:
    """(N, 2) sub-pixel (column, row) points of the flat bottom: per column the strongest echo above
    `threshold` × the frame's maximum, kept where RANSAC finds one straight line through them."""
    image = np.asarray(image, dtype=float)
    if image.ndim != 2 or image.size == 0 or image.max() <= 0:
        return np.empty((0, 2))
    rows = np.argmax(image, axis=0)
    cols = np.arange(image.shape[1])
    peak = image[rows, cols]
    keep = (peak >= threshold * image.max()) & (rows > 0) & (rows < image.shape[0] - 1)
    if keep.sum() < MIN_LINE_COLUMNS:
        return np.empty((0, 2))
    cols, rows = cols[keep], rows[keep]
    # Sub-pixel: the centroid of the echo above the background over +/-3 rows (a parabola through three
    # samples follows the speckle; the centroid averages it out).
    window = np.arange(-3, 4)
    at = np.clip(rows[:, None] + window[None, :], 0, image.shape[0] - 1)
    weight = np.clip(image[at, cols[:, None]] - np.median(image), 0.0, None)
    offset = (weight * window).sum(axis=1) / np.maximum(weight.sum(axis=1), 1e-9)
    points = np.column_stack([cols, rows + offset])
    _, inliers = ransac(points, LineModelND, min_samples=2, residual_threshold=1.5, max_trials=200,
                        rng=rng if rng is not None else np.random.default_rng(0))
    if inliers is None or inliers.sum() < MIN_LINE_COLUMNS:
        return np.empty((0, 2))
    return points[inliers]


def _pose(msg) -> np.ndarray:
    q, p = msg.orientation, msg.position
    return from_quat([q.x, q.y, q.z, q.w], [p.x, p.y, p.z])


def wall_frames(recording: Path, latency_s: float = 0.0, threshold: float = 0.5) -> Iterator[WallFrame]:
    """The frames of a recording in which the bottom is seen, each with the flange pose at its stamp
    (minus the grabber's latency), interpolated between the robot states around it."""
    from spinemotion.msgs import RobotState, UsFrame
    from spinemotion.recording import read_recording

    flange = PoseBuffer(max_samples=1_000_000)
    frames: list[UsFrame] = []
    for message in read_recording(recording):
        if message.topic.endswith("/" + STATE_STREAM):
            state = RobotState.FromString(message.data)
            if state.HasField("T_R_F") and (not len(flange) or state.stamp_ns > flange.span_ns()[1]):
                flange.add(int(state.stamp_ns), _pose(state.T_R_F))
        elif message.topic.endswith("/" + FRAME_STREAM):
            frames.append(UsFrame.FromString(message.data))
    if not len(flange) or not frames:
        raise ConfigError(f"{recording}: needs both {STATE_STREAM} and {FRAME_STREAM}; has "
                          f"{len(flange)} robot states and {len(frames)} frames")
    for frame in frames:
        if len(frame.data) != frame.width * frame.height or frame.spacing_x <= 0 or frame.spacing_y <= 0:
            continue  # counted by the grabber already; nothing to calibrate from
        stamp = int(frame.stamp_ns - latency_s * 1e9)
        try:
            T_R_F = flange.lookup(stamp)
        except LookupError:
            continue
        image = np.frombuffer(frame.data, dtype=np.uint8).reshape(frame.height, frame.width)
        px = bottom_line_px(image, threshold)
        if len(px):
            points_U = np.column_stack([px[:, 0] * frame.spacing_x, px[:, 1] * frame.spacing_y,
                                        np.zeros(len(px))])
            yield WallFrame(int(frame.stamp_ns), points_U, T_R_F)


def probe_calibration_from_recording(recording: Path, T_F_U_guess: np.ndarray, latency_s: float = 0.0,
                                     max_frames: int = 200) -> tuple[np.ndarray, np.ndarray, dict]:
    """(T_F_U, plane in R, residuals) by the single-wall method over the frames that see the bottom
    (evenly thinned to `max_frames`, ~30 line points each)."""
    found = list(wall_frames(recording, latency_s))
    if len(found) < 10:
        raise ConfigError(f"{recording}: the bath's bottom is seen in {len(found)} frames; "
                          "probe calibration needs at least 10 (check depth, gain and that it was recorded)")
    chosen = [found[i] for i in np.linspace(0, len(found) - 1, min(max_frames, len(found))).astype(int)]
    lines = [f.points_U[np.linspace(0, len(f.points_U) - 1, min(30, len(f.points_U))).astype(int)]
             for f in chosen]
    T_F_U, plane, report = probe_calibration_plane([f.T_R_F for f in chosen], lines, T_F_U_guess)
    report["frames_seen"] = len(found)
    return T_F_U, plane, report


def temporal_calibration_from_recording(recording: Path, T_F_U: np.ndarray, max_lag_s: float = 0.2) -> dict:
    """The grabber's latency: the bottom's depth in the image against the flange's height along the
    image's depth axis, while the probe moves up and down (fusion.calibration.temporal_calibration)."""
    from spinemotion.msgs import RobotState, UsFrame
    from spinemotion.recording import read_recording

    robot_t, robot_T, frame_t, depth = [], [], [], []
    for message in read_recording(recording):
        if message.topic.endswith("/" + STATE_STREAM):
            state = RobotState.FromString(message.data)
            if state.HasField("T_R_F"):
                robot_t.append(state.stamp_ns * 1e-9)
                robot_T.append(_pose(state.T_R_F))
        elif message.topic.endswith("/" + FRAME_STREAM):
            frame = UsFrame.FromString(message.data)
            if len(frame.data) != frame.width * frame.height:
                continue
            px = bottom_line_px(np.frombuffer(frame.data, dtype=np.uint8).reshape(frame.height, frame.width))
            if len(px):
                frame_t.append(frame.stamp_ns * 1e-9)
                depth.append(float(np.median(px[:, 1])) * frame.spacing_y)
    if len(robot_t) < 10 or len(frame_t) < 10:
        raise ConfigError(f"{recording}: {len(robot_t)} robot states and {len(frame_t)} frames that see the "
                          "bottom; temporal calibration needs a few seconds of both")
    # The image's depth axis in R; the bottom's depth grows as the flange moves back against it.
    depth_axis_R = np.mean([(T @ T_F_U)[:3, 1] for T in robot_T], axis=0)
    depth_axis_R /= np.linalg.norm(depth_axis_R)
    height = np.array([-(T[:3, 3] @ depth_axis_R) for T in robot_T])
    order_r, order_f = np.argsort(robot_t), np.argsort(frame_t)
    result = temporal_calibration(np.array(robot_t)[order_r], height[order_r], np.array(frame_t)[order_f],
                                  np.array(depth)[order_f], max_lag_s=max_lag_s)
    result["frames"] = len(frame_t)
    return result
