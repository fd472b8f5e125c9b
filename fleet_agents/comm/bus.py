"""The message bus: one small interface, a Zenoh implementation and an in-memory one.

Everything that crosses between processes goes through a :class:`Bus`: ``publish``
bytes on a key, ``subscribe`` a callback to a key expression. :class:`ZenohBus` is the
product (a Zenoh client session, or a peer on an endpoint); :class:`InMemoryBus` runs
several endpoints in one process for fast tests. Zenoh calls subscribers back on its
own threads; :class:`AsyncInbox` is the one bridge into asyncio, with a bounded queue
and a stated drop policy.

Key expressions carry the run id (:class:`FleetKeys`), so several runs can share one
router.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import re
import threading
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, Protocol

from fleet_agents.errors import ArgumentError, BusClosedError

__all__ = [
    "AsyncInbox",
    "Bus",
    "BusClosedError",
    "FleetKeys",
    "InMemoryBus",
    "InMemoryHub",
    "Subscription",
    "ZenohBus",
    "key_matches",
    "zenoh_config",
]

Callback = Callable[[str, bytes], None]
_RUN_ID = re.compile(r"^[A-Za-z0-9_-]{1,64}$")


@dataclass(frozen=True)
class FleetKeys:
    """The key expressions of one run (``run`` is ``[A-Za-z0-9_-]{1,64}``)."""

    run: str

    def __post_init__(self) -> None:
        if not isinstance(self.run, str) or not _RUN_ID.match(self.run):
            raise ArgumentError(f"run: expected 1-64 of [A-Za-z0-9_-], got {self.run!r}")

    @property
    def root(self) -> str:
        return f"fleet/{self.run}"

    def acoustic(self, sender: int) -> str:
        """Acoustic envelopes sent by ``sender``."""
        return f"{self.root}/acoustic/{sender}"

    @property
    def acoustic_all(self) -> str:
        return f"{self.root}/acoustic/*"

    def control(self, name: str) -> str:
        """Control messages: ``hello``, ``tick``, ``ack/<id>``, ``shutdown``."""
        return f"{self.root}/control/{name}"

    @property
    def v0(self) -> str:
        """The virtual leader's state (not acoustic: V0 is not a vehicle)."""
        return f"{self.root}/v0"

    @property
    def chaos(self) -> str:
        return f"{self.root}/chaos"

    def truth(self, vehicle: int) -> str:
        """Ground-truth telemetry (the simulator's oracle; never through the shim)."""
        return f"{self.root}/truth/{vehicle}"

    @property
    def truth_all(self) -> str:
        return f"{self.root}/truth/*"

    def record(self, name: str) -> str:
        """Records for the recorder (channel decisions, events)."""
        return f"{self.root}/record/{name}"


def key_matches(expr: str, key: str) -> bool:
    """Whether concrete ``key`` matches ``expr`` (``*`` one chunk, ``**`` any chunks)."""
    return _match(expr.split("/"), key.split("/"))


def _match(expr: list[str], key: list[str]) -> bool:
    if not expr:
        return not key
    head, rest = expr[0], expr[1:]
    if head == "**":
        return any(_match(rest, key[i:]) for i in range(len(key) + 1))
    if not key:
        return False
    return (head == "*" or head == key[0]) and _match(rest, key[1:])


class Subscription(Protocol):
    def undeclare(self) -> None: ...


class Bus(Protocol):
    """Publish bytes on keys; subscribe callbacks (called on any thread) to key exprs."""

    def publish(self, key: str, payload: bytes) -> None: ...

    def subscribe(self, key_expr: str, callback: Callback) -> Subscription: ...

    def close(self) -> None: ...


# -- in memory ---------------------------------------------------------------------


class InMemoryHub:
    """Routes between the :class:`InMemoryBus` endpoints attached to it (synchronously)."""

    def __init__(self) -> None:
        self._subs: list[tuple[str, Callback, InMemoryBus]] = []
        self._routes: dict[str, list[tuple[str, Callback, InMemoryBus]]] = {}
        self._lock = threading.Lock()
        self.published = 0

    def bus(self) -> InMemoryBus:
        return InMemoryBus(self)

    def _route(self, key: str, payload: bytes) -> None:
        with self._lock:
            targets = self._routes.get(key)
            if targets is None:  # matched once per key until the subscriptions change
                targets = [entry for entry in self._subs if key_matches(entry[0], key)]
                self._routes[key] = targets
            live = [cb for _, cb, bus in targets if not bus.closed]
            self.published += 1
        for cb in live:
            cb(key, payload)


