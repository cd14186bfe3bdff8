"""The Zenoh bus: sessions from config, typed protobuf publishers and subscribers, command queries
with request/reply and a timeout, and a liveliness token per node.

Payloads are protobuf; the encoding of every sample is `application/protobuf;<full message name>`,
so a recorder or monitor knows each payload's schema without a table. A payload that fails to
decode, or carries another schema than the subscriber expects, is logged (rate-limited), counted
and dropped: a bad peer never takes a subscriber down.
"""

from __future__ import annotations

import json
import logging
import queue
import socket
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Generic, TypeVar

import zenoh
from google.protobuf.message import DecodeError, Message

from spinemotion.config import RigConfig, ZenohSettings
from spinemotion.errors import BusError, CommandRejected, DeviceTimeoutError
from spinemotion.keys import ROOT, KeyLayout

log = logging.getLogger(__name__)
CALL_RETRY_S = 0.05  # between the tries of a command query that nothing served yet
NO_ROUTE_WAIT_S = 3.0  # how long a call waits for a route to the key to appear (a dead node fails fast)

M = TypeVar("M", bound=Message)
Req = TypeVar("Req", bound=Message)
Rep = TypeVar("Rep", bound=Message)

PROTOBUF = "application/protobuf"
MAX_SCHEMA_BYTES = 255  # Zenoh 1.10 panics (and poisons the link) sending a longer encoding schema


def encoding_for(msg_type: type[Message]) -> zenoh.Encoding:
    return zenoh.Encoding.APPLICATION_PROTOBUF.with_schema(msg_type.DESCRIPTOR.full_name)


def schema_of(encoding: zenoh.Encoding | str) -> str | None:
    """The message name of a protobuf encoding string, None for other encodings."""
    text = str(encoding)
    prefix, _, schema = text.partition(";")
    return schema or None if prefix == PROTOBUF else None


def free_port() -> int:
    """An unused TCP port on loopback (for tests and benches that need their own hub)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def zenoh_config(settings: ZenohSettings, listen: list[str], connect: list[str]) -> zenoh.Config:
    """The Zenoh config of a session: from `config_file` if given, else built; `overrides` last."""
    if settings.config_file is not None:
        try:
            conf = zenoh.Config.from_file(str(settings.config_file))
        except Exception as err:  # zenoh raises its own ZError with the parser's message
            raise BusError(f"{settings.config_file}: cannot load Zenoh config: {err}") from err
    else:
        conf = zenoh.Config()
        conf.insert_json5("mode", json.dumps(settings.mode))
        conf.insert_json5("listen/endpoints", json.dumps(listen))
        conf.insert_json5("connect/endpoints", json.dumps(connect))
        conf.insert_json5("scouting/multicast/enabled", json.dumps(settings.multicast_scouting))
    for path, value in settings.overrides.items():
        try:
            conf.insert_json5(path, json.dumps(value))
        except Exception as err:
            raise BusError(f"Zenoh config override {path}={value!r} refused: {err}") from err
    return conf


def open_session(settings: ZenohSettings) -> zenoh.Session:
    """Opens a session: binds the hub if it is free, else joins it from an ephemeral loopback port."""
    if settings.config_file is not None:
        try:
            return zenoh.open(zenoh_config(settings, [], []))
        except zenoh.ZError as err:
            raise BusError(f"cannot open a Zenoh session with {settings.config_file}: {err}") from err
    extra = [e for e in settings.connect if e != settings.hub]
    if settings.mode == "peer":
        try:
            return zenoh.open(zenoh_config(settings, [settings.hub], extra))
        except zenoh.ZError as err:
            log.debug("hub %s taken (%s); joining it", settings.hub, err)
    host = settings.hub.split("/", 1)[1].rsplit(":", 1)[0]
    listen = [f"tcp/{host}:0"] if settings.mode == "peer" else []
    try:
        return zenoh.open(zenoh_config(settings, listen, [settings.hub, *extra]))
    except zenoh.ZError as err:
        raise BusError(f"cannot open a Zenoh session joining {settings.hub}: {err}") from err


@dataclass
class Counters:
    """What a bus did; published in the node's health and checked by tests."""

    published: int = 0
    received: int = 0
    decode_errors: int = 0
    schema_mismatches: int = 0
    callback_errors: int = 0
    queries_served: int = 0
    query_errors: int = 0

    def as_dict(self) -> dict[str, int]:
        return dict(self.__dict__)


