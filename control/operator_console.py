"""The operator's terminal during `spinemotion scan`: prompts from `scan/state`, keys to `scan/cmd/*`.

It talks to the protocol only over the bus (its own session, node `console`), exactly as a second
terminal's `spinemotion scan-cmd` or an operator station would, so there is one command path.
Enter confirms a prompt; `p` pauses (the robot retracts), `r` resumes, `a` aborts.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import TextIO

from spinemotion.config import RigConfig
from spinemotion.errors import SpinemotionError

KEYS = {"": "confirm", "c": "confirm", "p": "pause", "r": "resume", "a": "abort"}
HELP = "[Enter] confirm   [p] pause   [r] resume   [a] abort"
SCAN_VERBS = ("confirm", "pause", "resume", "abort")


ROBOT_VERBS = ("hold", "retract", "stop", "reset")  # robot/cmd/* that take no target


def send_command(bus, node: str, verb: str, reason: str = "", timeout_s: float = 5.0) -> str:
    """One `<node>/cmd/<verb>` of the operator's (scan: SCAN_VERBS, robot: ROBOT_VERBS); returns what the
    node answered (raises when nobody answers)."""
    from spinemotion.msgs import CommandReply, SimpleRequest

    allowed = {"scan": SCAN_VERBS, "robot": ROBOT_VERBS}[node]
    if verb not in allowed:
        raise SpinemotionError(f"unknown {node} command {verb!r}: expected one of {', '.join(allowed)}")
    reply = bus.call(node, verb, SimpleRequest(stamp_ns=time.time_ns(), reason=reason), CommandReply,
                     timeout_s)
    return "accepted" if reply.accepted else f"rejected: {reply.reason}"


def run_console(config: RigConfig, stop: threading.Event, lines: TextIO,
                say: Callable[[str], None]) -> None:
    """Until `stop`: shows each new step and every operator prompt, sends the keys read from `lines`."""
    from spinemotion.bus import Bus
    from spinemotion.msgs import ScanState

    last: dict[str, tuple] = {}

    def on_state(msg: ScanState) -> None:
        key = (msg.step, msg.status, msg.message)
        if last.get("key") == key:
            return
        last["key"] = key
        if msg.status == "waiting_operator":
            say(f"\n>>> {msg.step}: {msg.message}\n    {HELP}")
        elif msg.status in ("paused", "error", "done", "aborted") or last.get("step") != msg.step:
            say(f"[{msg.overall_progress:4.0%}] {msg.step}: {msg.status} {msg.message}".rstrip())
        last["step"] = msg.step

    with Bus.from_config(config, "console") as bus:
        bus.subscriber("scan/state", ScanState, on_state)
        say(f"operator console: {HELP}")
        while not stop.is_set():
            line = lines.readline()
            if not line:  # end of input: no more keys, keep showing prompts
                stop.wait()
                return
            verb = KEYS.get(line.strip().lower())
            if verb is None:
                say(f"unknown key {line.strip()!r}: {HELP}")
                continue
            try:
                say(f"{verb}: {send_command(bus, 'scan', verb, reason='operator console')}")
            except SpinemotionError as err:
                say(f"{verb}: {err}")
