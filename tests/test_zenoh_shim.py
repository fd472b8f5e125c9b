"""Two processes exchange state broadcasts through the shim over real Zenoh (loopback)."""

from __future__ import annotations

import json
import threading

import pytest

from channel_models import BernoulliLoss, Channel, ChannelParams, Transmission
from fleet_agents.comm.bus import FleetKeys
from fleet_agents.wire.codec import Codec
from fleet_agents.wire.messages import Hello, Tick
from orchestrator.router import EmbeddedRouter
from tests.procs import children, spawn

pytestmark = pytest.mark.zenoh

KEY = b"zenoh-shim-test-key-0000"
COUNT, LOSS, SEED = 2000, 0.3, 42


def test_state_broadcasts_through_the_shim_lose_what_the_channel_decides() -> None:
    keys = FleetKeys("zshim")
    codec = Codec(KEY, horizon=5)
    with EmbeddedRouter() as router, children() as procs:
        bus = router.bus()
        hellos: set[int] = set()
        ready = threading.Event()

        def on_hello(_key: str, payload: bytes) -> None:
            msg = codec.decode(payload)
            if isinstance(msg, Hello):
                hellos.add(msg.vehicle)
                if hellos >= {1, 2}:
                    ready.set()

        bus.subscribe(keys.control("hello"), on_hello)
        common = [
            "--endpoint",
            router.endpoint,
            "--run",
            keys.run,
            "--key",
            KEY.hex(),
            "--count",
            str(COUNT),
            "--loss",
            str(LOSS),
            "--seed",
            str(SEED),
            "--timeout",
            "60",
        ]
        receiver = spawn(
            procs,
            "tests.peers.shim_peer",
            [*common, "--vehicle", "2", "--peer", "1", "--role", "receiver"],
        )
        sender = spawn(
            procs, "tests.peers.shim_peer", [*common, "--vehicle", "1", "--role", "sender"]
        )
        assert ready.wait(30), f"no readiness from both peers, got {hellos}"
        bus.publish(keys.control("tick"), codec.encode(Tick(sample=0, time_s=0.0)))
        out, err = receiver.communicate(timeout=90)
        assert receiver.returncode == 0, err[-2000:]
        sender.communicate(timeout=30)
        assert sender.returncode == 0
        bus.close()
    report = json.loads(out.strip().splitlines()[-1])
    assert report["started"]
    assert report["stats"]["envelopes_heard"] == COUNT  # Zenoh lost nothing on loopback
    assert report["inbox_dropped"] == 0
    delivered = report["delivered"]
    # exactly what the channel model decides for these packets ...
    channel = Channel(ChannelParams(bitrate_bps=2000.0, loss=BernoulliLoss(LOSS)), SEED)
    expected = [
        d.seq
        for d in channel.decide(
            [Transmission(1, k, float(k), (0.0, 0.0), 256) for k in range(COUNT)], 2, (3.0, 0.0)
        )
        if d.delivered
    ]
    assert delivered == expected
    # ... which is the configured loss, within 3 sigma
    measured = 1 - len(delivered) / COUNT
    assert abs(measured - LOSS) < 3 * (LOSS * (1 - LOSS) / COUNT) ** 0.5
    assert report["stats"]["dropped:loss"] == COUNT - len(delivered)
