"""The key layout of the bus, in one place: `spinemotion/<rig>/<node>/<stream>`.

Streams may have more than one chunk (`robot/cmd/move_to`, `sim/probe`). Chunks are lower-case
letters, digits, `_` and `-`, so that a key never carries Zenoh wildcards or verbatim chunks by
accident. STREAMS lists the streams of DESIGN.md with their payload type, for monitors and recorders.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

from spinemotion.errors import BusError

ROOT = "spinemotion"
_CHUNK = re.compile(r"^[a-z0-9][a-z0-9_\-]*$")

# stream key (after the rig) → full protobuf name of its payload
STREAMS: dict[str, str] = {
    "robot/state": "spinemotion.msgs.RobotState",
    "ft/wrench": "spinemotion.msgs.Wrench",
    "tracker/tools": "spinemotion.msgs.TrackerTools",
    "us/frame": "spinemotion.msgs.UsFrame",
    "us/bone_mask": "spinemotion.msgs.BoneMask",
    "perception/l1_motion": "spinemotion.msgs.RegionMotion",
    "fusion/bend": "spinemotion.msgs.BendState",
    "fusion/vertebrae": "spinemotion.msgs.VertebraPoses",
    "scan/state": "spinemotion.msgs.ScanState",
    "sim/probe": "spinemotion.msgs.SimProbeState",
    "sim/phantom": "spinemotion.msgs.SimPhantomState",
}


def check_chunk(chunk: str, what: str = "key chunk") -> str:
    if not isinstance(chunk, str) or not _CHUNK.fullmatch(chunk):  # match's `$` allows a final newline
        raise BusError(
            f"malformed {what} {chunk!r}: expected lower-case letters, digits, '_' or '-' "
            "(no '/', '*', '$' or '@')"
        )
    return chunk


@dataclass(frozen=True)
class ParsedKey:
    rig: str
    node: str
    stream: str  # may contain '/'


@dataclass(frozen=True)
class KeyLayout:
    """Builds and parses the keys of one rig."""

    rig: str

    def __post_init__(self) -> None:
        check_chunk(self.rig, "rig name")

    def key(self, node: str, stream: str) -> str:
        check_chunk(node, "node name")
        for chunk in stream.split("/"):
            check_chunk(chunk, "stream name")
        return f"{ROOT}/{self.rig}/{node}/{stream}"

    def stream_key(self, path: str) -> str:
        """`stream_key("robot/state")` → `spinemotion/<rig>/robot/state`."""
        node, _, stream = path.partition("/")
        if not stream:
            raise BusError(f"malformed stream path {path!r}: expected <node>/<stream>")
        return self.key(node, stream)

    def command_key(self, node: str, verb: str) -> str:
        return self.key(node, f"cmd/{check_chunk(verb, 'command verb')}")

    def alive_key(self, node: str) -> str:
        return self.key(node, "alive")

    def health_key(self, node: str) -> str:
        return self.key(node, "health")

    def all(self) -> str:
        """Everything of this rig."""
        return f"{ROOT}/{self.rig}/**"

    def all_alive(self) -> str:
        return f"{ROOT}/{self.rig}/*/alive"

    def parse(self, key: str) -> ParsedKey:
        parts = str(key).split("/")
        if len(parts) < 4 or parts[0] != ROOT:
            raise BusError(f"malformed key {key!r}: expected {ROOT}/<rig>/<node>/<stream>")
        for chunk in parts[1:]:
            check_chunk(chunk)
        return ParsedKey(rig=parts[1], node=parts[2], stream="/".join(parts[3:]))
