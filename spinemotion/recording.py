"""MCAP recording and replay of the bus.

The recorder stores every sample's payload bytes exactly as they were published, on a channel named
by its key, with the protobuf schema (a FileDescriptorSet) named by the sample's encoding, so a
recording opens in Foxglove and in the `mcap` reader. Writing happens in its own thread: a slow disk
never stalls Zenoh's callbacks. Chunks are zstd-compressed; a recorder killed mid-session loses at
most the chunk it was filling.
"""

from __future__ import annotations

import contextlib
import errno
import logging
import queue
import struct
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO

from google.protobuf.message import DecodeError
from mcap.data_stream import RecordBuilder
from mcap.reader import make_reader
from mcap.records import ChunkIndex
from mcap.writer import CompressionType, Writer

from spinemotion.bus import Bus, RawSample
from spinemotion.config import RigConfig
from spinemotion.errors import BusError, SpinemotionError
from spinemotion.foxglove_view import companion
from spinemotion.memtrace import release_freed_heap
from spinemotion.msgs import MESSAGE_TYPES, descriptor_set

log = logging.getLogger(__name__)

CHUNK_SIZE = 1024 * 1024
# What may wait for the writer thread: ~8 s of the mock rig's stream (frames ~2 MB/s). A writer starved
# of CPU for longer drops (and counts) new samples rather than grow: bounded by count alone (10 000
# samples) the queue could hold ~650 MB of frames. (A 30-minute soak's recorder grew 21 MB on a starved
# VM; its queue depth was not measured then: health now has `queued_kb` and `max_queued_kb`.)
MAX_QUEUE_BYTES = 16 * 1024 * 1024
FOXGLOVE_TOPIC = "/foxglove"
# A backlog this big that has drained is handed back to the OS (`release_freed_heap`)
TRIM_AFTER_BYTES = 2 * 1024 * 1024
# The writer sleeps this long whenever it has emptied the queue, then writes what came meanwhile:
# woken for every sample (~800/s on the mock rig) its thread cost more in wake-ups than in writing.
WRITER_IDLE_S = 0.02


class RecordingError(SpinemotionError):
    """A recording cannot be written or read (path, disk, corrupt file)."""


def os_cause(err: OSError) -> str:
    """'No space left on device (ENOSPC)': the cause an operator can act on, with its errno name."""
    name = errno.errorcode.get(err.errno or 0)
    return f"{err.strerror or err}" + (f" ({name})" if name else "")


def unused_path(path: Path) -> Path:
    """`path`, or `stem-1.mcap`, `stem-2.mcap`… when it exists: a recording is never overwritten."""
    path = Path(path)
    candidate, n = path, 0
    while candidate.exists():
        n += 1
        candidate = path.with_name(f"{path.stem}-{n}{path.suffix}")
    return candidate


class _WriteThrough:
    """A file whose every write reaches the kernel at once, so a finished chunk survives SIGKILL.

    The MCAP writer keeps the open chunk in memory and writes each finished chunk in a few calls;
    flushing those (it would wrap a raw file in its own buffer) bounds a crash's loss to the open chunk.
    """

    def __init__(self, file: BinaryIO) -> None:
        self._file = file

    def write(self, data: bytes) -> int:
        written = self._file.write(data)
        self._file.flush()
        return written

    def tell(self) -> int:
        return self._file.tell()

    def flush(self) -> None:
        self._file.flush()

    def close(self) -> None:
        self._file.close()


@dataclass(frozen=True, slots=True)
class PackedRecord:
    """One record already serialized: the writer's summary writes it as it is."""

    data: bytes

    def write(self, stream: RecordBuilder) -> None:
        stream.write(self.data)


class PackedChunkIndexes:
    """The writer's chunk indexes, kept until the summary, as their serialized records in one buffer.

    mcap's Writer keeps a ChunkIndex object per chunk until `finish()`, with a dict of channel ->
    message-index offset: ~2.2 kB of Python objects for a chunk of ~20 channels, at the soak's ~3
    chunks/s (1 MB each) most of the recorder's linear growth (issue 10). Its record is ~300 bytes, and
    the summary gets the same bytes either way.
    """

    def __init__(self) -> None:
        self._buffer = bytearray()
        self._count = 0

    def append(self, index: ChunkIndex) -> None:
        builder = RecordBuilder()
        index.write(builder)
        self._buffer += builder.end()
        self._count += 1

    def __len__(self) -> int:
        return self._count

    def __iter__(self) -> Iterator[PackedRecord]:
        offset = 0
        while offset < len(self._buffer):
            (length,) = struct.unpack_from("<Q", self._buffer, offset + 1)  # after the opcode byte
            end = offset + 9 + length
            yield PackedRecord(bytes(self._buffer[offset:end]))
            offset = end


