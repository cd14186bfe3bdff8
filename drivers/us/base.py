"""The ultrasound frame-source interface (python-can's BusABC shape) shared by every back end.

`FrameGrabber.read()` is the template: the back end's `_grab()` returns a raw image and what the
source says about it (its own stamp and frame number, when it has them); the base stamps the frame
on the host clock, crops the B-mode ROI, converts to 8-bit grey, counts frames and detects drops,
and reconnects after `max_failures` failed grabs in a row.
"""

from __future__ import annotations

import logging
import threading
from abc import abstractmethod
from collections import deque
from dataclasses import dataclass

import cv2
import numpy as np

from spinemotion.drivers.device import Device
from spinemotion.errors import DeviceOperationError, DeviceUnavailableError, ProtocolError

log = logging.getLogger(__name__)


@dataclass
class RawFrame:
    """What a back end grabbed: any-depth, any-channel image plus the source's own bookkeeping."""

    image: np.ndarray
    host_stamp_ns: int                       # host clock when the frame was complete here
    device_stamp_ns: int = 0                 # the source's timestamp, 0 when it has none
    device_frame_number: int | None = None   # the source's frame counter, when it has one
    spacing: tuple[float, float] | None = None  # m/px the source reports (OpenIGTLink does)


class FrameQueue:
    """Hand-over from a back end's reader thread (which stamps each frame as it arrives) to `read()`.

    Bounded: when `read()` falls behind, the oldest frames go (the drop detector counts them).
    """

    def __init__(self, maxlen: int) -> None:
        self._frames: deque[RawFrame] = deque(maxlen=maxlen)
        self._ready = threading.Condition()
        self.broken = False

    def put(self, raw: RawFrame) -> None:
        with self._ready:
            self._frames.append(raw)
            self._ready.notify_all()

    def mark_broken(self) -> None:
        """The reader thread has ended: the link is lost."""
        with self._ready:
            self.broken = True
            self._ready.notify_all()

    def clear(self) -> None:
        with self._ready:
            self._frames.clear()

    def reset(self) -> None:
        """Empty and whole again, for a new connection."""
        with self._ready:
            self._frames.clear()
            self.broken = False

    def take(self, timeout_s: float) -> RawFrame | None:
        """The oldest frame; None when none came in time or the link is broken (`broken` says which)."""
        with self._ready:
            self._ready.wait_for(lambda: self._frames or self.broken, timeout=timeout_s)
            return self._frames.popleft() if self._frames else None


@dataclass
class GrabbedFrame:
    image: np.ndarray                        # uint8, H x W, the B-mode ROI
    stamp_ns: int                            # acquisition time on the host clock
    frame_counter: int                       # frames delivered by this grabber
    device_stamp_ns: int
    spacing: tuple[float, float]             # m per pixel along columns (x), along depth (y)
    dropped: int                             # frames found lost at this frame (DropDetector)


@dataclass
class GrabberCounters:
    frames: int = 0
    dropped: int = 0
    bad_frames: int = 0                      # corrupt, undecodable or wrongly sized
    timeouts: int = 0
    reconnects: int = 0

    def as_dict(self) -> dict[str, int]:
        return dict(self.__dict__)


class DropDetector:
    """Frames lost between two frames: from the source's counter when it has one, else judged from
    arrival times.

    Without a counter, a late frame looks like a lost one until the frames behind it arrive: when
    the sender or this reader was descheduled, they come early, back to back, and make up the gap.
    So the gaps are summed as periods behind the nominal schedule, early arrivals pay them back, and
    only a deficit that has held steady (within `band_periods`) for `settle_s` is counted lost (on
    that frame): a lost frame leaves the stream on its cadence a period short for good, a late one
    leaves it falling behind or catching up. A small allowance per frame keeps a source up to 0.3 %
    slower than nominal from adding up (set `us.expected_rate_hz` to the source's true rate).

    The stream must be steady, not just late, for the settle: a starved sender can run most of a
    second late and take seconds to catch up. In soak 28 (30 min, no frame lost: the source's clock
    and the grabber's count agree) a deficit held for 2 s counted 28 frames lost; a steady one, none.
    On soaks 25 and 26, whose streams were 6 and 153 frames short, it counts 6 and 145.
    """

    def __init__(self, expected_rate_hz: float, gap_factor: float = 1.5, settle_s: float = 2.0,
                 band_periods: float = 1.0, drift_allowance: float = 0.003) -> None:
        self.period_ns = 1e9 / expected_rate_hz
        self.owed_threshold = gap_factor - 1.0
        self.settle_frames = max(5, round(settle_s * expected_rate_hz))
        self.band_periods = band_periods
        self.drift_allowance = drift_allowance
        self.reset()

    def reset(self) -> None:
        self._last_number: int | None = None
        self._last_stamp_ns: int | None = None
        self._owed = 0.0       # periods behind the nominal schedule, not yet judged
        self._owed_for = 0     # frames since `_owed` rose above the threshold
        self._recent_owed: deque[float] = deque(maxlen=self.settle_frames)

    def update(self, stamp_ns: int, device_number: int | None) -> int:
        lost = 0
        if device_number is not None and self._last_number is not None:
            lost = max(0, device_number - self._last_number - 1)
        elif device_number is None and self._last_stamp_ns is not None:
            lost = self._judge((stamp_ns - self._last_stamp_ns) / self.period_ns)
        self._last_number, self._last_stamp_ns = device_number, stamp_ns
        return lost

    def _judge(self, gap_periods: float) -> int:
        self._owed = max(0.0, self._owed + gap_periods - 1.0 - self.drift_allowance)
        self._recent_owed.append(self._owed)
        if self._owed <= self.owed_threshold:
            self._owed_for = 0
            return 0
        self._owed_for += 1
        steady = max(self._recent_owed) - min(self._recent_owed) <= self.band_periods
        if self._owed_for <= self.settle_frames or not steady:
            return 0
        lost = round(self._owed)
        self._owed, self._owed_for = self._owed - lost, 0
        self._recent_owed.clear()
        return lost


