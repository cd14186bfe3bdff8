"""The frame grabber against the emulated US machine: cv2.VideoCapture on the MJPEG URL and the
OpenIGTLink IMAGE client, with stamps, counters, ROI, spacing and every injected fault."""

from __future__ import annotations

import time

import numpy as np
import pytest

from spinemotion.drivers.us.base import DropDetector, crop, to_gray8
from spinemotion.drivers.us.igtl import IgtlGrabber, parse_igtl_url
from spinemotion.drivers.us.opencv_capture import OpenCvGrabber
from spinemotion.errors import ConfigError, DeviceTimeoutError, DeviceUnavailableError, ProtocolError
from spinemotion.mock_hw.device_world import RigTruth, StaticWorld, resting_probe
from spinemotion.mock_hw.us.emulator import (
    HUB_FRAMES,
    FrameHub,
    RenderedFrame,
    Screen,
    UsEmulator,
    decode_stamp_strip,
    encode_stamp_strip,
)
from spinemotion.mock_hw.us.image_source import PlaneSource
from spinemotion.mock_hw.us.servers import IgtlServer, MjpegServer

ROI = (160, 80, 320, 240)
SPACING = (0.15e-3, 0.25e-3)


@pytest.fixture
def world():
    return StaticWorld(resting_probe(RigTruth()))


@pytest.fixture
def machine(world):
    screen = Screen((640, 480), ROI)
    emulator = UsEmulator(world, PlaneSource(RigTruth()), 30.0, screen, stamp_strip=True).start()
    mjpeg, igtl = MjpegServer(emulator).start(), IgtlServer(emulator).start()
    yield emulator, mjpeg, igtl
    mjpeg.stop()
    igtl.stop()
    emulator.stop()


def read_frames(grabber, n: int) -> list:
    return [grabber.read(1.0) for _ in range(n)]


def test_mjpeg_stream_through_cv2_videocapture(machine):
    _, mjpeg, _ = machine
    with OpenCvGrabber(mjpeg.url, SPACING, roi=ROI) as grabber:
        frames = read_frames(grabber, 20)
        received_ns = time.time_ns()
    image = frames[-1].image
    assert image.shape == (240, 320) and image.dtype == np.uint8
    assert [f.frame_counter for f in frames] == list(range(1, 21))
    stamps = np.array([f.stamp_ns for f in frames])
    assert np.all(np.diff(stamps) > 0) and abs(np.median(np.diff(stamps)) - 33.3e6) < 8e6
    render = decode_stamp_strip(image)  # the emulator's render stamp, through JPEG and the crop
    assert 0 <= frames[-1].stamp_ns - render < 200e6 and received_ns >= frames[-1].stamp_ns
    assert frames[-1].spacing == SPACING and frames[-1].device_stamp_ns == 0
    rows = image[20:, :].mean(axis=1)  # the bone echo of the plane stand-in, 20 mm deep: row 80
    assert abs(int(np.argmax(rows)) + 20 - 80) <= 3


def test_igtl_stream_with_device_stamps_and_frame_numbers(machine):
    _, _, igtl = machine
    with IgtlGrabber(igtl.url, spacing=None) as grabber:
        frames = read_frames(grabber, 15)
    last = frames[-1]
    assert last.image.shape == (240, 320)
    assert last.spacing == pytest.approx(SPACING)
    assert last.device_stamp_ns == pytest.approx(decode_stamp_strip(last.image), abs=2000)
    assert 0 <= last.stamp_ns - last.device_stamp_ns < 200e6
    assert [f.frame_counter for f in frames] == list(range(1, 16)) and grabber.counters.dropped == 0


def test_igtl_drops_counted_from_frame_numbers(machine):
    emulator, _, igtl = machine
    with IgtlGrabber(igtl.url) as grabber:
        read_frames(grabber, 3)
        emulator.drop_next(4)
        frames = read_frames(grabber, 6)
    assert grabber.counters.dropped == 4 and sum(f.dropped for f in frames) == 4


def test_igtl_corrupt_messages_dropped_and_counted(machine):
    emulator, _, igtl = machine
    with IgtlGrabber(igtl.url) as grabber:
        read_frames(grabber, 2)
        emulator.corrupt_next(2)
        read_frames(grabber, 5)
    assert grabber.counters.bad_frames == 2 and grabber.counters.dropped == 2