class _RateLimitedLog:
    def __init__(self, period_s: float = 5.0) -> None:
        self.period_s = period_s
        self._last: dict[str, float] = {}

    def warning(self, key: str, msg: str, *args: object) -> None:
        now = time.monotonic()
        if now - self._last.get(key, -1e9) >= self.period_s:
            self._last[key] = now
            log.warning(msg, *args)


class Publisher(Generic[M]):
    """Publishes one message type on one key."""

    def __init__(self, bus: Bus, key: str, msg_type: type[M]) -> None:
        self.key = key
        self.msg_type = msg_type
        self._bus = bus
        self._pub = bus.session.declare_publisher(key, encoding=encoding_for(msg_type))

    def put(self, msg: M) -> None:
        if not isinstance(msg, self.msg_type):
            raise BusError(f"{self.key}: expected {self.msg_type.__name__}, got {type(msg).__name__}")
        self._pub.put(msg.SerializeToString())
        self._bus.counters.published += 1

    def undeclare(self) -> None:
        self._pub.undeclare()


class Subscriber(Generic[M]):
    """Decodes one message type from a key expression.

    With a callback, it is called in Zenoh's thread for each message (keep it short). Without one,
    messages wait in a bounded queue (oldest dropped first, and counted) for `get()`, and `latest()`
    always holds the newest.
    """

    def __init__(
        self,
        bus: Bus,
        key_expr: str,
        msg_type: type[M],
        callback: Callable[[M], None] | None = None,
        maxlen: int = 1000,
    ) -> None:
        self.key_expr = key_expr
        self.msg_type = msg_type
        self.received = 0
        self.dropped = 0
        self._bus = bus
        self._callback = callback
        self._schema = msg_type.DESCRIPTOR.full_name
        self._queue: deque[M] = deque(maxlen=maxlen)
        self._ready = threading.Condition()
        self._latest: M | None = None
        self._sub = bus.session.declare_subscriber(key_expr, self._on_sample)

    def _on_sample(self, sample: zenoh.Sample) -> None:
        msg = _decode(self._bus, sample, self.msg_type)
        if msg is None:
            return
        counters = self._bus.counters
        self.received += 1
        self._latest = msg
        if self._callback is not None:
            try:
                self._callback(msg)
            except Exception:
                counters.callback_errors += 1
                log.exception("%s: subscriber callback failed", sample.key_expr)
            return
        with self._ready:
            if len(self._queue) == self._queue.maxlen:
                self.dropped += 1
            self._queue.append(msg)
            self._ready.notify()

    def get(self, timeout_s: float | None = None) -> M:
        """The oldest queued message; DeviceTimeoutError when none arrives in time."""
        with self._ready:
            if not self._ready.wait_for(lambda: self._queue, timeout=timeout_s):
                raise DeviceTimeoutError(f"no {self._schema} on {self.key_expr} within {timeout_s} s")
            return self._queue.popleft()

    def latest(self) -> M | None:
        return self._latest

    def undeclare(self) -> None:
        self._sub.undeclare()


def _decode(bus: Bus, sample: zenoh.Sample, msg_type: type[M]) -> M | None:
    """The sample's message, or None when its schema or bytes are not `msg_type`'s (counted, and
    logged at most every few seconds per key)."""
    counters = bus.counters
    key = str(sample.key_expr)
    expected = msg_type.DESCRIPTOR.full_name
    schema = schema_of(sample.encoding)
    if schema is not None and schema != expected:
        counters.schema_mismatches += 1
        bus.rate_log.warning(f"schema:{key}", "%s: dropped a %s payload, expected %s", key, schema, expected)
        return None
    msg = msg_type()
    try:
        msg.ParseFromString(sample.payload.to_bytes())
    except DecodeError as err:
        counters.decode_errors += 1
        bus.rate_log.warning(
            f"decode:{key}", "%s: dropped a payload that is not a valid %s: %s", key, expected, err
        )
        return None
    counters.received += 1
    return msg


