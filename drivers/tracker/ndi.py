"""NDI Polaris/Vega over the Combined API, through pyserial: a serial device (USB-serial, a pty) or
`socket://host:8765` for a Vega on Ethernet, with one code path.

Start-up (as NDI's guide and PLUS do it): open at 9600 8N1, INIT (a serial break resets a tracker
left at another baud rate), COMM to the configured baud (serial only), load passive tool
definitions (PHRQ + PVWR), free, initialise and enable every port handle (PHSR 01/02/03, PHF,
PINIT, PENA), map handles to the configured tools, TSTART. Then one TX or BX per frame.
"""

from __future__ import annotations

import logging
import termios
import time
from dataclasses import dataclass
from pathlib import Path

import serial

from spinemotion.drivers.tracker import protocol
from spinemotion.drivers.tracker.base import ToolPose, Tracker, TrackerFrame
from spinemotion.errors import (
    ConfigError,
    DeviceInitError,
    DeviceOperationError,
    DeviceTimeoutError,
    DeviceUnavailableError,
    ProtocolError,
)

log = logging.getLogger(__name__)
# what a port that went away raises: a pty's tcflush gives termios.error, which is no OSError
PORT_ERRORS = (serial.SerialException, OSError, termios.error)

START_BAUD = 9600
PVWR_CHUNK = 64  # bytes of tool definition per PVWR


@dataclass(frozen=True)
class ToolSpec:
    """A tool to track: fixed `port_handle` (2 hex), a `rom_file` to load, or neither (PHSR order)."""

    name: str
    port_handle: str | None = None
    rom_file: Path | None = None


