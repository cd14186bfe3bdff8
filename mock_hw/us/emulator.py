"""The emulated ultrasound machine with its video output: renders B-mode frames at a fixed rate and
serves them as an MJPEG-over-HTTP stream (what an Epiphan-style network grabber or a UVC bridge
gives, and what `cv2.VideoCapture` opens) and as an OpenIGTLink IMAGE stream (PLUS Server's way).

Each frame is rendered once from the world (true probe pose, phantom state), stamped at render,
placed on the machine's screen at the B-mode ROI, and handed to both servers. Faults, by parameter
(`UsFaults`) or on demand: `drop_next(n)` frames never leave the machine, `stall(s)` freezes the
output, `disconnect()` closes every client connection, `corrupt_next(n)` sends OpenIGTLink messages
with a wrong CRC-64. `stamp_strip` writes the render stamp into the image as a 2 x 32 block code
(a latency test card: `decode_stamp_strip` reads it back) for `spinemotion bench devices`.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from dataclasses import dataclass

import numpy as np

from spinemotion.mock_hw.device_world import WorldView
from spinemotion.mock_hw.us.image_source import ImageSource

log = logging.getLogger(__name__)

HUB_FRAMES = 8       # frames held for the output threads (0.27 s at 30 Hz)
CATCH_UP_S = 1.0     # a render this far behind its clock renders what it owes back to back
STRIP_BLOCK = 8      # px; JPEG's own block size, so the code survives compression
STRIP_BITS = 32      # per row, two rows: 64 bits of stamp_ns


@dataclass
class UsFaults:
    """Fault parameters; zero means off."""

    drop_every: int = 0        # every n-th frame is never sent
    stall_every_s: float = 0.0  # every so often the output freezes ...
    stall_s: float = 0.0        # ... for this long


@dataclass
class Screen:
    """The US machine's video output: `size` (w, h) with the B-mode image at `roi` (x, y, w, h)."""

    size: tuple[int, int] | None = None
    roi: tuple[int, int, int, int] | None = None

    def compose(self, image: np.ndarray) -> np.ndarray:
        if self.size is None or self.roi is None:
            return image
        w, h = self.size
        screen = np.full((h, w), 24, dtype=np.uint8)     # the machine's dark-grey chrome
        screen[: h // 12, :] = 60                          # a header bar
        x, y, rw, rh = self.roi
        screen[y:y + rh, x:x + rw] = image[:rh, :rw]
        return screen


@dataclass
class RenderedFrame:
    number: int
    stamp_ns: int
    image: np.ndarray          # the B-mode image (for OpenIGTLink)
    screen: np.ndarray         # the whole video output (for MJPEG)
    spacing: tuple[float, float]
    seq: int = 0               # the hub's publication number (FrameHub.publish): frames it held, in order


class FrameHub:
    """The newest `HUB_FRAMES` frames for the client threads; each takes the next one (by `seq`) it
    has not sent yet, so a client that a starved host held up for a few frames still sends every
    frame, in order, as a video output does. Frames a client fell too far behind for are skipped,
    counted (`client_skipped`); with the newest frame only, the soak's emulator lost ~64 frames this
    way between rendering and the wire, which the grabber then counted as lost."""

    def __init__(self) -> None:
        self._cond = threading.Condition()
        self._frames: deque[RenderedFrame] = deque(maxlen=HUB_FRAMES)
        self.generation = 0        # bumped by disconnect(): clients of older generations hang up
        self.closed = False
        self.client_skipped = 0    # frames a client never sent: it fell more than HUB_FRAMES behind
        self._published = 0

    def publish(self, frame: RenderedFrame) -> None:
        with self._cond:
            self._published += 1
            frame.seq = self._published
            self._frames.append(frame)
            self._cond.notify_all()

    def next_after(self, seq: int, timeout_s: float) -> RenderedFrame | None:
        """The frame after the client's last `seq` (the oldest held newer than it), or the newest for a
        client that has sent none yet (`seq` <= 0); None after `timeout_s` or once closed."""
        with self._cond:
            def ready() -> bool:
                return self.closed or (bool(self._frames) and self._frames[-1].seq > seq)

            self._cond.wait_for(ready, timeout=timeout_s)
            if self.closed or not self._frames or self._frames[-1].seq <= seq:
                return None
            if seq <= 0:
                return self._frames[-1]
            frame = next(f for f in self._frames if f.seq > seq)
            self.client_skipped += frame.seq - seq - 1
            return frame

    def disconnect(self) -> None:
        with self._cond:
            self.generation += 1
            self._cond.notify_all()

    def close(self) -> None:
        with self._cond:
            self.closed = True
            self._cond.notify_all()


def encode_stamp_strip(image: np.ndarray, stamp_ns: int) -> None:
    """Writes `stamp_ns` (64 bits, MSB first) into the top 16 rows as black/white 8x8 blocks."""
    for bit in range(64):
        row, col = divmod(bit, STRIP_BITS)
        value = 255 if (stamp_ns >> (63 - bit)) & 1 else 0
        image[row * STRIP_BLOCK:(row + 1) * STRIP_BLOCK, col * STRIP_BLOCK:(col + 1) * STRIP_BLOCK] = value


def decode_stamp_strip(image: np.ndarray) -> int:
    """The stamp written by `encode_stamp_strip` (after JPEG and colour conversion)."""
    value = 0
    for bit in range(64):
        row, col = divmod(bit, STRIP_BITS)
        block = image[row * STRIP_BLOCK + 2:(row + 1) * STRIP_BLOCK - 2,
                      col * STRIP_BLOCK + 2:(col + 1) * STRIP_BLOCK - 2]
        value = (value << 1) | int(block.mean() > 127)
    return value


class UsEmulator:
    """Renders frames at `rate_hz` in a thread and publishes them on `hub` for the servers."""

    def __init__(self, world: WorldView, source: ImageSource, rate_hz: float = 30.0,
                 screen: Screen | None = None, faults: UsFaults | None = None,
                 stamp_strip: bool = False, catch_up_s: float = CATCH_UP_S) -> None:
        self.world = world
        self.source = source
        self.rate_hz = rate_hz
        self.screen = screen or Screen()
        self.faults = faults or UsFaults()
        self.stamp_strip = stamp_strip
        self.hub = FrameHub()
        self.rendered = 0
        self.sent = 0
        self.dropped = 0
        # A real machine's frame clock runs on its own hardware; this one shares a host that may starve
        # it. Up to `catch_up_s` behind, it renders the frames it owes back to back (they leave late,
        # in a burst the grabber and perception must absorb); further behind, it skips them, counted:
        # frames a real machine would have made, which an MJPEG grabber rightly counts lost
        self.catch_up_s = catch_up_s
        self.clock_skipped = 0
        self._drop_pending = 0
        self._stall_until = 0.0
        self._corrupt_pending = 0
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="us-emulator", daemon=True)

    # -- faults on demand ----------------------------------------------------------------------

    def drop_next(self, n: int) -> None:
        with self._lock:
            self._drop_pending += n

    def stall(self, seconds: float) -> None:
        with self._lock:
            self._stall_until = time.monotonic() + seconds

    def disconnect(self) -> None:
        self.hub.disconnect()

    def corrupt_next(self, n: int = 1) -> None:
        with self._lock:
            self._corrupt_pending += n

    def take_corruption(self) -> bool:
        """For the OpenIGTLink server: whether this message is to be corrupted."""
        with self._lock:
            if self._corrupt_pending > 0:
                self._corrupt_pending -= 1
                return True
            return False

    # -- render loop -----------------------------------------------------------------------------

    def start(self) -> UsEmulator:
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self.hub.close()

    def _run(self) -> None:
        period = 1.0 / self.rate_hz
        next_due = time.monotonic()
        next_stall = next_due + self.faults.stall_every_s if self.faults.stall_every_s else None
        while not self._stop.is_set():
            now = time.monotonic()
            if next_stall is not None and now >= next_stall:
                self.stall(self.faults.stall_s)
                next_stall = now + self.faults.stall_every_s
            frame = self._render()
            if self._should_send(frame.number):
                self.hub.publish(frame)
                self.sent += 1
            next_due += period
            behind = time.monotonic() - next_due
            if behind > self.catch_up_s:  # too far behind to catch up: skip what it owes, counted
                self.clock_skipped += int(behind / period)
                next_due += int(behind / period) * period
            self._stop.wait(max(0.0, next_due - time.monotonic()))

    def _render(self) -> RenderedFrame:
        image = self.source.render(self.world.probe_state(), self.world.phantom_state())
        stamp_ns = time.time_ns()
        if self.stamp_strip:
            image = image.copy()
            encode_stamp_strip(image, stamp_ns)
        self.rendered += 1
        return RenderedFrame(self.rendered, stamp_ns, image, self.screen.compose(image), self.source.spacing)

    def _should_send(self, number: int) -> bool:
        with self._lock:
            if time.monotonic() < self._stall_until:
                return False
            drop = self._drop_pending > 0 or (self.faults.drop_every and number % self.faults.drop_every == 0)
            if self._drop_pending > 0:
                self._drop_pending -= 1
        self.dropped += bool(drop)
        return not drop
