"""Randomized fault schedules on the in-process engine (the FoundationDB way).

A :class:`Schedule` is a fleet of 3-12 gliders and a few :class:`Fault` s at given
samples: kills, stops, dead, mute and deaf modems, actuator and compass faults
(recoverable or not), partitions into 2 or 3 groups, one-way link blackouts, loss bursts
on every link. At
most (n - 1) / 2 vehicles leave for good (kills and unrecoverable faults), so a
majority survives (with fewer, every survivor rightly steps down and stays down). The
run lasts ``tail`` samples after the last fault heals, plus time for a stopped glider,
which coasts, to catch up. A schedule is a list of ``--set`` overrides of
``configs/paper.yaml`` (:meth:`Schedule.command`) or one config file
(:meth:`Schedule.config_yaml`): any failure replays with ``fleet run``.

Two sources draw them: :func:`random_schedule` from a seed (``fleet bench chaos
--random N``), and a Hypothesis strategy in the tests (``tests/strategies.py``), whose
shrinking turns a failing schedule into a minimal one.

:func:`check_schedule` lists, from the record, the violations of the invariants:

1. nobody follows (steers by the broadcasts of: the record's ``followed``) a vehicle it
   holds faulty;
2. nobody follows a vehicle that left (killed, or escaped after an unrecoverable fault)
   for more than p + 2 samples after it left (it may still be its leader in the
   formation, not yet held faulty on a lossy channel, while it follows V0 as a proxy);
   an unrecoverable fault of a primary compass that strikes after the vehicle went over
   to its backup compass (the record's ``fdi_reconfigured``) is no departure: the
   vehicle no longer reads that compass;
3. from ``AGREE_WITHIN`` samples after the last fault heals to the end, the vehicles in
   the plane hold one view at every sample, and it removes exactly the vehicles that
   left;
4. vehicles in the plane stay at least ``min_separation_m - SEPARATION_TOLERANCE_M``
   apart (true positions);
5. every vehicle that is alive and running is recorded at every sample;
6. nobody removes a vehicle that no fault touched (in schedules without loss bursts,
   where silence is a fault of everyone's links);
7. every vehicle that did not leave is back in the plane at the end.

The formation error over the last 10 samples is reported beside them (``re-formed``:
under 3 m); it measures control, not the protocol (see the README).
"""

from __future__ import annotations

import json
import multiprocessing
import tempfile
import time
from collections.abc import Callable, Iterable, Sequence
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from fleet_agents.config import load_config
from fleet_agents.wire.messages import FaultStatus
from orchestrator.chaos import (
    OUT_OF_PLANE_CODES,
    PAPER,
    Scenario,
    check_invariants,
    read_telemetry,
    removed_of,
)
from orchestrator.inprocess import run_inprocess
from orchestrator.record import parse_removed

__all__ = [
    "AGREE_WITHIN",
    "KINDS",
    "SEPARATION_TOLERANCE_M",
    "Fault",
    "Schedule",
    "check_schedule",
    "fits",
    "random_schedule",
    "run_random",
    "run_schedule",
]

KINDS = (
    "kill",
    "stop",
    "modem",
    "mute",
    "deaf",
    "actuator",
    "compass",
    "partition",
    "drop_link",
    "loss",
)
"""Fault kinds: "modem" is a dead modem, "mute" and "deaf" one that only hears or is
only heard."""
_MODEMS = ("modem", "mute", "deaf")
AGREE_WITHIN = 15
"""Samples after the last fault heals by which the views must agree (3 windows p)."""
SEPARATION_TOLERANCE_M = 0.1
"""How far under ``controller.min_separation_m`` two vehicles in the plane may come."""
HORIZON = 5  # configs/paper.yaml's p
_COAST = 6  # samples to catch up per sample a stopped glider coasted (speed margin ~1/6)
_ESCAPING = str(int(FaultStatus.ESCAPING))  # as the telemetry's fault column has it


