"""The CAN force/torque sensor emulator: the device's logic, and the loop that puts it on a bus.

`FtSensorModel` is the sensor: NMT state, tare (SDO 0x2000/1), the sample period (the PDOs' event
timer, SDO 0x1800/5 and 0x1801/5; 1 ms after boot), calibration to counts, noise, drift,
saturation, status byte and counter, with faults by parameter (`FtFaults`) or on demand
(`drop_next`, `fault_for`, `bus_off_for`). `SensorLoop` ticks it at the sample rate and hands the
frames to a transport (`socketcand.py` for other processes, python-can's `virtual` bus in one).
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from spinemotion.drivers.ft import protocol
from spinemotion.drivers.ft.protocol import Status
from spinemotion.errors import ProtocolError

log = logging.getLogger(__name__)

Frame = tuple[int, bytes]                 # (arbitration id, data); error frames use ERROR_FRAME
ERROR_FRAME = -1                          # marker id: data holds the error class as 4 bytes BE
GAUGE_FAULT_EMCY = 0x5000                 # CANopen EMCY "device hardware" error code
MAX_CATCH_UP = 100                        # ticks the loop emits at once after falling behind
TARE_SAMPLES = 32


@dataclass
class FtFaults:
    """Fault parameters; zero means off."""

    noise_N: float = 0.0                  # RMS per force channel
    noise_Nm: float = 0.0                 # RMS per torque channel
    drift_N_per_s: float = 0.0            # slow offset on every force channel (temperature)
    drift_Nm_per_s: float = 0.0
    drop_rate: float = 0.0                # probability that a PDO frame is lost on the bus


@dataclass
class ModelCounters:
    samples: int = 0
    dropped_frames: int = 0
    overruns: int = 0                     # ticks skipped because the loop fell too far behind
    tares: int = 0

    def as_dict(self) -> dict[str, int]:
        return dict(self.__dict__)


class FtSensorModel:
    """One sensor on node `node_id`; `wrench()` gives the true (force, torque) in the sensor frame."""

    def __init__(self, wrench: Callable[[], tuple[np.ndarray, np.ndarray]], node_id: int = 1,
                 counts_per_newton: float = 1000.0, counts_per_newton_metre: float = 20000.0,
                 faults: FtFaults | None = None, seed: int = 0, rate_hz: float = 1000.0) -> None:
        protocol.pdo_ids(node_id)
        self.node_id = node_id
        self.counts_per_newton = counts_per_newton
        self.counts_per_newton_metre = counts_per_newton_metre
        self.faults = faults or FtFaults()
        self.rate_hz = rate_hz
        self._boot_rate_hz = rate_hz  # what a reset restores (the event timer is not stored)
        self.counters = ModelCounters()
        self.operational = False
        self._wrench = wrench
        self._rng = np.random.default_rng(seed)
        self._lock = threading.Lock()
        self._counter = 0
        self._bias = np.zeros(6)
        self._drift = np.zeros(6)
        self._tared = False
        self._drop_pending = 0
        self._fault_until = 0.0
        self._fault_status = Status.OK
        self._fault_reported = False
        self._bus_off_until = 0.0
        self._bus_off_announced = True

    # -- faults on demand ------------------------------------------------------------------------

    def drop_next(self, samples: int) -> None:
        """The next `samples` samples never reach the bus (both PDOs lost)."""
        with self._lock:
            self._drop_pending += samples

    def fault_for(self, seconds: float, status: Status = Status.GAUGE_FAULT) -> None:
        """Report `status` (and an EMCY at onset and end) for `seconds`."""
        with self._lock:
            self._fault_until = time.monotonic() + seconds
            self._fault_status = status
            self._fault_reported = False

    def bus_off_for(self, seconds: float) -> None:
        """The controller goes bus-off: one error frame, then silence for `seconds`."""
        with self._lock:
            self._bus_off_until = time.monotonic() + seconds
            self._bus_off_announced = False

    def is_bus_off(self) -> bool:
        return time.monotonic() < self._bus_off_until

    # -- frames in -------------------------------------------------------------------------------

    def on_frame(self, arbitration_id: int, data: bytes) -> list[Frame]:
        """A frame from the bus; returns the sensor's answers."""
        with self._lock:
            if self.is_bus_off():
                return []
            if arbitration_id == protocol.NMT and len(data) == 2 and data[1] in (0, self.node_id):
                return self._nmt(data[0])
            if arbitration_id == protocol.SDO_REQUEST + self.node_id:
                return [self._sdo(bytes(data))]
            return []

    def _nmt(self, command: int) -> list[Frame]:
        if command == protocol.NmtCommand.START:
            self.operational = True
        elif command in (protocol.NmtCommand.STOP, protocol.NmtCommand.PRE_OPERATIONAL):
            self.operational = False
        elif command == protocol.NmtCommand.RESET_NODE:
            self.operational = False
            self._bias[:] = 0.0
            self._tared = False
            self.rate_hz = self._boot_rate_hz
            return [(protocol.BOOTUP + self.node_id, b"\x00")]
        return []

    def _sdo(self, data: bytes) -> Frame:
        try:
            index, sub, value = protocol.decode_sdo_download(data)
        except ProtocolError:  # not an expedited download: the sensor supports nothing else
            head = bytes(data[1:4]).ljust(3, b"\0")
            index, sub, value = head[0] | head[1] << 8, head[2], None
        if (index, sub) == (protocol.TARE_INDEX, protocol.TARE_SUBINDEX) and value is not None:
            if value != 1:
                return protocol.tare_reply(self.node_id, protocol.SDO_ABORT_VALUE_RANGE)
            # the present load becomes zero, averaged over 32 readings as sensors do
            self._bias = np.mean([self._raw() for _ in range(TARE_SAMPLES)], axis=0)
            self._tared = True
            self.counters.tares += 1
            return protocol.tare_reply(self.node_id)
        timer = index in protocol.EVENT_TIMER_INDICES and sub == protocol.EVENT_TIMER_SUBINDEX
        if timer and value is not None:
            if not 1 <= value <= 1000:
                return protocol.sdo_reply(self.node_id, index, sub, protocol.SDO_ABORT_VALUE_RANGE)
            self.rate_hz = 1000.0 / value  # both PDOs of a sample go out together
            return protocol.sdo_reply(self.node_id, index, sub)
        return protocol.sdo_reply(self.node_id, index, sub, protocol.SDO_ABORT_NO_OBJECT)

    # -- frames out ------------------------------------------------------------------------------

    def tick(self, dt_s: float) -> list[Frame]:
        """One sample period: the two PDOs (unless lost), plus EMCY/error frames when due."""
        with self._lock:
            now = time.monotonic()
            if now < self._bus_off_until:
                if not self._bus_off_announced:
                    self._bus_off_announced = True
                    return [(ERROR_FRAME, protocol.CAN_ERR_BUSOFF.to_bytes(4, "big"))]
                return []
            f = self.faults
            if f.drift_N_per_s or f.drift_Nm_per_s:  # adding zeros every millisecond changes nothing
                self._drift += dt_s * _per_channel(f.drift_N_per_s, f.drift_Nm_per_s)
            if not self.operational:
                return []
            frames = self._fault_emcy(now)
            counter = self._counter
            self._counter = (self._counter + 1) % 256
            self.counters.samples += 1
            if self._drop_pending > 0:
                self._drop_pending -= 1
                self.counters.dropped_frames += 2
                return frames
            return frames + self._pdos(counter, now)

    def _pdos(self, counter: int, now: float) -> list[Frame]:
        values = self._raw() - self._bias
        force = protocol.to_counts(values[:3], self.counts_per_newton)
        torque = protocol.to_counts(values[3:], self.counts_per_newton_metre)
        status = Status.TARED * self._tared
        if max(np.abs(force).max(), np.abs(torque).max()) > protocol.INT16_MAX:
            status |= Status.OVERLOAD
        if now < self._fault_until:
            status |= self._fault_status
        force_id, torque_id = protocol.pdo_ids(self.node_id)
        frames = []
        for arbitration_id, counts in ((force_id, force), (torque_id, torque)):
            if self.faults.drop_rate and self._rng.random() < self.faults.drop_rate:
                self.counters.dropped_frames += 1
                continue
            frames.append((arbitration_id, protocol.encode_pdo(counts, int(status), counter)))
        return frames

    def _fault_emcy(self, now: float) -> list[Frame]:
        if now < self._fault_until and not self._fault_reported:
            self._fault_reported = True
            return [protocol.emcy(self.node_id, GAUGE_FAULT_EMCY, 0x01)]
        if now >= self._fault_until and self._fault_reported:
            self._fault_reported = False
            return [protocol.emcy(self.node_id, 0x0000, 0x00)]
        return []

    def _raw(self) -> np.ndarray:
        """What the gauges read now, in N and Nm: truth + drift + noise."""
        force, torque = self._wrench()
        noise = self._rng.normal(0.0, 1.0, 6) * _per_channel(self.faults.noise_N, self.faults.noise_Nm)
        return np.concatenate([force, torque]) + self._drift + noise