class _MemSub:
    def __init__(self, hub: InMemoryHub, entry: tuple[str, Callback, InMemoryBus]) -> None:
        self._hub, self._entry = hub, entry

    def undeclare(self) -> None:
        with self._hub._lock:
            if self._entry in self._hub._subs:
                self._hub._subs.remove(self._entry)
                self._hub._routes.clear()


class InMemoryBus:
    """One endpoint on an :class:`InMemoryHub`; delivers in publish order, in-thread."""

    def __init__(self, hub: InMemoryHub) -> None:
        self._hub = hub
        self.closed = False

    def publish(self, key: str, payload: bytes) -> None:
        if self.closed:
            raise BusClosedError("publish on a closed bus")
        self._hub._route(key, bytes(payload))

    def subscribe(self, key_expr: str, callback: Callback) -> Subscription:
        if self.closed:
            raise BusClosedError("subscribe on a closed bus")
        entry = (key_expr, callback, self)
        with self._hub._lock:
            self._hub._subs.append(entry)
            self._hub._routes.clear()
        return _MemSub(self._hub, entry)

    def close(self) -> None:
        self.closed = True


# -- Zenoh -------------------------------------------------------------------------


def zenoh_config(
    mode: str, *, connect: list[str] | None = None, listen: list[str] | None = None
) -> Any:
    """A zenoh.Config: ``mode`` "router", "client" or "peer"; multicast scouting off,
    so nothing is found except the endpoints named here; shared memory off.

    Zenoh's shared-memory transport (on by default in 1.x) gives every process a 16 MiB
    pool for payloads over 3 KiB, and the router maps every peer's pool: a hundred agents
    on one host cost 1.6 GiB of resident memory for payloads that fit in one TCP batch.
    """
    import zenoh

    if mode not in ("router", "client", "peer"):
        raise ArgumentError(f"mode: expected router, client or peer, got {mode!r}")
    cfg = zenoh.Config()
    cfg.insert_json5("mode", json.dumps(mode))
    cfg.insert_json5("scouting/multicast/enabled", "false")
    cfg.insert_json5("transport/shared_memory/enabled", "false")
    if connect:
        cfg.insert_json5("connect/endpoints", json.dumps(connect))
    if listen:
        cfg.insert_json5("listen/endpoints", json.dumps(listen))
    return cfg


class ZenohBus:
    """A :class:`Bus` on a Zenoh session (client of a router at ``connect`` by default).

    Publishers are declared once per key and reused, with congestion control BLOCK (a
    full transmit queue makes ``publish`` wait; it never drops). ``close`` undeclares
    everything and
    closes the session if this bus opened it (a ``session`` passed in stays open); using
    the bus afterwards raises :class:`BusClosedError`.
    """

    def __init__(self, connect: list[str], mode: str = "client", session: Any = None) -> None:
        import zenoh

        self._owns_session = session is None
        self._session = session or zenoh.open(zenoh_config(mode, connect=connect))
        self._publishers: dict[str, Any] = {}
        self._subs: list[Any] = []
        self._lock = threading.Lock()
        self.closed = False

    def publish(self, key: str, payload: bytes) -> None:
        if self.closed:
            raise BusClosedError("publish on a closed bus")
        pub = self._publishers.get(key)
        if pub is None:
            with self._lock:
                pub = self._publishers.get(key)
                if pub is None:
                    import zenoh

                    # block rather than drop under congestion: losses are the channel
                    # model's to decide, and records must not vanish in the transport
                    pub = self._session.declare_publisher(
                        key, congestion_control=zenoh.CongestionControl.BLOCK
                    )
                    self._publishers[key] = pub
        pub.put(payload)

    def subscribe(self, key_expr: str, callback: Callback) -> Subscription:
        if self.closed:
            raise BusClosedError("subscribe on a closed bus")

        def handler(sample: Any) -> None:
            callback(str(sample.key_expr), sample.payload.to_bytes())

        sub = self._session.declare_subscriber(key_expr, handler)
        self._subs.append(sub)
        return sub

    def close(self) -> None:
        if self.closed:
            return
        self.closed = True
        for entity in [*self._subs, *self._publishers.values()]:
            with contextlib.suppress(Exception):  # already gone with the session
                entity.undeclare()
        if self._owns_session:
            self._session.close()


# -- the asyncio bridge ------------------------------------------------------------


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