@dataclass(frozen=True)
class Fault:
    """One fault. ``length`` in samples (0: for good); ``vehicle`` the one it hits (of
    a ``drop_link``, the sender whose frames ``other`` stops receiving); ``groups`` of a
    partition; ``value`` the loss probability of a burst, or the bias of an actuator
    (rad per sample on w) or compass (rad) fault; ``recoverable`` whether the redundant
    unit takes over."""

    kind: str
    start: int
    length: int = 0
    vehicle: int = 0
    other: int = 0
    groups: tuple[tuple[int, ...], ...] = ()
    value: float = 0.0
    recoverable: bool = True

    @property
    def leaves(self) -> bool:
        """The vehicle leaves the fleet for good (dies, or escapes to the surface)."""
        return self.kind == "kill" or (
            self.kind in ("actuator", "compass") and not self.recoverable
        )

    @property
    def heals_at(self) -> int:
        """The sample from which the fault no longer acts (its start if it is for good:
        from then on the fleet has only to re-form without the vehicle)."""
        return self.start + self.length

    def fault_entry(self) -> str | None:
        """Its entry in the config's ``faults`` list, or None (a ``chaos`` rule)."""
        v, at = self.vehicle, self.start
        if self.kind == "kill":
            return f"{{vehicle: {v}, at_sample: {at}, kind: kill}}"
        if self.kind == "stop":
            return f"{{vehicle: {v}, at_sample: {at}, kind: stop, duration: {self.length}}}"
        if self.kind in _MODEMS:
            mode = "dead" if self.kind == "modem" else self.kind
            return (
                f"{{vehicle: {v}, at_sample: {at}, kind: modem, mode: {mode}, "
                f"duration: {self.length}}}"
            )
        if self.kind in ("actuator", "compass"):
            part = (
                "kind: actuator, channel: w, mode: bias"
                if self.kind == "actuator"
                else "kind: compass"
            )
            return (
                f"{{vehicle: {v}, at_sample: {at}, {part}, value: {self.value}, "
                f"recoverable: {str(self.recoverable).lower()}}}"
            )
        return None

    def chaos_entry(self) -> str | None:
        """Its entry in the config's ``chaos`` list, or None (a ``faults`` entry)."""
        end = self.heals_at
        if self.kind == "partition":
            groups = json.dumps([list(g) for g in self.groups])
            return f"{{kind: partition, start_s: {self.start}, end_s: {end}, groups: {groups}}}"
        if self.kind == "drop_link":
            return (
                f"{{kind: drop_link, start_s: {self.start}, end_s: {end}, "
                f"src: {self.vehicle}, dst: {self.other}}}"
            )
        if self.kind == "loss":
            return (
                f"{{kind: override_loss, start_s: {self.start}, end_s: {end}, loss: {self.value}}}"
            )
        return None


