"""The CANopen-style F/T sensor over any python-can bus (socketcan, socketcand, virtual, ...).

Frames are decoded by `protocol.py`. Behaviour the node relies on (docs/devices.md):
- a sample is the force PDO and the torque PDO with the same counter; a half without its partner,
  or a gap in the counter, counts as `missing` (never interpolated, never repeated);
- a status with overload or gauge fault gives `valid=False` and counts as `invalid`;
- a CAN error frame counts as `bus_errors`; bus-off raises CanBusOff and the next read reopens
  the bus (python-can Bus again, NMT start again);
- no sample within the timeout raises DeviceTimeoutError; three in a row reopen the bus;
- a `rate_hz` other than the sensor's 1 kHz is written to its PDO event timers (SDO) on every open,
  before NMT start; a refusal fails the open with the object and abort code.
"""

from __future__ import annotations

import logging
import math
import time
from collections import deque
from collections.abc import Callable

import can

from spinemotion.drivers.ft import protocol
from spinemotion.drivers.ft.base import ForceTorqueSensor, WrenchSample
from spinemotion.errors import (
    ConfigError,
    DeviceOperationError,
    DeviceTimeoutError,
    DeviceUnavailableError,
    ProtocolError,
    SpinemotionError,
)

log = logging.getLogger(__name__)

TIME_GAP_LIMIT = 200        # beyond this many lost samples the 8-bit counter wraps: count by time


class CanBusOff(DeviceOperationError):
    """The CAN controller went bus-off: nothing reaches the sensor until the bus is reopened."""