class NdiTracker(Tracker):
    """Combined API tracker; `read_frame()` polls one TX (`reply_format="tx"`) or BX frame."""

    def __init__(
        self,
        url: str,
        tools: list[ToolSpec],
        baud: int = 115200,
        reply_format: str = "bx",
        timeout_s: float = 0.5,
        latency_s: float = 0.0,
        max_failures: int = 3,
    ) -> None:
        if reply_format not in ("tx", "bx"):
            raise ConfigError(f"tracker reply_format {reply_format!r}: expected 'tx' or 'bx'")
        if baud not in protocol.BAUD_CODES:
            raise ConfigError(f"tracker.baud {baud}: NDI trackers take {sorted(protocol.BAUD_CODES)}")
        self.url = url
        self.tools = list(tools)
        self.baud = baud
        self.reply_format = reply_format
        self.timeout_s = timeout_s
        self.latency_ns = int(latency_s * 1e9)
        self.api_revision = ""
        self._port: serial.SerialBase | None = None
        self._handles: dict[str, str] = {}   # handle -> tool name
        self._start_up()
        super().__init__([t.name for t in tools], max_failures)

    @property
    def is_serial(self) -> bool:
        return "://" not in self.url

    @property
    def handles(self) -> dict[str, str]:
        """Tool name -> port handle, as mapped at start-up."""
        return {name: handle for handle, name in self._handles.items()}

    # -- start-up --------------------------------------------------------------------------------

    def _start_up(self) -> None:
        self._open_port()
        try:
            self._initialise()
            self._load_tool_definitions()
            self._enable_handles()
            self._map_handles()
            self.command("TSTART")
        except DeviceOperationError as err:
            self._close()
            raise DeviceInitError(f"tracker {self.url}: start-up failed: {err}") from err
        except BaseException:
            self._close()
            raise

    def _open_port(self) -> None:
        try:
            self._port = serial.serial_for_url(self.url, baudrate=START_BAUD, timeout=self.timeout_s,
                                               write_timeout=self.timeout_s)
        except (serial.SerialException, OSError, ValueError) as err:
            raise DeviceUnavailableError(f"tracker {self.url}: cannot open: {err}") from err

    def _initialise(self) -> None:
        try:
            self.command("INIT")
        except DeviceTimeoutError:
            if not self.is_serial:
                raise
            # A tracker left at another baud rate answers nothing at 9600: a break resets it.
            log.info("tracker %s: no answer to INIT at 9600; sending a serial break", self.url)
            self._port.send_break(0.25)
            self._read_ascii("RESET")
            self.command("INIT")
        self.api_revision = self.command("APIREV")
        if self.is_serial and self.baud != START_BAUD:
            self.command("COMM", protocol.comm_params(self.baud))
            time.sleep(0.1)  # the tracker switches after its OKAY; NDI asks hosts to wait
            self._port.baudrate = self.baud
            self.command("APIREV")  # proves the new rate works

    def _load_tool_definitions(self) -> None:
        for tool in self.tools:
            if tool.rom_file is None:
                continue
            try:
                rom = Path(tool.rom_file).read_bytes()
            except OSError as err:
                raise DeviceInitError(f"tool {tool.name}: cannot read {tool.rom_file}: {err}") from err
            handle = self.command("PHRQ", "********" + "*" + "1" + "**" + "**")[:2]
            rom += b"\0" * (-len(rom) % PVWR_CHUNK)
            for address in range(0, len(rom), PVWR_CHUNK):
                chunk = rom[address:address + PVWR_CHUNK].hex().upper()
                self.command("PVWR", f"{handle}{address:04X}{chunk}")
            self._handles[handle] = tool.name

    def _enable_handles(self) -> None:
        for handle, _ in protocol.parse_phsr(self.command("PHSR", "01")):
            self.command("PHF", handle)
        for handle, _ in protocol.parse_phsr(self.command("PHSR", "02")):
            self.command("PINIT", handle)
        for handle, _ in protocol.parse_phsr(self.command("PHSR", "03")):
            self.command("PENA", f"{handle}D")

    def _map_handles(self) -> None:
        enabled = [h for h, _ in protocol.parse_phsr(self.command("PHSR", "04"))]
        for tool in self.tools:
            if tool.port_handle is not None:
                if tool.port_handle.upper() not in enabled:
                    raise DeviceInitError(f"tool {tool.name}: handle {tool.port_handle} is not enabled "
                                          f"(enabled: {enabled})")
                self._handles[tool.port_handle.upper()] = tool.name
        free = [h for h in enabled if h not in self._handles]
        for tool in self.tools:
            if tool.name in self._handles.values():
                continue
            if not free:
                raise DeviceInitError(f"tool {tool.name}: no enabled port handle left (enabled: {enabled})")
            self._handles[free.pop(0)] = tool.name
        log.info("tracker %s: handles %s", self.url, self.handles)

    # -- commands --------------------------------------------------------------------------------

    def command(self, name: str, params: str = "") -> str:
        """Sends one ASCII command and returns its checked reply text (NdiError for ERRORxx)."""
        self._send(name, params)
        return self._read_ascii(name)

    def _send(self, name: str, params: str) -> None:
        port = self._require_port()
        try:
            port.reset_input_buffer()  # a late reply to a timed-out command must not pass as this one's
            port.write(protocol.encode_command(name, params))
        except PORT_ERRORS as err:
            raise DeviceUnavailableError(f"tracker {self.url}: write failed: {err}") from err

    def _read_ascii(self, name: str) -> str:
        raw = self._read_until_cr(name)
        return protocol.decode_reply(raw, name)

    def _read_until_cr(self, name: str) -> bytes:
        try:
            raw = self._require_port().read_until(protocol.CR)
        except PORT_ERRORS as err:
            raise DeviceUnavailableError(f"tracker {self.url}: read failed: {err}") from err
        if not raw.endswith(protocol.CR):
            raise DeviceTimeoutError(f"tracker {self.url}: no complete reply to {name} within "
                                     f"{self.timeout_s} s (got {raw[:20]!r})")
        return raw

    def _read_exact(self, n: int, name: str) -> bytes:
        try:
            data = self._require_port().read(n)
        except PORT_ERRORS as err:
            raise DeviceUnavailableError(f"tracker {self.url}: read failed: {err}") from err
        if len(data) != n:
            raise DeviceTimeoutError(f"tracker {self.url}: {name} reply cut short ({len(data)}/{n} bytes)")
        return data

    def _require_port(self) -> serial.SerialBase:
        if self._port is None:
            raise DeviceUnavailableError(f"tracker {self.url} is not open")
        return self._port

    # -- tracking --------------------------------------------------------------------------------

    def _read_frame_internal(self) -> TrackerFrame:
        option = f"{protocol.REPLY_TRANSFORMS | protocol.REPLY_ALL_TRANSFORMS:04X}"
        stamp_ns = time.time_ns() - self.latency_ns
        try:
            reply = self._poll(option)
        except ProtocolError:
            self.counters.crc_errors += 1
            raise
        except DeviceTimeoutError:
            self.counters.timeouts += 1
            raise
        except protocol.NdiError:
            self.counters.device_errors += 1
            raise
        return self._frame(reply, stamp_ns)

    def _poll(self, option: str) -> protocol.TrackingReply:
        if self.reply_format == "tx":
            self._send("TX", option)
            return protocol.parse_tx(self._read_ascii("TX"))
        self._send("BX", option)
        head = self._read_exact(6, "BX")
        if head[:2] != protocol.BX_START:
            # An ASCII reply (ERRORxx) to BX: read the rest of the line and decode it as such.
            protocol.decode_reply(head + self._read_until_cr("BX"), "BX")
            raise ProtocolError(f"tracker {self.url}: BX answered in ASCII: {head!r}")
        length = protocol.bx_header_length(head)
        return protocol.parse_bx(self._read_exact(length + 2, "BX"))

    def _frame(self, reply: protocol.TrackingReply, stamp_ns: int) -> TrackerFrame:
        by_name: dict[str, ToolPose] = {}
        for reading in reply.tools:
            name = self._handles.get(reading.handle)
            if name is None:
                continue
            by_name[name] = ToolPose(name, reading.handle, reading.state, reading.T_O_T,
                                     reading.rms_error, reading.port_status)
        missing = [n for n in self.tool_names if n not in by_name]
        if missing:
            raise ProtocolError(f"tracker {self.url}: reply lacks tools {missing}")
        tools = [by_name[n] for n in self.tool_names]
        return TrackerFrame(stamp_ns, reply.frame_number, tools, reply.system_status)

    # -- lifecycle -------------------------------------------------------------------------------

    def _reconnect(self) -> None:
        self._close()
        self._handles = {}
        self._start_up()

    def _close(self) -> None:
        port, self._port = self._port, None
        if port is None:
            return
        try:
            if port.is_open:
                port.reset_input_buffer()
                port.write(protocol.encode_command("TSTOP"))
                port.read_until(protocol.CR)
        except PORT_ERRORS:
            log.debug("tracker %s: TSTOP on close failed (device gone?)", self.url, exc_info=True)
        finally:
            port.close()