@dataclass(frozen=True)
class Schedule:
    seed: int
    vehicles: int
    faults: tuple[Fault, ...]
    tail: int = 60

    @property
    def last_heal(self) -> int:
        return max((f.heals_at for f in self.faults), default=0)

    @property
    def samples(self) -> int:
        coast = max((f.length for f in self.faults if f.kind == "stop"), default=0)
        return self.last_heal + self.tail + _COAST * coast

    @property
    def left(self) -> dict[int, int]:
        """Vehicles that leave for good: the sample their fault starts."""
        return {f.vehicle: f.start for f in self.faults if f.leaves}

    @property
    def killed(self) -> dict[int, int]:
        return {f.vehicle: f.start for f in self.faults if f.kind == "kill"}

    @property
    def gaps(self) -> frozenset[int]:
        """Vehicles missing from some samples of the record (stopped or killed)."""
        return frozenset(f.vehicle for f in self.faults if f.kind in ("stop", "kill"))

    @property
    def lossy(self) -> bool:
        return any(f.kind == "loss" for f in self.faults)

    def touched(self) -> set[int]:
        """Every vehicle some fault acts on. A partition touches every vehicle outside
        a group holding a strict majority of those alive then (all, if none does); so do
        faults that silence half the fleet or more at once (kills, stops, modems, from
        their start to p samples after they heal): every vehicle may lose its majority
        then, and rightly step down, which the others see; so does a partition whose
        largest group, less the vehicles those faults silence meanwhile, holds no strict
        majority."""
        n = self.vehicles
        quiet = [
            (f.start, f.start if f.leaves else f.heals_at + HORIZON, f.vehicle)
            for f in self.faults
            if f.kind in ("kill", "stop", *_MODEMS) or f.leaves
        ]
        for k in sorted({a for a, _, _ in quiet}):
            silent = {v for a, b, v in quiet if a <= k and (k < b or b == a)}
            if 2 * (n - len(silent)) <= n:
                return set(range(1, n + 1))
        out: set[int] = set()
        for f in self.faults:
            if f.kind == "partition":
                alive = [
                    v
                    for v in range(1, self.vehicles + 1)
                    if self.left.get(v, f.start + 1) > f.start
                ]
                big = max(f.groups, key=len)
                # the largest group less whoever else falls silent while it is cut off
                # (random schedule 3782: V2 cut off and V3 mute, and V1 heard nobody)
                end = f.heals_at + HORIZON
                quiet_then = {v for a, b, v in quiet if a < end and (b == a or b > f.start)}
                held = [v for v in big if v in alive and v not in quiet_then]
                keep = set(held) if 2 * len(held) > len(alive) else set()
                out |= set(range(1, self.vehicles + 1)) - keep
            elif f.kind == "drop_link":
                out |= {f.vehicle, f.other}
            elif f.kind != "loss":
                out.add(f.vehicle)
        return out

    @property
    def overrides(self) -> list[str]:
        faults = [e for f in self.faults if (e := f.fault_entry()) is not None]
        chaos = [e for f in self.faults if (e := f.chaos_entry()) is not None]
        return [
            f"fleet.vehicles={self.vehicles}",
            f"run.seed={self.seed}",
            f"run.samples={self.samples}",
            f"faults=[{', '.join(faults)}]",
            f"chaos=[{', '.join(chaos)}]",
        ]

    def command(self) -> str:
        """The command that replays it."""
        sets = " ".join(f"--set '{o}'" for o in self.overrides)
        return f"fleet run configs/paper.yaml --engine inprocess {sets}"

    def config_yaml(self) -> str:
        """A config file that replays it: ``fleet run FILE``."""
        config = load_config(PAPER, [*self.overrides, "run.engine=inprocess"])
        text: str = yaml.safe_dump(config.model_dump(mode="json"), sort_keys=False)
        return text


def fits(n: int, faults: Sequence[Fault]) -> list[Fault]:
    """Drop faults that would leave no majority, or hit a vehicle twice for good."""
    kept: list[Fault] = []
    gone: set[int] = set()
    for f in faults:
        if f.leaves:
            if f.vehicle in gone or len(gone) + 1 > (n - 1) // 2:
                continue
            gone.add(f.vehicle)
        if f.kind == "drop_link" and f.vehicle == f.other:
            continue
        kept.append(f)
    return kept


def random_schedule(seed: int, tail: int = 60) -> Schedule:
    """One random schedule (a pure function of ``seed``): a fleet of 3-12, 1-4 faults
    starting at samples 15-79 and lasting 2-29 samples."""
    rng = np.random.default_rng(seed)
    n = int(rng.integers(3, 13))
    faults = []
    for _ in range(int(rng.integers(1, 5))):
        kind = str(rng.choice(KINDS))
        start = int(rng.integers(15, 80))
        length = int(rng.integers(2, 30))
        v = int(rng.integers(1, n + 1))
        if kind in ("kill", "actuator", "compass"):
            recoverable = bool(rng.integers(0, 2))
            value = round(float(rng.choice([-1, 1]) * rng.uniform(0.03, 0.08)), 3)
            if kind == "compass":
                value = round(value * 10, 2)  # 0.3-0.8 rad
            faults.append(Fault(kind, start, 0, v, value=value, recoverable=recoverable))
        elif kind == "stop" or kind in _MODEMS:
            faults.append(Fault(kind, start, length, v))
        elif kind == "partition":
            order = tuple(int(x) for x in rng.permutation(np.arange(1, n + 1)))
            parts = int(rng.integers(2, 4))
            cuts = sorted(int(c) for c in rng.choice(np.arange(1, n), parts - 1, replace=False))
            groups = tuple(order[a:b] for a, b in zip([0, *cuts], [*cuts, n], strict=True))
            faults.append(Fault(kind, start, length, groups=groups))
        elif kind == "drop_link":
            w = int(rng.integers(1, n + 1))
            faults.append(Fault(kind, start, length, v, other=w))
        else:
            loss = round(float(rng.uniform(0.2, 0.6)), 2)
            faults.append(Fault("loss", start, length, value=loss))
    return Schedule(seed, n, tuple(fits(n, faults)), tail)


