"""What every device driver shares (python-can's BusABC shape): `shutdown()` is safe to call twice,
and a driver is a context manager, so a half-used device is always closed."""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import Self


class Device(ABC):
    _closed = False

    @abstractmethod
    def _close(self) -> None:
        """Releases the back end's port, socket or handle."""

    def shutdown(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._close()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.shutdown()
