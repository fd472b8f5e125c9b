"""A process that sends or receives state broadcasts through the shim over real Zenoh.

Run by tests/test_zenoh_shim.py: it connects to the test's router, subscribes, says
Hello (the readiness handshake), waits for the start tick, then either sends ``count``
state broadcasts (sender) or collects them until it holds all of them or times out
(receiver), and prints one JSON line with what it saw.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import sys
import time

from channel_models import BernoulliLoss, Channel, ChannelParams
from fleet_agents.comm.bus import FleetKeys
from fleet_agents.comm.shim import AcousticShim
from fleet_agents.comm.zenoh_bus import ZenohBus
from fleet_agents.process.inbox import AsyncInbox
from fleet_agents.wire.codec import Codec
from fleet_agents.wire.messages import Ack, Hello, StateBroadcast, Tick

PROFILE = tuple((0.3, 0.0, 0.0) for _ in range(5))


async def main(args: argparse.Namespace) -> int:
    keys = FleetKeys(args.run)
    codec = Codec(bytes.fromhex(args.key), horizon=5)
    channel = Channel(ChannelParams(bitrate_bps=2000.0, loss=BernoulliLoss(args.loss)), args.seed)
    bus = ZenohBus([args.endpoint])
    shim = AcousticShim(bus, keys, codec, channel, args.vehicle)
    inbox = AsyncInbox(asyncio.get_running_loop(), maxsize=100_000)
    for key in [*shim.subscriptions, keys.control("tick"), keys.control("ack/*")]:
        bus.subscribe(key, inbox.push)
    bus.publish(
        keys.control("hello"),
        codec.encode(Hello(role="agent", vehicle=args.vehicle, pid=os.getpid(), protocol=1)),
    )
    deadline = time.monotonic() + args.timeout
    started = False
    got: list[int] = []
    try:
        while time.monotonic() < deadline:
            try:
                key, payload = await asyncio.wait_for(inbox.get(), timeout=0.5)
            except TimeoutError:
                continue
            if key in shim.subscriptions or key.startswith(keys.acoustic_all[:-1]):
                shim.on_payload(key, payload)
            elif key == keys.control("tick") and isinstance(codec.decode(payload), Tick):
                started = True
                if args.role == "sender":
                    for k in range(args.count):
                        shim.send(
                            StateBroadcast(
                                sender=args.vehicle, sample=k, pose=(0.0, 0.0, 0.0), profile=PROFILE
                            ),
                            float(k),
                            (0.0, 0.0),
                        )
                    bus.publish(
                        keys.control(f"ack/{args.vehicle}"),
                        codec.encode(Ack(vehicle=args.vehicle, sample=args.count)),
                    )
                    break
            if (
                args.role == "receiver"
                and started
                and all(shim.holds(args.peer, q) for q in range(args.count))
            ):
                break
        if args.role == "receiver":
            got = [m.sample for m in shim.collect(1e9, (3.0, 0.0))]  # type: ignore[attr-defined]
        print(
            json.dumps(
                {
                    "role": args.role,
                    "started": started,
                    "delivered": got,
                    "stats": dict(shim.stats),
                    "inbox_dropped": inbox.dropped,
                }
            )
        )
        return 0
    finally:
        bus.close()


if __name__ == "__main__":
    parser = argparse.ArgumentParser()
    parser.add_argument("--endpoint", required=True)
    parser.add_argument("--run", required=True)
    parser.add_argument("--key", required=True)
    parser.add_argument("--vehicle", type=int, required=True)
    parser.add_argument("--peer", type=int, default=1)
    parser.add_argument("--role", choices=["sender", "receiver"], required=True)
    parser.add_argument("--count", type=int, default=1000)
    parser.add_argument("--loss", type=float, default=0.0)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--timeout", type=float, default=60.0)
    sys.exit(asyncio.run(main(parser.parse_args())))