def check_schedule(
    schedule: Schedule, run_dir: Path, summary: dict[str, Any], min_separation_m: float = 1.0
) -> list[str]:
    """Every violation of the invariants (see the module docstring); empty if none."""
    p = HORIZON
    scenario = Scenario("random", gaps=set(schedule.gaps), error_m=float("inf"))
    # check_invariants: (1), (5), and the end of (3); its error bound is off here
    problems = [
        x
        for x in check_invariants(run_dir, summary, scenario, p)
        if not x.startswith("formation error")
    ]
    rows = read_telemetry(run_dir)
    left = dict(schedule.left)
    backup = _on_backup_compass(run_dir)
    for v in list(left):  # an escape leaves when the vehicle says it escapes
        escaped = [
            int(r["sample"]) for r in rows if r["vehicle"] == str(v) and r["fault"] == _ESCAPING
        ]
        if escaped and v not in schedule.killed:
            left[v] = min(escaped)
        elif not escaped and all(
            f.kind == "compass" and backup.get(v, f.start) < f.start
            for f in schedule.faults
            if f.vehicle == v and f.leaves
        ):
            # an unrecoverable fault of the primary compass after the vehicle went over
            # to its backup compass (an earlier, recoverable fault of it): the vehicle
            # no longer reads that compass, and rightly flies on
            del left[v]
    for v, at in left.items():  # (2)
        late = [r for r in rows if int(r["followed"]) == v and int(r["sample"]) > at + p + 2]
        if late:
            problems.append(
                f"V{late[0]['vehicle']} follows V{v}, gone at {at}, at {late[0]['sample']}"
            )
    gone = set(left) & {int(r["vehicle"]) for r in rows}
    by_sample: dict[int, list[dict[str, str]]] = {}
    for r in rows:
        if r["fault"] not in OUT_OF_PLANE_CODES:
            by_sample.setdefault(int(r["sample"]), []).append(r)
    agree_from = schedule.last_heal + AGREE_WITHIN
    for k in sorted(by_sample):  # (3)
        if k < agree_from:
            continue
        views = {parse_removed(r["removed"]) for r in by_sample[k]}
        if len(views) != 1:
            problems.append(f"views differ at {k} ({AGREE_WITHIN} after the last heal): {views}")
            break
        if removed_of(by_sample[k][0]) != set(left):
            problems.append(
                f"the view at {k} removes {sorted(removed_of(by_sample[k][0]))}, "
                f"expected the vehicles that left: {sorted(left)}"
            )
            break
    sep = summary["min_separation"]
    if sep is not None and sep < min_separation_m - SEPARATION_TOLERANCE_M:  # (4)
        problems.append(f"in-plane separation {sep:.3f} m < {min_separation_m} m")
    if not schedule.lossy:  # (6)
        touched = schedule.touched() | gone
        for r in rows:
            wrong = removed_of(r) - touched
            if r["fault"] not in OUT_OF_PLANE_CODES and wrong:
                problems.append(
                    f"V{r['vehicle']} removes {sorted(wrong)}, untouched by any fault, "
                    f"at {r['sample']}"
                )
                break
    last = max(int(r["sample"]) for r in rows)  # (7)
    final = {int(r["vehicle"]): r for r in rows if int(r["sample"]) == last}
    out = [v for v, r in final.items() if v not in left and r["fault"] in OUT_OF_PLANE_CODES]
    if out:
        problems.append(f"not back in the plane at the end: {sorted(out)}")
    return problems


