"""The system's rows of the fault matrix: a node process killed with SIGKILL (the launcher restarts it) and
the Zenoh link between two hosts cut and restored (through a loopback TCP proxy this module cuts).

Both run the product's own pieces: `spinemotion.launch.Launcher` starting real node processes, and two Bus
sessions of one rig (the rig host binds the hub; the remote station joins it in client mode through the
proxy, as a monitoring station across a network does).
"""

from __future__ import annotations

import contextlib
import os
import signal
import socket
import threading
import time
from collections.abc import Callable
from contextlib import ExitStack
from typing import Any

from spinemotion.control.fault_rigs import fresh_config, wait_for
from spinemotion.control.faults import FaultCase, expect
from spinemotion.msgs import CommandReply, NodeHealth, ScanState, SimpleRequest, Wrench


class LinkProxy:
    """A TCP forwarder 127.0.0.1:port -> 127.0.0.1:target that can be cut (every connection closed, new
    ones refused) and restored on the same port. Written here: it is the fault itself, a dozen lines of
    socket pumping, and no maintained library offers a cuttable loopback link."""

    def __init__(self, target_port: int) -> None:
        self.target_port = target_port
        self.port = 0
        self._conns: list[socket.socket] = []
        self._lock = threading.Lock()
        self._listener: socket.socket | None = None
        self.restore()

    def restore(self) -> None:
        listener = socket.create_server(("127.0.0.1", self.port), reuse_port=False)
        listener.settimeout(0.2)
        self.port = listener.getsockname()[1]
        self._listener = listener
        threading.Thread(target=self._accept, args=(listener,), name="link-proxy", daemon=True).start()

    def cut(self) -> None:
        with self._lock:
            listener, self._listener = self._listener, None
            conns, self._conns = self._conns, []
        for sock in ([listener] if listener else []) + conns:
            with contextlib.suppress(OSError):
                sock.shutdown(socket.SHUT_RDWR)
            sock.close()

    def close(self) -> None:
        self.cut()

    def _accept(self, listener: socket.socket) -> None:
        while self._listener is listener:
            try:
                downstream, _ = listener.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            try:
                upstream = socket.create_connection(("127.0.0.1", self.target_port), timeout=2.0)
            except OSError:
                downstream.close()
                continue
            upstream.settimeout(None)
            with self._lock:
                self._conns += [downstream, upstream]
            for a, b in ((downstream, upstream), (upstream, downstream)):
                threading.Thread(target=self._pump, args=(a, b), daemon=True).start()

    @staticmethod
    def _pump(src: socket.socket, dst: socket.socket) -> None:
        with contextlib.suppress(OSError):
            while data := src.recv(65536):
                dst.sendall(data)
        for sock in (src, dst):
            with contextlib.suppress(OSError):
                sock.shutdown(socket.SHUT_RDWR)


class LinkRig:
    """Rig host A (binds the hub, publishes scan/state at 50 Hz, serves a `ping` command) and remote
    station B (client mode, connected only through the proxy)."""

    RATE_HZ = 50.0

    def __init__(self) -> None:
        self.received: list[float] = []
        self.published = 0
        self.publish_errors: list[str] = []
        self._stop = threading.Event()
        self._stack = ExitStack()

    def __enter__(self) -> LinkRig:
        from spinemotion.bus import Bus

        try:
            config_a = fresh_config()
            self.a = self._stack.enter_context(Bus.from_config(config_a, "scan"))
            hub_port = int(config_a.zenoh.hub.rsplit(":", 1)[1])
            self.proxy = LinkProxy(hub_port)
            self._stack.callback(self.proxy.close)
            config_b = config_a.model_copy(deep=True)
            config_b.zenoh = config_b.zenoh.model_copy(update={"mode": "client",
                                                               "hub": f"tcp/127.0.0.1:{self.proxy.port}"})
            self.b = self._stack.enter_context(Bus.from_config(config_b, "monitor"))
            self.b.subscriber("scan/state", ScanState, lambda m: self.received.append(time.monotonic()))
            self.a.serve("ping", SimpleRequest, CommandReply,
                         lambda r: CommandReply(stamp_ns=time.time_ns(), accepted=True, done=True))
            threading.Thread(target=self._publish, name="link-publisher", daemon=True).start()
            self._stack.callback(self._stop.set)
            if not wait_for(lambda: len(self.received) > 5, 15.0):
                raise TimeoutError("remote station received nothing through the proxy within 15 s")
        except BaseException:
            self._stack.close()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        self._stack.close()

    def _publish(self) -> None:
        publisher = self.a.publisher("state", ScanState)
        while not self._stop.wait(1.0 / self.RATE_HZ):
            try:
                publisher.put(ScanState(stamp_ns=time.time_ns(), step="link_test", status="running"))
                self.published += 1
            except Exception as err:  # a publisher that raises would stop a node's loop: record it
                self.publish_errors.append(f"{type(err).__name__}: {err}")

    def ping(self, timeout_s: float) -> str:
        """'ok', or the error the remote station's command got (never a hang)."""
        try:
            request = SimpleRequest(stamp_ns=time.time_ns())
            reply = self.b.call("scan", "ping", request, CommandReply, timeout_s)
            return "ok" if reply.accepted else f"rejected: {reply.reason}"
        except Exception as err:
            return f"{type(err).__name__}: {err}"


