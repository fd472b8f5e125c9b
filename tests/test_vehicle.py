"""One vehicle's sample as both engines run it: node, plant and modem together.

The modem sends one frame at a time; these tests drive whole :class:`Vehicle` objects on
the in-process engine's hub at the times a real-time run gives them, and check what goes on the
air: a state broadcast is never sent after a newer one was made, so a modem that was
busy once is not a sample late for the rest of the run.
"""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest

from fleet_agents.comm.bus import FleetKeys
from fleet_agents.config import RunConfig, load_config
from fleet_agents.health.membership import MemberState
from fleet_agents.wire.codec import Codec
from fleet_agents.wire.messages import AcousticEnvelope, StateBroadcast
from orchestrator.inprocess import InProcessFleet
from orchestrator.record import Recorder

PAPER = Path(__file__).parent.parent / "configs" / "paper.yaml"
KEYS = FleetKeys("vehicle-test")


class Fleet:
    """Every vehicle of ``config`` on one in-memory hub, and every state broadcast put on
    the air, as ``(sender, sample it was made at, send time)``."""

    def __init__(self, config: RunConfig) -> None:
        self.codec = Codec(b"vehicle-test-key-0123456789", horizon=config.controller.horizon)
        engine = InProcessFleet(config, Recorder(None, KEYS, self.codec), self.codec)
        self.vehicles = engine.vehicles
        hub = engine.hub
        self.on_air: list[tuple[int, int, float]] = []
        self.made: dict[int, list[tuple[int, float]]] = {v: [] for v in self.vehicles}
        hub.bus().subscribe(KEYS.acoustic_all + "*", self._spy)

    def sample(self, v: int, k: int, now: float) -> None:
        """Vehicle ``v`` runs sample ``k`` at simulated time ``now``."""
        self.made[v].append((k, now))
        self.vehicles[v].sample(k, now)

    def _spy(self, _key: str, payload: bytes) -> None:
        env = self.codec.decode(payload)
        assert isinstance(env, AcousticEnvelope)
        msg = self.codec.decode(env.frame)
        if isinstance(msg, StateBroadcast):
            self.on_air.append((msg.sender, msg.sample, env.time_s))

    def stale_sends(self) -> list[tuple[int, int, float]]:
        """Broadcasts that went out after their sender had made a newer one: sent at or
        after the start of a later sample of its own."""
        return [
            (v, k, t)
            for v, k, t in self.on_air
            if any(later > k and when <= t for later, when in self.made[v])
        ]


def _paper(*sets: str) -> RunConfig:
    return load_config(PAPER, ["faults=[]", "run.samples=90", *sets])


def _stopped_in_real_time(
    fleet: Fleet, stopped: int, at: int, until: int, late_s: float, samples: int
) -> Iterator[int]:
    """A real-time run: every vehicle runs sample k at ``k + 0.01`` s, in turn; vehicle
    ``stopped`` is stopped in the middle of sample ``at`` and continued at ``until``:
    sample ``at`` ends ``late_s`` into sample ``until``, then it catches up to the wall
    clock at once (the process engine's clock loop). Yields each sample once run."""
    for k in range(samples):
        for v in fleet.vehicles:
            if v == stopped and at <= k < until:
                continue
            if v == stopped and k == until:
                fleet.sample(v, at, until + late_s)
                fleet.sample(v, k, until + late_s + 0.065)
                continue
            fleet.sample(v, k, k + 0.01)
        yield k


@pytest.mark.parametrize(
    ("stopped", "at", "until", "late_s"),
    [(3, 20, 39, 0.17), (3, 20, 39, 0.6), (1, 15, 30, 0.3), (5, 25, 33, 0.45)],
)
def test_a_vehicle_stopped_in_real_time_is_heard_fresh_and_stays_in(
    stopped: int, at: int, until: int, late_s: float
) -> None:
    """A vehicle stopped mid-sample comes back with its modem still sending the frame of
    the sample it was stopped in. Its next broadcast waits for the modem; the one after
    replaces it, so from then on each goes out at the sample it is made. (Flushed before
    the newest was queued, every broadcast went out a sample late for the rest of the
    run; everyone held the vehicle SUSPECT, and it stepped down every other sample.)"""
    fleet = Fleet(_paper())
    me = fleet.vehicles[stopped]
    steps = 0
    for k in _stopped_in_real_time(fleet, stopped, at, until, late_s, 90):
        if k < until + 12:
            continue
        # a few samples after it came back: everyone holds it in, at its new incarnation
        for v, vehicle in fleet.vehicles.items():
            if v != stopped:
                member = vehicle.node.membership.members[stopped]
                assert member.state == MemberState.ALIVE, (k, v, member)
        assert me.node.comm == "", (k, me.node.comm)
        steps += 1
    assert steps > 0
    assert fleet.stale_sends() == []


@pytest.mark.parametrize("bitrate", [667.0, 300.0, 150.0])
def test_a_broadcast_never_goes_out_after_a_newer_one_was_made(bitrate: float) -> None:
    """Whatever the modem's speed (a broadcast per sample, per two, per three samples),
    what it puts on the air is the newest state its vehicle made."""
    config = _paper(f"channel.bitrate_bps={bitrate}")
    fleet = Fleet(config)
    for _ in _stopped_in_real_time(fleet, 2, 20, 26, 0.4, 60):
        pass
    pace = config.broadcast_pace()
    sent = [k for v, k, _t in fleet.on_air if v == 4]
    assert len(sent) >= 60 // pace - 1
    assert fleet.stale_sends() == []
