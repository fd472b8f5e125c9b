"""``fleet bench soak``: a long lossy mission on the in-process engine.

The paper's fleet (or any config) over Gilbert-Elliott loss for many samples, with no
fault injected: every vehicle held out of the formation is a false verdict. The run
keeps no record (a 100,000-sample record is gigabytes; the record's streaming is its
own matter): a light sink counts what the vehicles report and keeps the last state of
each. Reported: samples per second, the process RSS at the start and the end (and its
peak), false substitutions (a vehicle held out by a strict majority of those in the
plane: the fleet re-formed without it) and false verdicts (one vehicle holding another
out), the views at the end and any vehicle still out of the plane.
"""

from __future__ import annotations

import secrets
import time
from collections import Counter
from collections.abc import Callable
from typing import Any

import psutil

from fleet_agents.comm.bus import FleetKeys
from fleet_agents.config import RunConfig, load_config
from fleet_agents.wire.codec import Codec
from fleet_agents.wire.messages import OUT_OF_PLANE, FleetEvent, Message, Telemetry
from orchestrator.chaos import PAPER
from orchestrator.inprocess import InProcessFleet

__all__ = ["run_soak", "soak_config"]


class _Sink:
    """What :class:`InProcessFleet` hands its recorder, counted instead of kept."""

    def __init__(self, run_id: str) -> None:
        self.keys = FleetKeys(run_id)
        self.last: dict[int, Telemetry] = {}
        self.events: Counter[str] = Counter()
        self.rows = 0

    def add(self, msg: Message) -> None:
        if isinstance(msg, Telemetry):
            self.last[msg.vehicle] = msg
            self.rows += 1
        elif isinstance(msg, FleetEvent):
            self.events[msg.event] += 1

    def add_channel(self, _k: int, _v: int, _rows: list[list[Any]]) -> None:
        return None


def soak_config(samples: int, loss: float, burst: float, seed: int) -> RunConfig:
    return load_config(
        PAPER,
        [
            f"run.samples={samples}",
            f"run.seed={seed}",
            "faults=[]",
            f"channel.loss={{kind: gilbert_elliott, loss_rate: {loss}, mean_burst: {burst}}}",
        ],
    )


def run_soak(
    config: RunConfig,
    progress: Callable[[int, int], None] | None = None,
    every: int = 1000,
) -> dict[str, Any]:
    """Run ``config`` for its samples with no record; the report (module docstring)."""
    proc = psutil.Process()
    sink = _Sink(f"soak-{secrets.token_hex(3)}")
    settings = config.controller.settings()
    codec = Codec(secrets.token_bytes(32), settings.horizon, settings.limits)
    fleet = InProcessFleet(config, sink, codec)  # type: ignore[arg-type]
    n = config.fleet.vehicles
    held: set[int] = set()  # vehicles the fleet holds out now
    substitutions = 0
    verdicts = 0
    removed_before: dict[int, frozenset[int]] = {}
    rss: list[tuple[int, int]] = []
    t0 = time.monotonic()
    for k in range(config.run.samples):
        fleet.step(k)
        in_plane = [t for t in sink.last.values() if t.fault not in OUT_OF_PLANE]
        votes: Counter[int] = Counter()
        for t in in_plane:
            now = frozenset(t.removed)
            verdicts += len(now - removed_before.get(t.vehicle, frozenset()))
            removed_before[t.vehicle] = now
            votes.update(now)
        out = {v for v, c in votes.items() if 2 * c > len(in_plane)}
        substitutions += len(out - held)
        held = out
        if k % every == 0 or k == config.run.samples - 1:
            rss.append((k, proc.memory_info().rss))
            if progress:
                progress(k + 1, config.run.samples)
    wall = time.monotonic() - t0
    final = sink.last
    views = Counter(tuple(t.removed) for t in final.values() if t.fault not in OUT_OF_PLANE)
    return {
        "vehicles": n,
        "samples": config.run.samples,
        "loss": config.channel.loss.model_dump(),
        "seed": config.run.seed,
        "wall_s": wall,
        "samples_per_s": config.run.samples / wall,
        "rss_start_mib": rss[0][1] / 2**20,
        "rss_end_mib": rss[-1][1] / 2**20,
        "rss_peak_mib": max(r for _, r in rss) / 2**20,
        "rss_trace": [(k, round(r / 2**20, 1)) for k, r in rss],
        "false_substitutions": substitutions,
        "false_substitutions_per_10000": 1e4 * substitutions / config.run.samples,
        "false_verdicts": verdicts,
        "views_at_end": {";".join(map(str, v)) or "-": c for v, c in views.items()},
        "out_of_plane_at_end": sorted(v for v, t in final.items() if t.fault in OUT_OF_PLANE),
        "telemetry_rows": sink.rows,
        "events": dict(sink.events),
    }