def _per_channel(force_value: float, torque_value: float) -> np.ndarray:
    """(f, f, f, t, t, t): np.repeat costs 3 us, a tenth of a sample's budget at 1 kHz."""
    return np.array((force_value, force_value, force_value, torque_value, torque_value, torque_value))


class SensorLoop:
    """Ticks a model at its rate in a thread; `emit(frames)` sends, `poll()` returns incoming frames.

    Late ticks are caught up (the sensor's counter never skips) up to MAX_CATCH_UP at once; beyond
    that they are skipped and counted as overruns (the driver then sees a counter gap). Between ticks
    the loop sleeps until the next one, or until a transport that can tell sets `frame_arrived`; one
    that cannot passes `poll_every_s` (python-can's virtual bus is polled every 2 ms)."""

    def __init__(self, model: FtSensorModel, emit: Callable[[list[Frame]], None],
                 poll: Callable[[], list[Frame]] = list, poll_every_s: float | None = None) -> None:
        self.model = model
        self._emit = emit
        self._poll = poll
        self._poll_every_s = poll_every_s
        self.frame_arrived = threading.Event()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="ft-sensor-loop", daemon=True)

    def start(self) -> SensorLoop:
        self._thread.start()
        return self

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)

    def _run(self) -> None:
        next_tick = time.monotonic()
        while not self._stop.is_set():
            period = 1.0 / self.model.rate_hz  # the driver may set the event timer at any time
            for arbitration_id, data in self._poll():
                replies = self.model.on_frame(arbitration_id, data)
                if replies:
                    self._emit(replies)
            now = time.monotonic()
            due = int((now - next_tick) / period) + 1 if now >= next_tick else 0
            if due > MAX_CATCH_UP:
                self.model.counters.overruns += due - MAX_CATCH_UP
                next_tick += (due - MAX_CATCH_UP) * period
                due = MAX_CATCH_UP
            frames: list[Frame] = []
            for _ in range(due):
                frames += self.model.tick(period)
                next_tick += period
            if frames:
                self._emit(frames)
            wait = next_tick - time.monotonic()
            if self._poll_every_s is not None:
                wait = min(wait, self._poll_every_s)
            if self.frame_arrived.wait(max(0.0, wait)):
                self.frame_arrived.clear()