def test_mjpeg_drops_counted_from_arrival_gaps(machine):
    emulator, mjpeg, _ = machine
    with OpenCvGrabber(mjpeg.url, SPACING, roi=ROI) as grabber:
        read_frames(grabber, 5)
        emulator.drop_next(6)
        read_frames(grabber, 75)  # judged once still owed 2 s later
    assert 4 <= grabber.counters.dropped <= 8  # judged from timing on a busy machine


@pytest.mark.parametrize("kind", ["mjpeg", "igtl"])
def test_stall_times_out_and_disconnect_reconnects(machine, kind):
    emulator, mjpeg, igtl = machine
    grabber = OpenCvGrabber(mjpeg.url, SPACING, roi=ROI) if kind == "mjpeg" else IgtlGrabber(igtl.url)
    with grabber:
        read_frames(grabber, 2)
        emulator.stall(0.6)
        time.sleep(0.15)  # let already queued frames drain
        with pytest.raises(DeviceTimeoutError):
            for _ in range(20):  # frames queued before the stall come first
                grabber.read(0.2)
        time.sleep(0.5)
        read_frames(grabber, 2)
        emulator.disconnect()
        with pytest.raises(DeviceUnavailableError):
            for _ in range(20):
                grabber.read(1.0)
        frame = grabber.read(2.0)  # reconnects first
        assert frame.image.shape == (240, 320)
        assert grabber.counters.reconnects == 1 and grabber.counters.timeouts >= 1


def test_no_acoustic_contact_gives_a_dark_image(machine, world):
    _, _, igtl = machine
    world.set_probe(resting_probe(RigTruth(), force_N=0.0))
    with IgtlGrabber(igtl.url) as grabber:
        read_frames(grabber, 3)
        image = grabber.read(1.0).image
    assert image[16:].mean() < 8


def test_unreachable_sources_fail_clearly():
    from spinemotion.bus import free_port

    port = free_port()
    with pytest.raises(DeviceUnavailableError, match="OpenIGTLink"):
        IgtlGrabber(f"igtl://127.0.0.1:{port}")
    with pytest.raises(DeviceUnavailableError, match="cannot open"):
        OpenCvGrabber(f"http://127.0.0.1:{port}/stream.mjpg", SPACING)
    with pytest.raises(ConfigError):
        parse_igtl_url("http://x")
    assert parse_igtl_url("igtl://127.0.0.1/Image_Probe") == ("127.0.0.1", 18944, "Image_Probe")


def test_image_helpers():
    bgr = np.zeros((4, 6, 3), np.uint8)
    bgr[..., 1] = 200
    assert to_gray8(bgr).shape == (4, 6) and to_gray8(np.full((2, 2), 65535, np.uint16)).max() == 255
    with pytest.raises(ProtocolError, match="ROI"):
        crop(np.zeros((10, 10), np.uint8), (5, 5, 10, 10))
    image = np.zeros((16, 256), np.uint8)
    encode_stamp_strip(image, 1_797_000_000_123_456_789)
    assert decode_stamp_strip(image) == 1_797_000_000_123_456_789
    detector = DropDetector(30.0)
    assert [detector.update(0, n) for n in (10, 11, 14)] == [0, 0, 2]


def arrivals_judged(periods: list[float], rate_hz: float = 30.0) -> list[int]:
    detector = DropDetector(rate_hz)
    return [detector.update(int(t * 1e9 / rate_hz), None) for t in periods]


