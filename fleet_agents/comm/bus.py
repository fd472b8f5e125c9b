"""The message bus: one small interface, a Zenoh implementation and an in-memory one.

Everything that crosses between processes goes through a :class:`Bus`: ``publish``
bytes on a key, ``subscribe`` a callback to a key expression.
:class:`~fleet_agents.comm.zenoh_bus.ZenohBus` is the
product (a Zenoh client session, or a peer on an endpoint); :class:`InMemoryBus` runs
several endpoints in one process for fast tests. Zenoh calls subscribers back on its
own threads; :class:`fleet_agents.process.inbox.AsyncInbox` is the one bridge into
asyncio, with a bounded queue and a stated drop policy.

Key expressions carry the run id (:class:`FleetKeys`), so several runs can share one
router.
"""

from __future__ import annotations

import re
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

from fleet_agents.errors import ArgumentError, BusClosedError

__all__ = [
    "Bus",
    "BusClosedError",
    "FleetKeys",
    "InMemoryBus",
    "InMemoryHub",
    "Subscription",
    "key_matches",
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
        """Acoustic envelopes sent by ``sender`` (without spatial cells)."""
        return f"{self.root}/acoustic/{sender}"

    @property
    def acoustic_all(self) -> str:
        """Every envelope (without spatial cells)."""
        return f"{self.root}/acoustic/*"

    def acoustic_from(self, cx: int, cy: int, sender: int) -> str:
        """Acoustic envelopes ``sender`` sends from cell (``cx``, ``cy``) (with spatial
        cells, :mod:`fleet_agents.comm.cells`)."""
        return f"{self.root}/acoustic/{cx}/{cy}/{sender}"

    def acoustic_cell(self, cx: int, cy: int) -> str:
        """Every envelope sent from cell (``cx``, ``cy``)."""
        return f"{self.root}/acoustic/{cx}/{cy}/*"

    def control(self, name: str) -> str:
        """Control messages: ``hello``, ``tick``, ``ack/<id>``, ``shutdown``."""
        return f"{self.root}/control/{name}"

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

    def bus(self) -> InMemoryBus:
        return InMemoryBus(self)

    def _route(self, key: str, payload: bytes) -> None:
        with self._lock:
            targets = self._routes.get(key)
            if targets is None:  # matched once per key until the subscriptions change
                targets = [entry for entry in self._subs if key_matches(entry[0], key)]
                self._routes[key] = targets
            live = [cb for _, cb, bus in targets if not bus.closed]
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
