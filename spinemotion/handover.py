"""Newest-only hand-over from a bus callback to a node's worker thread.

A live pipeline must work on the newest frame, not on a queue of old ones: a queue that grows when the
worker is slower than the source turns every stall into latency that never comes back (the demo's
live tracking once ran 10 s behind this way). `Latest` keeps one item; an item replaced before the
worker took it is counted as skipped. `queue.Queue(maxsize=1)` cannot replace its item atomically and
`collections.deque(maxlen=1)` cannot block, hence this small class.
"""

from __future__ import annotations

import threading
from typing import Generic, TypeVar

T = TypeVar("T")


class Latest(Generic[T]):
    """One slot: `put` replaces (counting what it replaced), `take` waits for and empties it."""

    def __init__(self) -> None:
        self._item: T | None = None
        self._ready = threading.Condition()
        self.put_count = 0
        self.taken = 0
        self.skipped = 0  # items replaced before a worker took them

    def put(self, item: T) -> None:
        with self._ready:
            if self._item is not None:
                self.skipped += 1
            self._item = item
            self.put_count += 1
            self._ready.notify()

    def take(self, timeout_s: float) -> T | None:
        """The newest item, or None when none came within `timeout_s`."""
        with self._ready:
            if self._item is None and not self._ready.wait_for(lambda: self._item is not None, timeout_s):
                return None
            item, self._item = self._item, None
            self.taken += 1
            return item
