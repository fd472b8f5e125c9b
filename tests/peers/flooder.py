"""An intruder on a running fleet's Zenoh network: it captures every message of the run
and floods the run's keys with replays, mutated copies and garbage.

Run by tests/test_replay_flood.py: it connects to the run's router as a client,
subscribes to ``fleet/<run>/**``, prints ``{"ready": true}`` once subscribed, then
publishes ``rate`` messages per second, in turn: an exact replay of a captured message
(any age, to its own key; half of them old ticks), a copy with one byte flipped, and
random bytes (1-300) to a captured key or to the tick key. It needs no fleet key: an
exact replay is authentic.
On SIGTERM (or after ``duration`` s) it prints one JSON line with what it did.
"""

from __future__ import annotations

import argparse
import collections
import json
import random
import signal
import sys
import threading
import time
from typing import Any

from fleet_agents.comm.bus import FleetKeys
from fleet_agents.comm.zenoh_bus import ZenohBus


def main(args: argparse.Namespace) -> int:
    keys = FleetKeys(args.run)
    rng = random.Random(args.seed)
    bus = ZenohBus([args.endpoint])
    captured: list[tuple[str, bytes]] = []
    ticks: list[bytes] = []  # the orchestrator's ticks: half the replays are old ticks
    tick_key = keys.control("tick")
    ours: collections.deque[int] = collections.deque(maxlen=20_000)
    ours_set: set[int] = set()
    lock = threading.Lock()
    counts: collections.Counter[str] = collections.Counter()

    def capture(key: str, payload: bytes) -> None:
        h = hash((key, payload))
        with lock:
            if h in ours_set:  # our own flood, heard back
                return
            counts["captured"] += 1
            if key == tick_key:
                ticks.append(payload)
            if len(captured) < 50_000:
                captured.append((key, payload))
            else:
                captured[rng.randrange(len(captured))] = (key, payload)

    bus.subscribe(f"{keys.root}/**", capture)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    print(json.dumps({"ready": True}), flush=True)
    period = 1.0 / args.rate
    next_at = time.monotonic()
    end = time.monotonic() + args.duration
    n = 0
    while not stop.is_set() and time.monotonic() < end:
        kind = ("replay", "mutated", "garbage")[n % 3]
        with lock:
            pick = captured[rng.randrange(len(captured))] if captured else None
            if kind == "replay" and ticks and rng.random() < 0.5:
                pick = (tick_key, ticks[rng.randrange(len(ticks))])
        if pick is None:
            time.sleep(0.01)
            continue
        key, payload = pick
        if kind == "mutated":
            data = bytearray(payload)
            i = rng.randrange(len(data))
            data[i] ^= 1 << rng.randrange(8)
            payload = bytes(data)
        elif kind == "garbage":
            payload = rng.randbytes(rng.randint(1, 300))
            key = keys.control("tick") if rng.random() < 0.3 else key
        h = hash((key, payload))
        with lock:
            if len(ours) == ours.maxlen:
                ours_set.discard(ours[0])
            ours.append(h)
            ours_set.add(h)
        bus.publish(key, payload)
        counts[kind] += 1
        n += 1
        next_at += period
        pause = next_at - time.monotonic()
        if pause > 0:
            time.sleep(pause)
        elif pause < -0.5:  # fell behind (a loaded machine): do not burst to catch up
            next_at = time.monotonic()
    bus.close()
    report: dict[str, Any] = dict(counts)
    print(json.dumps(report), flush=True)
    return 0


if __name__ == "__main__":
    parser = argparse.ArgumentParser(description=__doc__)
    parser.add_argument("--endpoint", required=True)
    parser.add_argument("--run", required=True)
    parser.add_argument("--rate", type=float, default=2000.0)
    parser.add_argument("--duration", type=float, default=120.0)
    parser.add_argument("--seed", type=int, default=1)
    sys.exit(main(parser.parse_args()))
