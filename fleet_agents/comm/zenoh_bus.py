"""The :class:`Bus` on Eclipse Zenoh: the product's transport between processes."""

from __future__ import annotations

import contextlib
import json
import threading
from typing import Any

from fleet_agents.comm.bus import Callback, Subscription
from fleet_agents.errors import ArgumentError, BusClosedError

__all__ = ["ZenohBus", "zenoh_config"]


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
