"""Randomized fault schedules on the in-process engine (the FoundationDB way).

:func:`random_schedule` draws, from one seed, a fleet of 3-12 gliders and 1-4 faults at
random samples: kills, stops, partitions into 2 or 3 random groups, one-way link
blackouts, loss bursts on every link, dead modems. Kills are at most (n - 1) / 2, so a
majority of the fleet survives (with fewer, every survivor rightly steps down and stays
down). The run lasts until 60 samples after the last fault ends. The schedule is a list
of ``--set`` overrides of ``configs/paper.yaml``, so any failure replays with
``fleet run configs/paper.yaml --engine inprocess --set ...``.

:func:`check_schedule` lists the violations of, from the record:

- the chaos invariants (:func:`orchestrator.chaos.check_invariants`): nobody follows a
  vehicle it holds faulty; one view at the end among the vehicles in the plane; every
  live vehicle at every sample; the formation error of the last 10 samples under
  ``error_m`` (3 m: re-forming after a big reassignment is slow, see the README);
- nobody follows a killed vehicle for more than p + 2 samples after its kill;
- every vehicle that is not killed is back in the plane at the end.

The minimum in-plane separation is reported, not checked: the method has no collision
avoidance yet.
"""

from __future__ import annotations

import json
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from fleet_agents.config import load_config
from orchestrator.chaos import Scenario, check_invariants, read_telemetry
from orchestrator.inprocess import run_inprocess

__all__ = ["Schedule", "check_schedule", "random_schedule", "run_random"]

PAPER = Path(__file__).resolve().parent.parent / "configs" / "paper.yaml"
_KINDS = ("kill", "stop", "partition", "drop_link", "loss", "modem")


@dataclass(frozen=True)
class Schedule:
    seed: int
    vehicles: int
    samples: int
    overrides: list[str]
    killed: dict[int, int] = field(default_factory=dict)  # vehicle: sample
    gaps: frozenset[int] = frozenset()  # vehicles missing from some samples

    def command(self) -> str:
        """The command that replays it."""
        sets = " ".join(f"--set '{o}'" for o in self.overrides)
        return f"fleet run configs/paper.yaml --engine inprocess {sets}"


def random_schedule(seed: int) -> Schedule:
    """One random schedule (a pure function of ``seed``)."""
    rng = np.random.default_rng(seed)
    n = int(rng.integers(3, 13))
    faults: list[str] = []
    chaos: list[str] = []
    killed: dict[int, int] = {}
    gaps: set[int] = set()
    last_end = 0
    for _ in range(int(rng.integers(1, 5))):
        kind = str(rng.choice(_KINDS))
        start = int(rng.integers(15, 80))
        length = int(rng.integers(2, 30))
        v = int(rng.integers(1, n + 1))
        if kind == "kill":
            if v in killed or len(killed) + 1 > (n - 1) // 2:
                continue
            killed[v] = start
            faults.append(f"{{vehicle: {v}, at_sample: {start}, kind: kill}}")
            length = 0
        elif kind == "stop":
            gaps.add(v)
            faults.append(f"{{vehicle: {v}, at_sample: {start}, kind: stop, duration: {length}}}")
        elif kind == "modem":
            faults.append(f"{{vehicle: {v}, at_sample: {start}, kind: modem, duration: {length}}}")
        elif kind == "partition":
            order = [int(x) for x in rng.permutation(np.arange(1, n + 1))]
            parts = int(rng.integers(2, 4)) if n >= 3 else 2
            cuts = sorted(int(c) for c in rng.choice(np.arange(1, n), parts - 1, replace=False))
            groups = [order[a:b] for a, b in zip([0, *cuts], [*cuts, n], strict=True)]
            chaos.append(
                f"{{kind: partition, start_s: {start}, end_s: {start + length}, "
                f"groups: {json.dumps(groups)}}}"
            )
        elif kind == "drop_link":
            w = int(rng.integers(1, n + 1))
            if w == v:
                continue
            end = start + length
            chaos.append(f"{{kind: drop_link, start_s: {start}, end_s: {end}, src: {v}, dst: {w}}}")
        else:  # a loss burst on every link
            loss = round(float(rng.uniform(0.2, 0.6)), 2)
            chaos.append(
                f"{{kind: override_loss, start_s: {start}, end_s: {start + length}, loss: {loss}}}"
            )
        last_end = max(last_end, start + length)
    samples = last_end + 60
    overrides = [
        f"fleet.vehicles={n}",
        f"run.seed={seed}",
        f"run.samples={samples}",
        f"faults=[{', '.join(faults)}]",
        f"chaos=[{', '.join(chaos)}]",
    ]
    return Schedule(seed, n, samples, overrides, killed, frozenset(gaps | set(killed)))


def check_schedule(
    schedule: Schedule, run_dir: Path, summary: dict[str, Any], error_m: float = 3.0
) -> list[str]:
    """Every violation (see the module docstring); empty if none."""
    horizon = 5
    problems = check_invariants(
        run_dir, summary, Scenario("random", gaps=set(schedule.gaps), error_m=error_m), horizon
    )
    rows = read_telemetry(run_dir)
    for v, at in schedule.killed.items():
        late = [r for r in rows if int(r["leader"]) == v and int(r["sample"]) > at + horizon + 2]
        if late:
            problems.append(f"V{late[0]['vehicle']} follows killed V{v} at {late[0]['sample']}")
    last = max(int(r["sample"]) for r in rows)
    final = {int(r["vehicle"]): r for r in rows if int(r["sample"]) == last}
    out = [v for v, r in final.items() if v not in schedule.killed and r["fault"] != "0"]
    if out:
        problems.append(f"not back in the plane at the end: {sorted(out)}")
    return problems


def run_random(
    count: int, first_seed: int = 1, log: Callable[[str], None] = print
) -> dict[str, Any]:
    """Run ``count`` random schedules; returns the violations and the rates."""
    failures: list[dict[str, Any]] = []
    separations: list[float] = []
    t0 = time.monotonic()
    with tempfile.TemporaryDirectory(prefix="fleet-random-") as tmp:
        for seed in range(first_seed, first_seed + count):
            schedule = random_schedule(seed)
            config = load_config(PAPER, [*schedule.overrides, "run.engine=inprocess"])
            run_dir = Path(tmp) / f"s{seed}"
            outcome = run_inprocess(config, run_dir, log=lambda _t: None)
            found = check_schedule(schedule, run_dir, outcome.summary)
            if outcome.summary["min_separation"] is not None:
                separations.append(float(outcome.summary["min_separation"]))
            if found:
                failures.append({"seed": seed, "problems": found, "replay": schedule.command()})
                log(f"seed {seed}: {found[0]}")
    minutes = (time.monotonic() - t0) / 60
    return {
        "schedules": count,
        "violations": len(failures),
        "schedules_per_minute": count / minutes if minutes else None,
        "min_separation_m": min(separations, default=None),
        "separation_under_0_5_m": sum(1 for s in separations if s < 0.5),
        "failures": failures,
    }