def wrench_in_sensor(T_R_F: np.ndarray, force_R: np.ndarray, T_F_S: np.ndarray,
                     contact_F: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Force of the gelatin on the probe as the sensor sees it: rotated into S, with the torque of
    that force about the sensor origin acting at the contact point (probe weight not modelled)."""
    T_R_S = T_R_F @ T_F_S
    force_S = T_R_S[:3, :3].T @ force_R
    contact_S = np.linalg.solve(T_F_S, np.append(contact_F, 1.0))[:3]
    return force_S, np.cross(contact_S, force_S)


class PythonCanTransport:
    """Runs the sensor on a python-can bus object (`virtual` inside one test process)."""

    def __init__(self, model: FtSensorModel, bus) -> None:
        import can

        self._can = can
        self.bus = bus
        self.loop = SensorLoop(model, self._emit, self._poll, poll_every_s=0.002)

    def _emit(self, frames: list[Frame]) -> None:
        for arbitration_id, data in frames:
            if arbitration_id == ERROR_FRAME:
                msg = self._can.Message(arbitration_id=int.from_bytes(data, "big"), is_error_frame=True,
                                        is_extended_id=True, data=b"\0")
            else:
                msg = self._can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False)
            self.bus.send(msg)

    def _poll(self) -> list[Frame]:
        frames = []
        while (msg := self.bus.recv(timeout=0.0)) is not None and len(frames) < 64:
            if not msg.is_error_frame:
                frames.append((msg.arbitration_id, bytes(msg.data)))
        return frames

    def __enter__(self) -> PythonCanTransport:
        self.loop.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.loop.stop()
        self.bus.shutdown()
