"""`open_grabber(config)`: the frame source a `us.url` names, its back end imported when chosen.

| url                                  | back end                          |
| ------------------------------------ | --------------------------------- |
| `device:0`, `device:/dev/video2`     | OpenCV V4L2 (UVC/Epiphan grabber) |
| `http(s)://…`, `rtsp://…`, a file    | OpenCV FFmpeg (MJPEG stream, ...) |
| `igtl://host[:port][/device]`        | OpenIGTLink IMAGE (PLUS, Slicer)  |
"""

from __future__ import annotations

from typing import TYPE_CHECKING

from spinemotion.drivers.us.base import FrameGrabber

if TYPE_CHECKING:
    from spinemotion.config import UsConfig


def open_grabber(config: UsConfig) -> FrameGrabber:
    args = {"spacing": tuple(config.spacing), "roi": tuple(config.roi) if config.roi else None,
            "expected_rate_hz": config.expected_rate_hz, "latency_s": config.latency_s}
    if config.url.startswith("igtl://"):
        from spinemotion.drivers.us.igtl import IgtlGrabber

        return IgtlGrabber(config.url, **args)
    from spinemotion.drivers.us.opencv_capture import OpenCvGrabber

    return OpenCvGrabber(config.url, **args)