def cut_link(rig: LinkRig, long: bool) -> dict:
    cut_s = 6.0 if long else 3.0
    published0 = rig.published
    rig.proxy.cut()
    t_cut = time.monotonic()
    time.sleep(0.5)                      # what was in flight
    t_quiet = time.monotonic()
    started = time.monotonic()
    ping_cut = rig.ping(1.0)
    ping_cut_s = time.monotonic() - started
    time.sleep(max(0.0, cut_s - (time.monotonic() - t_cut)))
    received_cut = sum(t_quiet <= t for t in rig.received)
    published_cut = rig.published - published0
    rig.proxy.restore()
    t_restore = time.monotonic()
    back = wait_for(lambda: any(t > t_restore for t in rig.received), 30.0)
    t_back = next((t for t in rig.received if t > t_restore), None)
    return {"cut_s": cut_s, "received_while_cut": received_cut, "published_while_cut": published_cut,
            "publish_errors": rig.publish_errors[:3], "ping_while_cut": ping_cut,
            "ping_while_cut_s": round(ping_cut_s, 2), "resumed": back,
            "resumed_after_s": None if t_back is None else round(t_back - t_restore, 2),
            "ping_after_restore": rig.ping(5.0)}


def check_link(o: dict) -> list[str]:
    failures: list[str] = []
    expect(failures, o["received_while_cut"] == 0, f"{o['received_while_cut']} messages crossed a cut link")
    expect(failures, o["published_while_cut"] > 0 and not o["publish_errors"],
           f"the rig host's publisher stalled or raised while the link was cut: {o['publish_errors']}")
    expect(failures, o["ping_while_cut"] != "ok" and o["ping_while_cut_s"] < 3.0,
           f"a command over the cut link did not fail within its timeout: {o['ping_while_cut']}")
    expect(failures, o["resumed"] and o["resumed_after_s"] is not None and o["resumed_after_s"] <= 15.0,
           f"data did not resume within 15 s of the restore ({o['resumed_after_s']})")
    expect(failures, o["ping_after_restore"] == "ok",
           f"commands after the restore: {o['ping_after_restore']}")
    return failures


# -- a node process killed --------------------------------------------------------------------------------