def _on_backup_compass(run_dir: Path) -> dict[int, int]:
    """The sample each vehicle's FDI went over to its backup compass, from the record
    (the first ``fdi_reconfigured`` event of the primary compass: its detail is
    ``"<part> (score ...)"``, and the backup's own part is ``compass_b``)."""
    first: dict[int, int] = {}
    with (run_dir / "events.jsonl").open() as fh:
        for line in fh:  # in sample order
            e = json.loads(line)
            part = str(e.get("detail", "")).split(" ", 1)[0]
            if e.get("event") == "fdi_reconfigured" and part == "compass":
                first.setdefault(int(e["subject"]), int(e["sample"]))
    return first


def final_error(run_dir: Path) -> float:
    """The largest formation error over the last 10 samples, vehicles in the plane (m)."""
    rows = read_telemetry(run_dir)
    last = max(int(r["sample"]) for r in rows)
    tail = [
        float(r["err_xy"])
        for r in rows
        if int(r["sample"]) > last - 10 and r["fault"] not in OUT_OF_PLANE_CODES and r["err_xy"]
    ]
    return max(tail, default=0.0)


@dataclass
class Outcome:
    schedule: Schedule
    problems: list[str]
    summary: dict[str, Any] = field(repr=False)
    final_error_m: float


def run_schedule(schedule: Schedule, run_dir: Path) -> Outcome:
    """Run one schedule on the in-process engine into ``run_dir`` and check it."""
    config = load_config(PAPER, [*schedule.overrides, "run.engine=inprocess"])
    result = run_inprocess(config, run_dir, log=lambda _t: None, figures=False)
    summary = result.summary
    problems = check_schedule(schedule, run_dir, summary, config.controller.min_separation_m)
    return Outcome(schedule, problems, summary, final_error(run_dir))


def _run_seed(seed: int) -> tuple[int, list[str], float | None, float]:
    """One seed's schedule, run in a folder of its own that is removed after the check:
    (seed, violations, minimum separation, final formation error)."""
    schedule = random_schedule(seed)
    with tempfile.TemporaryDirectory(prefix=f"fleet-random-{seed}-") as tmp:
        out = run_schedule(schedule, Path(tmp) / "run")
    sep = out.summary["min_separation"]
    return seed, out.problems, None if sep is None else float(sep), out.final_error_m


def run_random(
    count: int, first_seed: int = 1, log: Callable[[str], None] = print, jobs: int = 1
) -> dict[str, Any]:
    """Run ``count`` random schedules, ``jobs`` at a time (worker processes started by
    a fork server); returns the violations and the rates, in seed order."""
    if jobs < 1:
        raise ValueError(f"jobs: expected at least 1 worker, got {jobs}")
    failures: list[dict[str, Any]] = []
    separations: list[float] = []
    slow: list[dict[str, Any]] = []
    seeds = range(first_seed, first_seed + count)
    t0 = time.monotonic()
    if jobs == 1:
        results: Iterable[tuple[int, list[str], float | None, float]] = map(_run_seed, seeds)
        pool = None
    else:
        context = multiprocessing.get_context("forkserver")
        pool = ProcessPoolExecutor(max_workers=jobs, mp_context=context)
        results = pool.map(_run_seed, seeds)
    try:
        for seed, problems, sep, final_error in results:
            if sep is not None:
                separations.append(sep)
            if problems:
                failures.append(
                    {"seed": seed, "problems": problems, "replay": random_schedule(seed).command()}
                )
                log(f"seed {seed}: {problems[0]}")
            if final_error >= 3.0:
                slow.append({"seed": seed, "final_error_m": final_error})
    finally:
        if pool is not None:
            pool.shutdown(cancel_futures=True)
    minutes = (time.monotonic() - t0) / 60
    return {
        "schedules": count,
        "jobs": jobs,
        "violations": len(failures),
        "schedules_per_minute": count / minutes if minutes else None,
        "min_separation_m": min(separations, default=None),
        "not_reformed": len(slow),
        "failures": failures,
        "slow": slow,
    }
