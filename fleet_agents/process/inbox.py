"""The one bridge from Zenoh's threads into a process's asyncio loop."""

from __future__ import annotations

import asyncio
import threading
from collections import deque

from fleet_agents.errors import ArgumentError, BusClosedError

__all__ = ["AsyncInbox"]


class AsyncInbox:
    """Thread-safe entry into asyncio: ``push`` from any thread, ``await get()`` (or
    ``drain()``) on the loop.

    Items go into a bounded deque; when it is full the *oldest* item is dropped and
    counted in ``dropped`` (fresh state matters more than stale state here). The loop is
    woken only when a consumer is waiting, so a consumer that drains on its own timer
    (the realtime clock) costs nothing per message.
    """

    def __init__(self, loop: asyncio.AbstractEventLoop, maxsize: int = 4096) -> None:
        if maxsize < 1:
            raise ArgumentError(f"maxsize: expected >= 1, got {maxsize}")
        self._loop = loop
        self._items: deque[tuple[str, bytes]] = deque()
        self._maxsize = maxsize
        self._lock = threading.Lock()
        self._waiter: asyncio.Future[None] | None = None
        self._wake_pending = False
        self.dropped = 0
        self.received = 0
        self.closed = False

    def push(self, key: str, payload: bytes) -> None:
        """Called on any thread (a Zenoh callback)."""
        if self.closed:
            return
        with self._lock:
            self.received += 1
            if len(self._items) >= self._maxsize:
                self._items.popleft()
                self.dropped += 1
            self._items.append((key, payload))
            wake = self._waiter is not None and not self._wake_pending
            if wake:
                self._wake_pending = True
        if wake:
            try:
                self._loop.call_soon_threadsafe(self._wake)
            except RuntimeError:  # the loop is closed: the process is shutting down
                self.closed = True

    def _wake(self) -> None:
        with self._lock:
            self._wake_pending = False
            waiter, self._waiter = self._waiter, None
        if waiter is not None and not waiter.done():
            waiter.set_result(None)

    async def wait(self, timeout: float | None = None) -> bool:
        """Wait until something is queued (True) or ``timeout`` seconds pass (False)."""
        with self._lock:
            if self._items:
                return True
            if self.closed:
                raise BusClosedError("inbox closed")
            self._waiter = self._loop.create_future()
            waiter = self._waiter
        try:
            await asyncio.wait_for(asyncio.shield(waiter), timeout)
            return True
        except TimeoutError:
            return False
        finally:
            with self._lock:
                if self._waiter is waiter:
                    self._waiter = None

    async def get(self) -> tuple[str, bytes]:
        """The oldest item, waiting for one if need be."""
        while True:
            item = self.get_nowait()
            if item is not None:
                return item
            await self.wait()

    def get_nowait(self) -> tuple[str, bytes] | None:
        with self._lock:
            return self._items.popleft() if self._items else None

    def drain(self) -> list[tuple[str, bytes]]:
        """Everything queued now, oldest first."""
        with self._lock:
            out = list(self._items)
            self._items.clear()
        return out

    def close(self) -> None:
        self.closed = True
        self._wake()