class LauncherRig:
    """`spinemotion.launch.Launcher` running `mock_ft` and `ft` (restart: on-failure) as processes."""

    def __init__(self) -> None:
        self.wrenches: list[float] = []
        self.health: list[tuple[float, NodeHealth]] = []
        self.alive_events: list[tuple[float, str, bool]] = []
        self._stop = threading.Event()
        self._stack = ExitStack()

    def __enter__(self) -> LauncherRig:
        from spinemotion.bus import Bus, free_port
        from spinemotion.config import FtConfig, NodeSpec
        from spinemotion.launch import Launcher

        try:
            config = fresh_config()
            config.ft = FtConfig(port=free_port())
            config.nodes = [NodeSpec(name="mock_ft"), NodeSpec(name="ft", restart="on-failure")]
            self.launcher = Launcher(config)
            self._stack.callback(self.launcher.stop)
            self.bus = self._stack.enter_context(Bus.from_config(config, "faults"))
            self.bus.subscriber("ft/wrench", Wrench, lambda m: self._keep(self.wrenches, time.monotonic()),
                                maxlen=4096)
            self.bus.subscriber(f"spinemotion/{config.rig}/*/health", NodeHealth,
                                lambda m: self._keep(self.health, (time.monotonic(), m)))
            self._watch = self.bus.watch_alive(
                lambda n, up: self.alive_events.append((time.monotonic(), n, up)))
            self.launcher.start()
            threading.Thread(target=self._poll, name="launcher-poll", daemon=True).start()
            self._stack.callback(self._stop.set)
            self.launcher.wait_until_up(90.0)
            if not wait_for(lambda: self.wrenches and time.monotonic() - self.wrenches[-1] < 0.2, 30.0):
                raise TimeoutError("no ft/wrench from the launched nodes within 30 s")
        except BaseException:
            self._stack.close()
            raise
        return self

    def __exit__(self, *exc: object) -> None:
        self._stack.close()

    @staticmethod
    def _keep(store: list, item: Any) -> None:
        store.append(item)
        del store[:-20000]

    def _poll(self) -> None:
        while not self._stop.wait(0.2):
            self.launcher.poll()

    def pids(self, node: str, since: float) -> set[int]:
        return {h.pid for t, h in self.health if t >= since and h.node == node}


def kill_node(rig: LauncherRig, long: bool) -> dict:
    node = rig.launcher.nodes["ft"]
    old_pid, restarts0 = node.process.pid, node.restarts
    other_pid = rig.launcher.nodes["mock_ft"].process.pid
    t_kill = time.monotonic()
    os.killpg(old_pid, signal.SIGKILL)   # the node's own process group (the launcher starts one per node)
    gone = wait_for(lambda: any(t >= t_kill and n == "ft" and not up for t, n, up in rig.alive_events), 15.0)
    back = wait_for(lambda: rig.launcher.nodes["ft"].process.pid != old_pid
                    and any(t > t_kill + 0.1 for t in rig.wrenches[-5:]), 90.0)
    t_back = next((t for t in rig.wrenches if t > t_kill + 0.1), None)
    time.sleep(1.2)  # a health period
    return {
        "killed_pid": old_pid, "exit_code": rig.launcher.nodes["ft"].process.returncode if not back else -9,
        "liveliness_lost": gone, "restarted": back,
        "restarts": rig.launcher.nodes["ft"].restarts - restarts0,
        "new_pid": rig.launcher.nodes["ft"].process.pid,
        "stream_back_after_s": None if t_back is None else round(t_back - t_kill, 2),
        "alive_again": any(t > t_kill and n == "ft" and up for t, n, up in rig.alive_events),
        "other_node_pids": sorted(rig.pids("mock_ft", t_kill)), "other_node_pid_before": other_pid,
        "other_node_alive_throughout": rig.launcher.nodes["mock_ft"].process.poll() is None,
    }


def check_kill(o: dict) -> list[str]:
    failures: list[str] = []
    expect(failures, o["liveliness_lost"], "the killed node's liveliness token did not go away")
    expect(failures, o["restarted"] and o["restarts"] == 1 and o["new_pid"] != o["killed_pid"],
           f"the launcher did not restart the node once ({o['restarts']} restarts)")
    expect(failures, o["alive_again"], "the restarted node's liveliness did not come back")
    same_other = o["other_node_pids"] == [o["other_node_pid_before"]]
    expect(failures, o["other_node_alive_throughout"] and same_other,
           "the other node did not keep running under the same process")
    return failures


def system_cases() -> list[FaultCase]:
    return [
        FaultCase(
            name="node_sigkill_restart", rig="launcher", fault="the ft node process killed with SIGKILL",
            expected="degrade", check=check_kill,
            why="its liveliness token drops (monitors and the protocol see it gone), the launcher restarts "
                "it (restart: on-failure), the other nodes keep running",
            inject=kill_node),
        FaultCase(
            name="zenoh_link_cut", rig="link", fault="the TCP link between rig host and remote station cut, "
                                                     "then restored",
            expected="degrade", check=check_link,
            why="the remote side loses data and its commands fail within their timeout; the rig host's "
                "publishers never block; the session reconnects by itself after the restore",
            inject=cut_link),
    ]


SYSTEM_RIGS: dict[str, Callable[[], Any]] = {"launcher": LauncherRig, "link": LinkRig}