def to_gray8(image: np.ndarray) -> np.ndarray:
    """8-bit single-channel grey from grey, BGR, BGRA or 16-bit/float input."""
    if image.dtype not in (np.uint8, np.uint16, np.float32, np.float64):
        # int16, int32, ...: no known mapping to 8-bit grey; a cast would wrap values silently
        raise ProtocolError(f"frame pixel type {image.dtype} is not uint8, uint16 or float")
    if image.ndim == 3 and image.shape[2] == 1:
        image = image[:, :, 0]
    if image.ndim == 3 and image.shape[2] in (3, 4):
        code = cv2.COLOR_BGRA2GRAY if image.shape[2] == 4 else cv2.COLOR_BGR2GRAY
        image = cv2.cvtColor(image, code)
    if image.ndim != 2 or image.size == 0:
        raise ProtocolError(f"frame of shape {image.shape} is not a 2D grey, BGR or BGRA image")
    if image.dtype != np.uint8:
        if np.issubdtype(image.dtype, np.floating):
            if not np.isfinite(image).all():
                raise ProtocolError("frame has non-finite pixels")
            image = np.clip(image * (255.0 if image.max(initial=0) <= 1.0 else 1.0), 0, 255)
        elif image.dtype == np.uint16:
            image = image >> 8
        image = image.astype(np.uint8)
    return np.ascontiguousarray(image)


def crop(image: np.ndarray, roi: tuple[int, int, int, int] | None) -> np.ndarray:
    """The ROI (x, y, width, height) of an image; ProtocolError when it does not fit."""
    if roi is None:
        return image
    x, y, w, h = roi
    if x < 0 or y < 0 or x + w > image.shape[1] or y + h > image.shape[0]:
        raise ProtocolError(f"ROI {roi} does not fit a {image.shape[1]}x{image.shape[0]} frame")
    return image[y:y + h, x:x + w]


class FrameGrabber(Device):
    """Base of every frame source; back ends implement `_grab`, `_reconnect`, `_close`."""

    def __init__(self, spacing: tuple[float, float] | None, roi: tuple[int, int, int, int] | None = None,
                 expected_rate_hz: float = 30.0, latency_s: float = 0.0, max_failures: int = 3,
                 source: str = "") -> None:
        self.spacing = spacing
        self.roi = roi
        self.latency_ns = int(latency_s * 1e9)
        self.max_failures = max_failures
        self.source = source
        self.counters = GrabberCounters()
        self._drops = DropDetector(expected_rate_hz)
        self._failures = 0
        self._closed = False

    def read(self, timeout_s: float = 1.0) -> GrabbedFrame:
        """The next frame. DeviceTimeoutError when none comes in time, ProtocolError for a frame that
        cannot be used (both counted); after `max_failures` in a row it reconnects first."""
        if self._closed:
            raise DeviceUnavailableError(f"frame grabber {self.source} is shut down")
        if self._failures >= self.max_failures:
            log.warning("frame grabber %s: %d failed grabs in a row; reconnecting",
                        self.source, self._failures)
            self.counters.reconnects += 1
            self._drops.reset()
            self._reconnect()
            self._failures = 0
        try:
            raw = self._grab(timeout_s)
            image = crop(to_gray8(raw.image), self.roi)
            if self.spacing is None and raw.spacing is None:
                raise ProtocolError(f"frame grabber {self.source}: no pixel spacing configured or sent")
        except ProtocolError:
            self.counters.bad_frames += 1
            self._failures += 1
            raise
        except (DeviceOperationError, DeviceUnavailableError):
            self._failures += 1
            raise
        self._failures = 0
        return self._deliver(raw, image)

    def _deliver(self, raw: RawFrame, image: np.ndarray) -> GrabbedFrame:
        stamp_ns = raw.host_stamp_ns - self.latency_ns
        lost = self._drops.update(raw.host_stamp_ns, raw.device_frame_number)
        self.counters.frames += 1
        self.counters.dropped += lost
        spacing = self.spacing or raw.spacing  # the configured (calibrated) spacing wins
        return GrabbedFrame(image, stamp_ns, self.counters.frames, raw.device_stamp_ns, spacing, lost)

    def _link_lost(self, message: str) -> DeviceUnavailableError:
        """The error for a dropped connection; it makes the next `read()` reconnect at once."""
        self._failures = max(self._failures, self.max_failures - 1)
        return DeviceUnavailableError(message)

    @abstractmethod
    def _grab(self, timeout_s: float) -> RawFrame: ...

    @abstractmethod
    def _reconnect(self) -> None: ...
