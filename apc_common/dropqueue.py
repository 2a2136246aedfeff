"""A bounded, thread-safe FIFO that drops its oldest item (and counts it) when full.

A producer on a thread that must never wait (Zenoh's callback thread, the scan) puts;
a consumer takes one item, or drains everything queued. The one queue of this kind in
the product: the bus inbox and the trace sinks' workers both use it.
"""

from __future__ import annotations

import threading
from collections import deque
from typing import Generic, TypeVar

T = TypeVar("T")


class DropOldestQueue(Generic[T]):
    """`push` never blocks: when `maxlen` items wait, the oldest is dropped and counted."""

    def __init__(self, maxlen: int) -> None:
        if maxlen < 1:
            raise ValueError("maxlen must be ≥ 1")
        self._items: deque[T] = deque()
        self._maxlen = maxlen
        self._cond = threading.Condition()
        self._closed = False
        self.received = 0
        self.dropped = 0

    def push(self, item: T) -> None:
        with self._cond:
            if len(self._items) >= self._maxlen:
                self._items.popleft()
                self.dropped += 1
            self._items.append(item)
            self.received += 1
            self._cond.notify()

    def get(self, timeout: float | None = None) -> T | None:
        """The oldest item, waiting up to `timeout` seconds (None: forever); None on timeout."""
        with self._cond:
            if not self._cond.wait_for(lambda: self._items, timeout):
                return None
            return self._items.popleft()

    def drain(self) -> list[T]:
        """All queued items, oldest first, without waiting."""
        with self._cond:
            items = list(self._items)
            self._items.clear()
            return items

    def wait_batch(self) -> list[T] | None:
        """Everything queued, waiting until there is something; None once closed and empty."""
        with self._cond:
            self._cond.wait_for(lambda: self._items or self._closed)
            if not self._items:
                return None
            items = list(self._items)
            self._items.clear()
            return items

    def close(self) -> None:
        """Wake a consumer blocked in `wait_batch`; it gets what is left, then None."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()

    def __len__(self) -> int:
        with self._cond:
            return len(self._items)
