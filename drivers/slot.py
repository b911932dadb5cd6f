"""A one-item slot that holds only the newest value, with waiters (no queue, no growing latency)."""

from __future__ import annotations

import asyncio
from collections.abc import Callable
from typing import Generic, TypeVar

from drivers.aio import Timeout, wait_timeout

T = TypeVar("T")


class LatestSlot(Generic[T]):
    """Holds the newest item and its sequence number; consumers wait for a newer one.

    ``put`` must be called on the event loop's thread (a device thread uses
    ``loop.call_soon_threadsafe(slot.put, item)``).
    """

    def __init__(self) -> None:
        self._item: T | None = None
        self._seq = 0
        self._event = asyncio.Event()
        self.dropped = 0  # items replaced before anyone took them
        self._taken = True

    @property
    def seq(self) -> int:
        return self._seq

    def put(self, item: T) -> None:
        if not self._taken:
            self.dropped += 1
        self._item = item
        self._seq += 1
        self._taken = False
        self._event.set()
        self._event = asyncio.Event()

    def latest(self) -> T | None:
        return self._item

    async def wait_newer(self, after: int, timeout_s: float, key: Callable[[T], int] | None = None) -> T | None:
        """The newest item whose key (default: the slot's own count) exceeds ``after``; None on timeout."""
        loop = asyncio.get_running_loop()
        deadline = loop.time() + timeout_s
        while True:
            item = self._item
            if item is not None and (key(item) if key else self._seq) > after:
                self._taken = True
                return item
            remaining = deadline - loop.time()
            if remaining <= 0:
                return None
            try:
                await wait_timeout(self._event.wait(), remaining)
            except Timeout:
                return None
