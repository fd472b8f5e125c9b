"""The virtual leader V0 as its own process: it publishes the reference trajectory.

V0 (:class:`~fleet_agents.vehicle.VirtualLeader`) moves by the kinematics (2) and exactly
tracks its reference inputs (from the run config: random, straight, lawnmower or
waypoints). At each sample this process publishes
``V0State`` (exact pose and the next p reference inputs) on ``fleet/<run>/v0``: V0 is
not a vehicle, so this does not go through the acoustic channel. It runs on the same
clock loops as the agents.
"""

from __future__ import annotations

import os

from fleet_agents.comm.bus import Bus, FleetKeys
from fleet_agents.config import RunConfig
from fleet_agents.vehicle import VirtualLeader
from fleet_agents.wire.codec import Codec, ProtocolError
from fleet_agents.wire.messages import Ack, Hello, Shutdown, Tick

__all__ = ["VirtualLeaderProcess"]


class VirtualLeaderProcess:
    """V0's process logic on a :class:`Bus`."""

    vehicle = 0

    def __init__(self, config: RunConfig, run_id: str, key: bytes, bus: Bus) -> None:
        self.config = config
        self.keys = FleetKeys(run_id)
        self.bus = bus
        settings = config.controller.settings()
        self.codec = Codec(key, settings.horizon, settings.limits)
        self.leader = VirtualLeader(config)
        self.stopping = False
        self.last_sample = -1
        self.skipped_to = -1

    def subscriptions(self) -> list[str]:
        return [self.keys.control("tick"), self.keys.control("shutdown")]

    def hello(self) -> None:
        self.bus.publish(
            self.keys.control("hello"),
            self.codec.encode(Hello(role="v0", vehicle=0, pid=os.getpid(), protocol=1)),
        )

    def handle(self, key: str, payload: bytes) -> Tick | None:
        try:
            msg = self.codec.decode(payload)
        except ProtocolError:
            return None
        if isinstance(msg, Shutdown):
            self.stopping = True
        return msg if isinstance(msg, Tick) else None

    def barrier_met(self, tick: Tick) -> bool:
        return True

    def missing(self, tick: Tick) -> int:
        return 0

    def sample(self, k: int, missing: int = 0, now: float | None = None) -> Ack:
        self.bus.publish(self.keys.v0, self.codec.encode(self.leader.state(k)))
        self.last_sample = k
        return Ack(vehicle=0, sample=k, sent_seq=k)

    def ack(self, ack: Ack) -> None:
        self.bus.publish(self.keys.control("ack/0"), self.codec.encode(ack))