def pack_chunk_indexes(writer: Writer) -> bool:
    """Has `writer` keep its chunk indexes packed (PackedChunkIndexes); False, with a warning, when
    this mcap version keeps them elsewhere (the file is the same either way, only bigger in memory)."""
    attr = "_Writer__chunk_indices"  # mcap 1.x: a list it appends to and iterates in finish()
    if getattr(writer, attr, None) != []:
        log.warning("mcap Writer without a chunk index list: its indexes stay ~2 kB per chunk")
        return False
    setattr(writer, attr, PackedChunkIndexes())
    return True


class McapSink:
    """Writes raw samples to one MCAP file; registers each schema and channel on first sight.

    An existing file is never overwritten (a restarted recorder must not lose the first part of a
    session): the sink then writes to the next unused name, and `path` says which.
    """

    def __init__(self, path: Path, chunk_size: int = CHUNK_SIZE) -> None:
        self.path = unused_path(path)
        # mkdir reports a file in the way as EEXIST ("File exists"): name the file instead
        blocker = next((p for p in self.path.parents if p.exists() and not p.is_dir()), None)
        if blocker is not None:
            raise RecordingError(f"{self.path}: cannot open for recording: {blocker} is a file, not a folder")
        try:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._file = _WriteThrough(open(self.path, "xb"))  # noqa: SIM115  (closed in close())
        except OSError as err:
            raise RecordingError(f"{self.path}: cannot open for recording: {os_cause(err)}") from err
        self._writer = Writer(self._file, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        pack_chunk_indexes(self._writer)
        try:
            self._writer.start(profile="protobuf", library="spinemotion")
        except OSError as err:
            with contextlib.suppress(OSError):
                self._file.close()
            raise RecordingError(f"{self.path}: cannot write the header: {os_cause(err)}") from err
        self._schemas: dict[str | None, int] = {}
        self._channels: dict[str, int] = {}
        self.messages = 0
        self.unknown_schemas: set[str] = set()

    def _schema_id(self, schema: str | None) -> int:
        if schema not in self._schemas:
            if schema in MESSAGE_TYPES:
                self._schemas[schema] = self._writer.register_schema(
                    name=schema, encoding="protobuf", data=descriptor_set(schema)
                )
            else:
                if schema is not None:
                    self.unknown_schemas.add(schema)
                    log.warning("recording %s payloads without a schema (unknown message type)", schema)
                self._schemas[schema] = 0
        return self._schemas[schema]

    def write(self, sample: RawSample, publish_ns: int | None = None) -> None:
        channel_id = self._channels.get(sample.key)
        if channel_id is None:
            schema_id = self._schema_id(sample.schema)
            channel_id = self._writer.register_channel(
                topic=sample.key, message_encoding="protobuf" if schema_id else "", schema_id=schema_id
            )
            self._channels[sample.key] = channel_id
        self._writer.add_message(
            channel_id=channel_id, log_time=sample.received_ns,
            publish_time=publish_ns or sample.received_ns, data=sample.payload, sequence=self.messages,
        )
        self.messages += 1

    def close(self) -> None:
        """Writes the summary and closes; RecordingError (the file closed all the same) when the disk
        refuses the last chunk or the summary."""
        try:
            self._writer.finish()
        except OSError as err:
            raise RecordingError(f"{self.path}: cannot finish the recording: {os_cause(err)}") from err
        finally:
            with contextlib.suppress(OSError):  # a full disk refuses the buffered rest too
                self._file.close()


class Recorder:
    """Subscribes to a key expression and records it in a writer thread until `close()`.

    With `foxglove=True`, streams that have a Foxglove view (images, transforms) also get a companion
    channel `/foxglove/<node>/<stream>` in Foxglove's own schema, so the file shows images and a 3D
    scene in Foxglove; replay skips those channels.
    """

    def __init__(self, bus: Bus, path: Path, key_expr: str | None = None, max_queue: int = 10000,
                 max_queue_bytes: int = MAX_QUEUE_BYTES, foxglove: bool = True) -> None:
        self.sink = McapSink(path)
        self.key_expr = key_expr or bus.keys.all()
        self.foxglove = foxglove
        self.max_queue_bytes = max_queue_bytes
        self.queued_bytes = 0        # payload bytes waiting for the writer thread
        self.max_queued_bytes = 0    # the most that ever waited
        self._backlog_bytes = 0      # the most that waited since the heap was last trimmed
        self.heap_trims = 0
        self._bytes_lock = threading.Lock()
        self.dropped = 0             # the queue was full (the writer slower than the bus)
        self.write_errors = 0
        self.dropped_after_error = 0  # not written: the file stopped taking writes
        self.view_errors = 0
        self.error: str | None = None  # why the recording stopped, naming the file and the cause
        self._keys = bus.keys
        self._queue: queue.Queue[RawSample | None] = queue.Queue(maxsize=max_queue)
        self._thread = threading.Thread(target=self._drain, name="mcap-writer", daemon=True)
        self._thread.start()
        self._sub = bus.subscribe_raw(self.key_expr, self._enqueue)

    def _enqueue(self, sample: RawSample) -> None:
        size = len(sample.payload)
        with self._bytes_lock:
            if self.queued_bytes + size > self.max_queue_bytes:
                self.dropped += 1
                return
            try:
                self._queue.put_nowait(sample)
            except queue.Full:
                self.dropped += 1
                return
            self.queued_bytes += size
            self.max_queued_bytes = max(self.max_queued_bytes, self.queued_bytes)
            self._backlog_bytes = max(self._backlog_bytes, self.queued_bytes)

    def _drain(self) -> None:
        while (sample := self._queue.get()) is not None:
            with self._bytes_lock:
                self.queued_bytes -= len(sample.payload)
            if self.error is not None:
                self.dropped_after_error += 1
                continue
            try:
                self.sink.write(sample)
                if self.foxglove:
                    self._write_view(sample)
            except (OSError, ValueError) as err:
                self._failed(err)
            if self._queue.empty():
                if self._backlog_bytes >= TRIM_AFTER_BYTES:
                    self._backlog_bytes = 0
                    self.heap_trims += release_freed_heap()
                time.sleep(WRITER_IDLE_S)

    def _failed(self, err: Exception) -> None:
        """The first failed write ends the recording: a chunk torn by a full disk cannot be continued
        (the writer would append after the tear), and what came before stays recoverable."""
        self.write_errors += 1
        cause = os_cause(err) if isinstance(err, OSError) else f"{type(err).__name__}: {err}"
        self.error = (f"{self.sink.path}: write failed after {self.sink.messages} messages: {cause}; "
                      "recording stopped (later samples are dropped and counted), "
                      "`spinemotion recover` reads what was written")
        log.error("%s", self.error)

    def counters(self) -> dict[str, int]:
        """For the recorder node's health."""
        return {"recorded": self.sink.messages, "dropped": self.dropped, "write_errors": self.write_errors,
                "dropped_after_error": self.dropped_after_error, "view_errors": self.view_errors,
                "queued": self._queue.qsize(), "queued_kb": self.queued_bytes // 1024,
                "max_queued_kb": self.max_queued_bytes // 1024, "heap_trims": self.heap_trims}

    def _write_view(self, sample: RawSample) -> None:
        try:
            parsed = self._keys.parse(sample.key)
            stream = f"{parsed.node}/{parsed.stream}"
            view = companion(stream, sample.payload)
        except (BusError, DecodeError):
            self.view_errors += 1
            return
        if view is not None:
            self.sink.write(RawSample(f"{FOXGLOVE_TOPIC}/{stream}", view.SerializeToString(),
                                      view.DESCRIPTOR.full_name, sample.received_ns))

    @property
    def messages(self) -> int:
        return self.sink.messages

    def close(self) -> None:
        """Stops and finishes the file; after a write error the torn file is left as it is (closing
        never raises: the error is in `error` and the counters)."""
        self._sub.undeclare()  # type: ignore[attr-defined]
        self._queue.put(None)
        self._thread.join(timeout=10.0)
        try:
            self.sink.close()
        except RecordingError as err:
            self.write_errors += 1
            self.error = self.error or str(err)
            log.error("%s", err)


@dataclass
class RecordedMessage:
    topic: str
    schema: str | None
    log_time_ns: int
    publish_time_ns: int
    data: bytes


def read_recording(path: Path) -> Iterator[RecordedMessage]:
    """Every message of an MCAP file in log-time order."""
    try:
        stream = open(path, "rb")  # noqa: SIM115  (closed below)
    except OSError as err:
        raise RecordingError(f"{path}: cannot open recording: {err.strerror or err}") from err
    with stream:
        try:
            for schema, channel, message in make_reader(stream).iter_messages(log_time_order=True):
                yield RecordedMessage(
                    topic=channel.topic, schema=schema.name if schema else None,
                    log_time_ns=message.log_time, publish_time_ns=message.publish_time, data=message.data,
                )
        except Exception as err:  # the mcap reader raises several types for a damaged file
            if isinstance(err, RecordingError):
                raise
            raise RecordingError(f"{path}: cannot read recording: {type(err).__name__}: {err}") from err


def message_count(path: Path) -> int | None:
    """Messages in a recording, from its summary (None when it has none, e.g. after a crash)."""
    try:
        with open(path, "rb") as stream:
            summary = make_reader(stream).get_summary()
    except Exception:  # no summary or a damaged file: the caller reads the messages instead
        return None
    return summary.statistics.message_count if summary and summary.statistics else None


@dataclass
class RecoveryReport:
    source: Path
    out: Path
    messages: int
    channels: int
    complete: bool          # the source had its summary (it was closed properly)
    error: str              # why reading stopped early, if it did


def recover(source: Path, out: Path) -> RecoveryReport:
    """Copies every message that a damaged or unfinished recording still holds into a sound file.

    A recorder killed mid-session leaves complete chunks followed by a torn one and no summary; the
    streaming reader walks the records in file order (decompressing chunks) until the tear, and the
    copy gets a proper summary so any MCAP tool opens it.
    """
    from mcap.records import Channel, Footer, Message, Schema
    from mcap.stream_reader import StreamReader

    try:
        stream = open(source, "rb")  # noqa: SIM115  (closed below)
    except OSError as err:
        raise RecordingError(f"{source}: cannot open recording: {err.strerror or err}") from err
    sink = McapSink(out)
    schemas: dict[int, Schema] = {}
    channels: dict[int, Channel] = {}
    complete, error = False, ""
    try:
        for record in StreamReader(stream, validate_crcs=True).records:
            if isinstance(record, Schema):
                schemas[record.id] = record
            elif isinstance(record, Channel):
                channels[record.id] = record
            elif isinstance(record, Message) and record.channel_id in channels:
                channel = channels[record.channel_id]
                schema = schemas.get(channel.schema_id)
                sink.write(RawSample(channel.topic, record.data, schema.name if schema else None,
                                     record.log_time), publish_ns=record.publish_time)
            elif isinstance(record, Footer):
                complete = True
    except Exception as err:  # McapError, EOFError, struct.error, or a decompressor's error at the tear
        error = f"{type(err).__name__}: {err}"
    finally:
        stream.close()
        sink.close()
    return RecoveryReport(source, sink.path, sink.messages, len(channels), complete, error)


def replay(bus: Bus, path: Path, rate: float = 1.0, stop: threading.Event | None = None,
           on_message: Callable[[RecordedMessage], None] | None = None) -> int:
    """Republishes a recording with its original timing (scaled by `rate`); returns messages sent."""
    if rate <= 0:
        raise ValueError("replay rate must be positive")
    sent = 0
    start_wall = time.monotonic()
    first_log: int | None = None
    for msg in read_recording(path):
        if stop is not None and stop.is_set():
            break
        if msg.topic.startswith(FOXGLOVE_TOPIC):
            continue  # views of other channels, not bus traffic
        if first_log is None:
            first_log = msg.log_time_ns
        due = start_wall + (msg.log_time_ns - first_log) / 1e9 / rate
        delay = due - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        bus.put_raw(msg.topic, msg.data, msg.schema)
        sent += 1
        if on_message is not None:
            on_message(msg)
    return sent


def run_node(config: RigConfig, name: str, stop: threading.Event) -> None:
    """The recorder as a node of the graph: args `out` (path) and `keys` (key expression)."""
    from spinemotion.node import NodeRuntime

    args = config.node(name).args if any(n.name == name for n in config.nodes) else {}
    out = Path(args.get("out", "runs/session.mcap"))
    holder: list[Recorder] = []
    open_errors = [0]

    def counters() -> dict[str, int]:
        return {**(holder[0].counters() if holder else {}), "open_errors": open_errors[0]}

    with NodeRuntime(config, name, counters) as runtime:
        try:
            holder.append(Recorder(runtime.bus, out, args.get("keys")))
        except RecordingError as err:
            # The session goes on without a recording: the node stays up and its health says why
            # (exiting would only have the launcher restart it into the same error).
            open_errors[0] += 1
            runtime.status, runtime.message = "error", str(err)
            log.error("%s: %s", name, err)
            stop.wait()
            return
        recorder = holder[0]
        runtime.status = "ok"
        try:
            while not stop.wait(0.2):
                if recorder.error is not None and runtime.status != "error":
                    runtime.status, runtime.message = "error", recorder.error
        finally:
            recorder.close()
            if recorder.error is not None:
                runtime.status, runtime.message = "error", recorder.error
            log.info("%s: %d messages in %s", name, recorder.messages, recorder.sink.path)