class LatestSubscriber(Generic[M]):
    """Only the newest message of a key expression, decoded when it is read.

    For readers that want the present state at their own rate: the emulators read `sim/probe`
    (200 Hz) at their frame rates. Zenoh keeps the newest sample in its own ring (RingChannel(1)),
    so no Python runs per sample: a Python callback for each sample of a 200 Hz stream took ~1.7 %
    of a core per subscribing process. `received` counts the samples read, not those replaced
    unread. Until a newer sample arrives, `latest()` returns the same message object.
    """

    def __init__(self, bus: Bus, key_expr: str, msg_type: type[M]) -> None:
        self.key_expr = key_expr
        self.msg_type = msg_type
        self.received = 0
        self._bus = bus
        self._latest: M | None = None
        self._lock = threading.Lock()
        self._sub = bus.session.declare_subscriber(key_expr, zenoh.handlers.RingChannel(1))

    def latest(self) -> M | None:
        with self._lock:
            sample = self._sub.try_recv()
            if sample is not None and (msg := _decode(self._bus, sample, self.msg_type)) is not None:
                self.received += 1
                self._latest = msg
            return self._latest

    def undeclare(self) -> None:
        self._sub.undeclare()


@dataclass
class RawSample:
    key: str
    payload: bytes
    schema: str | None
    received_ns: int


