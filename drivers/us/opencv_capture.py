"""OpenCV capture: a UVC/V4L2 grabber on the US machine's video output (`device:N`), a network
stream (`http://…/stream.mjpg`, `rtsp://…`) or a video file, through `cv2.VideoCapture`.

A reader thread calls `read()` back to back and stamps each frame the moment it is complete, so the
stamp does not depend on when the node gets round to it; frames wait in a short queue (oldest lost
first, which the drop detector then counts). A failed read (stream ended, server gone, cable out)
marks the capture broken; the next `read()`s raise until `max_failures`, then the grabber reopens.
"""

from __future__ import annotations

import logging
import threading
import time

import cv2

from spinemotion.drivers.us.base import FrameGrabber, FrameQueue, RawFrame
from spinemotion.errors import DeviceTimeoutError, DeviceUnavailableError

log = logging.getLogger(__name__)

QUEUE_FRAMES = 4
OPEN_TIMEOUT_MS = 3000
READ_TIMEOUT_MS = 2000


def capture_source(url: str) -> tuple[int | str, int]:
    """(what VideoCapture opens, which back end) for a config url."""
    if url.startswith("device:"):
        try:
            return int(url.split(":", 1)[1]), cv2.CAP_V4L2
        except ValueError:
            return url.split(":", 1)[1], cv2.CAP_V4L2  # device:/dev/video2
    return url, cv2.CAP_FFMPEG


class OpenCvGrabber(FrameGrabber):
    def __init__(self, url: str, spacing: tuple[float, float], roi: tuple[int, int, int, int] | None = None,
                 expected_rate_hz: float = 30.0, latency_s: float = 0.0, max_failures: int = 3) -> None:
        self.url = url
        self._queue = FrameQueue(QUEUE_FRAMES)
        self._stop = threading.Event()
        self._capture: cv2.VideoCapture | None = None
        self._thread: threading.Thread | None = None
        self._open()
        super().__init__(spacing, roi, expected_rate_hz, latency_s, max_failures, source=url)

    def _open(self) -> None:
        source, api = capture_source(self.url)
        params = [cv2.CAP_PROP_OPEN_TIMEOUT_MSEC, OPEN_TIMEOUT_MS,
                  cv2.CAP_PROP_READ_TIMEOUT_MSEC, READ_TIMEOUT_MS]
        capture = cv2.VideoCapture(source, api, params)
        if not capture.isOpened():
            capture.release()
            raise DeviceUnavailableError(f"frame grabber: OpenCV cannot open {self.url}")
        capture.set(cv2.CAP_PROP_BUFFERSIZE, 1)  # a V4L2 grabber must not queue stale frames
        self._capture = capture
        self._queue.reset()
        self._stop.clear()
        self._thread = threading.Thread(target=self._reader, name="us-capture", daemon=True)
        self._thread.start()

    def _reader(self) -> None:
        capture = self._capture
        while not self._stop.is_set():
            ok, image = capture.read()
            stamp_ns = time.time_ns()
            if not ok or image is None:
                self._queue.mark_broken()
                return
            self._queue.put(RawFrame(image, stamp_ns))

    def _grab(self, timeout_s: float) -> RawFrame:
        raw = self._queue.take(timeout_s)
        if raw is not None:
            return raw
        if self._queue.broken:
            raise self._link_lost(f"frame grabber: {self.url} stopped delivering frames")
        self.counters.timeouts += 1
        raise DeviceTimeoutError(f"frame grabber: no frame from {self.url} within {timeout_s} s")

    def _reconnect(self) -> None:
        self._close()
        self._open()

    def _close(self) -> None:
        self._stop.set()
        thread, self._thread = self._thread, None
        if thread is not None:
            thread.join(timeout=READ_TIMEOUT_MS / 1000 + 1.0)
        capture, self._capture = self._capture, None
        if capture is not None and (thread is None or not thread.is_alive()):
            capture.release()
        self._queue.clear()