@pytest.mark.parametrize("catch_up_s, skipped", [(1.0, (0, 0)), (0.2, (12, 16))])
def test_an_emulator_held_up_renders_what_it_owes_or_counts_what_its_clock_skipped(
        world, catch_up_s, skipped):
    """A starved host once held the B-mode render for 15 frame periods. Within `catch_up_s` the
    emulator renders the frames it owes back to back and the grabber loses none; beyond it, it skips
    them, counted, and the MJPEG grabber counts as many lost (the bench's drops on the mock rig tell a
    source that could not render from frames lost after it)."""

    class StallingSource(PlaneSource):
        renders = 0

        def render(self, probe, phantom):
            StallingSource.renders += 1
            if StallingSource.renders == 20:
                time.sleep(0.5)  # 15 frame periods
            return super().render(probe, phantom)

    screen = Screen((640, 480), ROI)
    emulator = UsEmulator(world, StallingSource(RigTruth()), 30.0, screen, catch_up_s=catch_up_s).start()
    mjpeg = MjpegServer(emulator).start()
    try:
        with OpenCvGrabber(mjpeg.url, SPACING, roi=ROI) as grabber:
            read_frames(grabber, 90)  # the stall at the 20th and the grabber's 2 s settle after it
    finally:
        mjpeg.stop()
        emulator.stop()
    assert StallingSource.renders >= 90
    assert skipped[0] <= emulator.clock_skipped <= skipped[1], emulator.clock_skipped
    assert abs(grabber.counters.dropped - emulator.clock_skipped) <= 3, grabber.counters.dropped


def test_an_output_held_up_for_a_few_frames_still_sends_every_frame():
    """The emulator's output threads take frames from a hub: with the newest frame only, a thread
    the host held up for a few frames skipped them (~64 in a 30-minute soak) and the grabber counted
    them lost. The hub holds HUB_FRAMES; beyond that the oldest are skipped and counted."""
    hub = FrameHub()
    image = np.zeros((2, 2), np.uint8)

    def publish(numbers) -> None:
        for n in numbers:
            hub.publish(RenderedFrame(n, n, image, image, (1.0, 1.0)))

    def drain(seq: int) -> list[int]:
        numbers = []
        while (frame := hub.next_after(seq, 0.0)) is not None:
            numbers.append(frame.number)
            seq = frame.seq
        return numbers

    publish([1])
    first = hub.next_after(0, 0.0)  # a new client starts at the newest
    assert first is not None and first.number == 1
    publish(range(2, 2 + HUB_FRAMES))  # the client was held up for HUB_FRAMES frames: none lost
    assert drain(first.seq) == list(range(2, 2 + HUB_FRAMES)) and hub.client_skipped == 0
    publish([20, 21])  # frame numbers the emulator dropped on purpose (a fault) are not the hub's
    assert drain(1 + HUB_FRAMES) == [20, 21] and hub.client_skipped == 0
    last = hub.next_after(-1, 0.0).seq
    publish(range(30, 33 + HUB_FRAMES))  # 3 more than it holds
    assert drain(last) == list(range(33, 33 + HUB_FRAMES)) and hub.client_skipped == 3


def test_drops_judged_from_arrival_times():
    # two frames never came: counted once the frames behind them arrive on the old schedule for 2 s
    lost = arrivals_judged([0, 1, 2, *range(5, 80)])
    assert sum(lost) == 2 and lost.index(2) > 60
    assert sum(arrivals_judged([0, 1, 2, *range(4, 80)])) == 1  # one frame, after 2 s of erosion
    # late, then the frames behind it early (a descheduled sender or reader catching up): none lost
    assert sum(arrivals_judged([0, 1, 2, 4.2, 4.3, 5.0, *range(6, 100)])) == 0
    assert sum(arrivals_judged([0, 1, 2, 3.9, 4.0, *range(5, 100)])) == 0
    # a sender 3 frames late for a whole second that then catches up: late, not lost (a starved
    # emulator; a 5-frame settle counted it lost)
    slow = [0, 1, 2, *(i + 3.0 for i in range(3, 33)), 35.1, 35.2, 35.3, *range(36, 120)]
    assert sum(arrivals_judged(slow)) == 0
    # a sender that falls 20 frames behind within half a second and takes 3 s to catch up (soak 28's
    # starved emulator): late, not lost; a deficit held 2 s counted 13
    behind = [*range(10), *(10 + 1.67 * k for k in range(30)), *(60.1 + 0.78 * k for k in range(90)),
              *range(130, 300)]
    assert sum(arrivals_judged(behind)) == 0
    # a long stall with frames lost is counted whole, and a source 0.25 % slow adds up to nothing
    assert sum(arrivals_judged([0, 1, 2, *range(33, 120)])) == 30
    assert sum(arrivals_judged([k * 1.0025 for k in range(3000)])) == 0