class CanFtSensor(ForceTorqueSensor):
    """`bus_factory()` opens the python-can bus; it is called again on every reopen."""

    def __init__(
        self,
        bus_factory: Callable[[], can.BusABC],
        node_id: int = 1,
        counts_per_newton: float = 1000.0,
        counts_per_newton_metre: float = 20000.0,
        rate_hz: float = 1000.0,
        latency_s: float = 0.0,
        max_failures: int = 3,
    ) -> None:
        protocol.pdo_ids(node_id)  # validates the node id
        if counts_per_newton <= 0 or counts_per_newton_metre <= 0:
            raise ConfigError(f"ft calibration: counts per unit must be positive, got "
                              f"{counts_per_newton} and {counts_per_newton_metre}")
        self.node_id = node_id
        self.counts_per_newton = counts_per_newton
        self.counts_per_newton_metre = counts_per_newton_metre
        period_ms = 1000.0 / rate_hz if rate_hz > 0 else math.inf
        if not 1 <= round(period_ms) <= 1000 or abs(period_ms - round(period_ms)) > 1e-6:
            raise ConfigError(f"ft.rate_hz {rate_hz}: the sensor's sample period is a whole number of "
                              "milliseconds (1 to 1000): 1000, 500, 250, 200, 125, 100 ... Hz")
        self.rate_hz = rate_hz
        self.period_ms = round(period_ms)
        self.latency_ns = int(latency_s * 1e9)
        self.last_emergency: tuple[int, int] | None = None
        self._bus_factory = bus_factory
        self._bus: can.BusABC | None = None
        self._samples: deque[WrenchSample] = deque(maxlen=4096)
        self._sdo_replies: deque[bytes] = deque(maxlen=16)
        super().__init__(max_failures)
        self._open()

    # -- bus -------------------------------------------------------------------------------------

    def _open(self) -> None:
        self._pending_force: protocol.Pdo | None = None
        self._last_counter: int | None = None
        self._last_stamp_ns = 0
        self._sequence = getattr(self, "_sequence", -1)
        try:
            self._bus = self._bus_factory()
        except (can.CanError, OSError, TimeoutError) as err:
            raise DeviceUnavailableError(f"F/T sensor: cannot open the CAN bus: {err}") from err
        try:
            self._set_sample_period()  # before NMT start: PDOs are configured pre-operational
        except SpinemotionError:
            self._close()
            raise
        self._send(*protocol.nmt(protocol.NmtCommand.START, self.node_id))

    def _reopen(self) -> None:
        self._close()
        self._open()

    def _close(self) -> None:
        bus, self._bus = self._bus, None
        if bus is None:
            return
        try:
            bus.send(can.Message(arbitration_id=protocol.NMT,
                                 data=protocol.nmt(protocol.NmtCommand.STOP, self.node_id)[1],
                                 is_extended_id=False))
        except (can.CanError, OSError):
            log.debug("F/T sensor: NMT stop on close failed", exc_info=True)
        finally:
            bus.shutdown()

    def _send(self, arbitration_id: int, data: bytes) -> None:
        if self._bus is None:
            raise DeviceUnavailableError("F/T sensor bus is not open")
        try:
            self._bus.send(can.Message(arbitration_id=arbitration_id, data=data, is_extended_id=False))
        except (can.CanError, OSError) as err:
            raise DeviceUnavailableError(f"F/T sensor: CAN send failed: {err}") from err

    # -- reading ---------------------------------------------------------------------------------

    def _read_internal(self, timeout_s: float) -> WrenchSample:
        deadline = time.monotonic() + timeout_s
        while not self._samples:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                self.counters.timeouts += 1
                raise DeviceTimeoutError(f"F/T sensor node {self.node_id}: no sample within {timeout_s} s")
            self._receive(remaining)
        return self._samples.popleft()

    def _receive(self, timeout_s: float) -> None:
        if self._bus is None:
            raise DeviceUnavailableError("F/T sensor bus is not open")
        try:
            msg = self._bus.recv(timeout=timeout_s)
        except (can.CanError, OSError) as err:
            raise DeviceUnavailableError(f"F/T sensor: CAN receive failed: {err}") from err
        if msg is not None:
            self._handle(msg)

    def _handle(self, msg: can.Message) -> None:
        if msg.is_error_frame:
            self._error_frame(msg)
            return
        arbitration_id = msg.arbitration_id
        if arbitration_id == protocol.SDO_REPLY + self.node_id:
            self._sdo_replies.append(bytes(msg.data))
            return
        if arbitration_id == protocol.EMCY + self.node_id:
            self._emergency(bytes(msg.data))
            return
        try:
            pdo = protocol.decode_pdo(arbitration_id, bytes(msg.data), self.node_id)
        except ProtocolError as err:
            self.counters.malformed += 1
            log.warning("F/T sensor: %s", err)
            return
        if pdo is not None:
            self._pdo(pdo, self._stamp(msg))

    def _stamp(self, msg: can.Message) -> int:
        """The frame's receive time: the interface's timestamp when it reads the host clock."""
        now_ns = time.time_ns()
        stamp_s = msg.timestamp or 0.0
        # a device-relative clock, or a stamp that is no time at all (NaN, inf: socketcand's text): ours
        ok = abs(stamp_s * 1e9 - now_ns) <= 500_000_000  # False for NaN, so int() below never sees one
        return (int(stamp_s * 1e9) if ok else now_ns) - self.latency_ns

    def _pdo(self, pdo: protocol.Pdo, stamp_ns: int) -> None:
        if pdo.kind == "force":
            if self._pending_force is not None:  # its torque half never came
                log.debug("F/T sensor: torque PDO of sample %d lost", self._pending_force.counter)
            self._pending_force = pdo
            return
        force, self._pending_force = self._pending_force, None
        if force is None or force.counter != pdo.counter:
            return  # a torque half without its force half: the counter gap counts it
        self._complete(force, pdo, stamp_ns)

    def _complete(self, force: protocol.Pdo, torque: protocol.Pdo, stamp_ns: int) -> None:
        lost = 0
        if self._last_counter is not None:
            lost = protocol.counter_gap(self._last_counter, force.counter)
            by_time = round((stamp_ns - self._last_stamp_ns) * 1e-9 * self.rate_hz) - 1
            if by_time > TIME_GAP_LIMIT:
                lost = by_time
        self.counters.missing += lost
        self._sequence += 1 + lost
        self._last_counter, self._last_stamp_ns = force.counter, stamp_ns
        status = force.status | torque.status
        self._samples.append(WrenchSample(
            stamp_ns=stamp_ns, sequence=self._sequence, counter=force.counter,
            force=protocol.to_si(force.counts, self.counts_per_newton),
            torque=protocol.to_si(torque.counts, self.counts_per_newton_metre),
            status=status, valid=not status & protocol.INVALID,
        ))

    def _error_frame(self, msg: can.Message) -> None:
        self.counters.bus_errors += 1
        if msg.arbitration_id & protocol.CAN_ERR_BUSOFF:
            self.counters.bus_off += 1
            self.mark_failed()
            raise CanBusOff(f"F/T sensor: CAN bus-off (error frame {msg.arbitration_id:#x})")
        log.warning("F/T sensor: CAN error frame %#x", msg.arbitration_id)

    def _emergency(self, data: bytes) -> None:
        try:
            code, register = protocol.decode_emcy(data)
        except ProtocolError as err:
            self.counters.malformed += 1
            log.warning("F/T sensor: %s", err)
            return
        self.counters.emergencies += 1
        self.last_emergency = (code, register)
        if code:
            log.warning("F/T sensor EMCY: error code %#06x, register %#04x", code, register)
        else:
            log.info("F/T sensor EMCY: error cleared")

    # -- commands --------------------------------------------------------------------------------

    def tare(self, timeout_s: float = 0.5) -> None:
        """Bias: SDO write 1 to 0x2000/1; DeviceTimeoutError if unanswered, DeviceOperationError
        on an SDO abort. Samples arriving meanwhile are kept for `read()`."""
        self._sdo_write(protocol.tare_request(self.node_id), "tare", timeout_s)

    def _set_sample_period(self, timeout_s: float = 0.5) -> None:
        """The PDOs' event timer to 1 / rate_hz (the sensor boots at 1 ms: nothing to write then)."""
        if self.period_ms == 1:
            return
        for request in protocol.event_timer_requests(self.node_id, self.period_ms):
            self._sdo_write(request, f"a sample period of {self.period_ms} ms", timeout_s)

    def _sdo_write(self, request: tuple[int, bytes], what: str, timeout_s: float) -> None:
        cob_id, data = request
        index, sub, _ = protocol.decode_sdo_download(data)  # the object the reply must name
        self._sdo_replies.clear()
        self._send(cob_id, data)
        deadline = time.monotonic() + timeout_s
        while not self._sdo_replies:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                raise DeviceTimeoutError(
                    f"F/T sensor node {self.node_id}: no answer to {what} in {timeout_s} s")
            self._receive(remaining)
        ok, abort = protocol.decode_sdo_reply(self._sdo_replies.popleft(), index, sub)
        if not ok:
            raise DeviceOperationError(
                f"F/T sensor refused {what} (object {index:#06x}/{sub}): SDO abort code {abort:#010x}")