class Bus:
    """One node's connection to the bus. A context manager; `close()` is safe twice."""

    def __init__(self, settings: ZenohSettings, rig: str, node: str) -> None:
        self.keys = KeyLayout(rig)
        self.node = node
        self.counters = Counters()
        self.rate_log = _RateLimitedLog()
        self._closed = False
        self._declared: list[object] = []
        self._workers: list[threading.Thread] = []
        self.session = open_session(settings)
        try:
            self._token = self.session.liveliness().declare_token(self.keys.alive_key(node))
        except Exception:
            self.session.close()
            raise

    @classmethod
    def from_config(cls, config: RigConfig, node: str) -> Bus:
        return cls(config.zenoh, config.rig, node)

    def __enter__(self) -> Bus:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- streams ---------------------------------------------------------------------------------

    def publisher(self, stream: str, msg_type: type[M], node: str | None = None) -> Publisher[M]:
        """Publisher on `spinemotion/<rig>/<node>/<stream>`; node defaults to this bus's node."""
        pub = Publisher(self, self.keys.key(node or self.node, stream), msg_type)
        self._declared.append(pub)
        return pub

    def subscriber(
        self,
        path: str,
        msg_type: type[M],
        callback: Callable[[M], None] | None = None,
        maxlen: int = 1000,
    ) -> Subscriber[M]:
        """Subscriber on `<node>/<stream>` of this rig (a full key expression is taken as it is)."""
        sub = Subscriber(self, self._key_expr(path), msg_type, callback, maxlen)
        self._declared.append(sub)
        return sub

    def latest_subscriber(self, path: str, msg_type: type[M]) -> LatestSubscriber[M]:
        """The newest message on `<node>/<stream>`, decoded when read (`LatestSubscriber`)."""
        sub = LatestSubscriber(self, self._key_expr(path), msg_type)
        self._declared.append(sub)
        return sub

    def _key_expr(self, path: str) -> str:
        """`<node>/<stream>` of this rig as a key expression; a full key expression as it is."""
        return path if path.startswith(f"{ROOT}/") else self.keys.stream_key(path)

    def subscribe_raw(self, key_expr: str, callback: Callable[[RawSample], None]) -> object:
        """Undecoded samples with their schema names (for recorders, monitors and bridges)."""

        def on_sample(sample: zenoh.Sample) -> None:
            raw = RawSample(str(sample.key_expr), sample.payload.to_bytes(), schema_of(sample.encoding),
                            time.time_ns())
            try:
                callback(raw)
            except Exception:
                self.counters.callback_errors += 1
                log.exception("%s: raw subscriber callback failed", raw.key)

        sub = self.session.declare_subscriber(key_expr, on_sample)
        self._declared.append(sub)
        return sub

    def put_raw(self, key: str, payload: bytes, schema: str | None) -> None:
        if schema and len(schema.encode()) > MAX_SCHEMA_BYTES:
            raise BusError(f"{key}: schema name of {len(schema.encode())} bytes exceeds {MAX_SCHEMA_BYTES}")
        encoding = (zenoh.Encoding.APPLICATION_PROTOBUF.with_schema(schema) if schema
                    else zenoh.Encoding.ZENOH_BYTES)
        self.session.put(key, payload, encoding=encoding)
        self.counters.published += 1

    # -- commands --------------------------------------------------------------------------------

    def serve(
        self,
        verb: str,
        request_type: type[Req],
        reply_type: type[Rep],
        handler: Callable[[Req], Rep],
        workers: int = 1,
        node: str | None = None,
    ) -> None:
        """Serves `…/<node>/cmd/<verb>` (this bus's node by default) in worker threads; a handler may
        block until its command is done.

        A handler raising CommandRejected answers a CommandReply with accepted=False and the reason
        (when that is the reply type); any other exception answers a Zenoh error with its message.
        """
        key = self.keys.command_key(node or self.node, verb)
        pending: queue.Queue[zenoh.Query | None] = queue.Queue(maxsize=64)

        def on_query(query: zenoh.Query) -> None:
            try:
                pending.put_nowait(query)
            except queue.Full:
                self.counters.query_errors += 1
                query.reply_err(f"{key}: busy, {pending.qsize()} commands waiting")

        def work() -> None:
            while True:
                query = pending.get()
                if query is None:
                    return
                self._answer(key, query, request_type, reply_type, handler)
                del query  # dropping the Query is what sends Zenoh's final reply to the caller

        for i in range(workers):
            thread = threading.Thread(target=work, name=f"cmd-{verb}-{i}", daemon=True)
            thread.start()
            self._workers.append(thread)
        queryable = self.session.declare_queryable(key, on_query)
        self._declared.append(queryable)
        self._declared.append(_Stopper(pending, workers))

    def _answer(self, key: str, query: zenoh.Query, request_type: type[Req], reply_type: type[Rep],
                handler: Callable[[Req], Rep]) -> None:
        request = request_type()
        try:
            if query.payload is not None:
                request.ParseFromString(query.payload.to_bytes())
        except DecodeError as err:
            self.counters.query_errors += 1
            query.reply_err(f"{key}: request is not a valid {request_type.DESCRIPTOR.full_name}: {err}")
            return
        try:
            reply = handler(request)
        except CommandRejected as err:
            if reply_type.DESCRIPTOR.full_name != "spinemotion.msgs.CommandReply":
                query.reply_err(str(err))
                return
            reply = reply_type(stamp_ns=time.time_ns(), accepted=False, reason=err.reason)
        except Exception as err:
            self.counters.query_errors += 1
            log.exception("%s: command handler failed", key)
            query.reply_err(f"{key}: {type(err).__name__}: {err}")
            return
        self.counters.queries_served += 1
        query.reply(key, reply.SerializeToString(), encoding=encoding_for(reply_type))

    def call(self, node: str, verb: str, request: Message, reply_type: type[Rep],
             timeout_s: float = 2.0) -> Rep:
        """Sends a command query and returns the decoded reply.

        Zenoh ends a query at once when no queryable is known for the key, which is also what a session
        opened a moment ago sees until the routes reach it (a one-shot `spinemotion robot-cmd`): the
        query is sent again for up to NO_ROUTE_WAIT_S (or `timeout_s`, if shorter). Raises
        DeviceTimeoutError when no node answers in time and BusError for an error reply.
        """
        key = self.keys.command_key(node, verb)
        payload, encoding = request.SerializeToString(), encoding_for(type(request))
        deadline = time.monotonic() + timeout_s
        route_deadline = time.monotonic() + min(timeout_s, NO_ROUTE_WAIT_S)
        while True:
            remaining = deadline - time.monotonic()
            replies = self.session.get(  # no consolidation: hand over the first reply as it arrives
                key, payload=payload, encoding=encoding, timeout=max(remaining, 0.01),
                consolidation=zenoh.ConsolidationMode.NONE,
            )
            for reply in replies:
                if reply.ok is None:
                    text = reply.err.payload.to_bytes().decode(errors="replace")
                    if text == "Timeout":  # Zenoh's own error reply when the query's time is up
                        raise DeviceTimeoutError(f"{key}: no reply within {timeout_s} s")
                    raise BusError(f"{key}: {text}")
                msg = reply_type()
                try:
                    msg.ParseFromString(reply.ok.payload.to_bytes())
                except DecodeError as err:
                    raise BusError(f"{key}: reply is not a valid {reply_type.DESCRIPTOR.full_name}") from err
                return msg
            if deadline - time.monotonic() < 0.5 * max(remaining, 0.0):  # it waited: nobody answered
                raise DeviceTimeoutError(f"{key}: no reply within {timeout_s} s (is the {node} node up?)")
            if time.monotonic() + CALL_RETRY_S >= route_deadline:
                waited = min(timeout_s, NO_ROUTE_WAIT_S)
                raise DeviceTimeoutError(
                    f"{key}: no node serves it within {waited:g} s (is the {node} node running?)")
            time.sleep(CALL_RETRY_S)

    # -- liveliness ------------------------------------------------------------------------------

    def alive_nodes(self, timeout_s: float = 1.0) -> set[str]:
        """Names of the nodes of this rig whose liveliness token is up."""
        names = set()
        for reply in self.session.liveliness().get(self.keys.all_alive(), timeout=timeout_s):
            if reply.ok is not None:
                names.add(self.keys.parse(str(reply.ok.key_expr)).node)
        return names

    def watch_alive(self, callback: Callable[[str, bool], None]) -> object:
        """Calls `callback(node, alive)` when a node of this rig comes up or goes away."""

        def on_sample(sample: zenoh.Sample) -> None:
            node = self.keys.parse(str(sample.key_expr)).node
            callback(node, sample.kind == zenoh.SampleKind.PUT)

        sub = self.session.liveliness().declare_subscriber(self.keys.all_alive(), on_sample, history=True)
        self._declared.append(sub)
        return sub

    def wait_for_nodes(self, nodes: set[str] | list[str], timeout_s: float = 10.0) -> None:
        deadline = time.monotonic() + timeout_s
        missing = set(nodes)
        while missing and time.monotonic() < deadline:
            missing -= self.alive_nodes(timeout_s=0.5)
            if missing:
                time.sleep(0.05)
        if missing:
            raise DeviceTimeoutError(f"nodes not up after {timeout_s} s: {sorted(missing)}")

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        for item in reversed(self._declared):
            try:
                item.undeclare()  # type: ignore[attr-defined]
            except Exception:  # a session already gone has nothing left to undeclare
                log.debug("undeclare failed", exc_info=True)
        try:
            self._token.undeclare()
        finally:
            self.session.close()


@dataclass
class _Stopper:
    """Ends a queryable's worker threads when the bus closes."""

    pending: queue.Queue
    workers: int
    _done: bool = field(default=False)

    def undeclare(self) -> None:
        if not self._done:
            self._done = True
            for _ in range(self.workers):
                try:
                    self.pending.put_nowait(None)
                except queue.Full:  # workers are daemons; they end with the process
                    break


def open_router(config_file: Path, overrides: dict | None = None) -> zenoh.Session:
    """A Zenoh router session from a config file (the project's stand-in for `zenohd`)."""
    settings = ZenohSettings(config_file=config_file, overrides=overrides or {})
    conf = zenoh_config(settings, [], [])
    try:
        return zenoh.open(conf)
    except zenoh.ZError as err:
        raise BusError(f"cannot start the Zenoh router from {config_file}: {err}") from err
