"""How fast could the fleet have re-formed? A joint plan against a run's record.

After a change of slots, some vehicles ("movers") fly to new slots while the rest keep
theirs. This finds, for a run folder, the earliest sample ``K`` for which IPOPT finds
inputs for the movers from their recorded states at ``start`` that put every mover
within ``error_m`` of its slot at ``K``. The movers keep ``separation_m`` from each other
and from the recorded paths of the others in the plane at every sample. A plan respects
the bounds (1a) and rates (1b) of the run's config, under the kinematics (2). A mover's
slot is its desired displacement behind its leader: that leader's planned path if it
moves too, else its recorded one (V0's from ``telemetry_v0.csv``). A vehicle that was
stopped (no rows for a while, its glider coasting on its last input) is an obstacle on
the path it coasted, rebuilt with the kinematics; one that never comes back is not (as
in the record's own separation figure).

A plan is taken only when IPOPT solves it to its own tolerance and the plan, flown again
here with the kinematics, keeps every bound, rate, separation and slot to 1e-6. A plan
found is a witness: the movers could have been back by ``K``. Not finding one
for ``K - 1`` proves nothing (a local solver, from a few starts), so ``bound`` is an
upper bound on the optimum, to set beside the controller's ``recorded`` time. It is not
a controller: it knows the others' whole future and plans all movers together.

Needs the optional ``bench`` extra (casadi).
"""

from __future__ import annotations

import csv
import itertools
import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from channel_models.checks import FloatArray
from fleet_agents.config import load_config
from fleet_agents.control.kinematics import relative_displacement, vehicle_step
from fleet_agents.errors import ArgumentError, RecordError

__all__ = ["ReformBound", "reform_bound"]

_Pose = tuple[float, float, float]
_TOL = 1e-6  # m, and in the units of each bound: how exactly a plan must hold


@dataclass(frozen=True)
class ReformBound:
    """``recorded``: the first sample from ``start`` at which every mover is within
    ``error_m`` of its slot in the record (``None``: never); ``bound``: the first
    sample for which a joint plan was found (``None``: none up to ``recorded``, or up
    to the end of the record)."""

    start: int
    vehicles: tuple[int, ...]
    leaders: tuple[int, ...]
    recorded: int | None
    bound: int | None
    separation_m: float
    error_m: float
    plan: dict[int, FloatArray]
    """The inputs ``[v, s, w]`` (bound - start, 3) per mover of the plan found."""


class _Record:
    def __init__(self, folder: Path) -> None:
        path = folder / "telemetry.csv"
        if not path.is_file():
            raise RecordError(f"{path}: not found (is the run cut? fleet summarize it)")
        self.rows: dict[tuple[int, int], dict[str, str]] = {}
        self.in_plane: dict[int, list[int]] = {}  # sample -> vehicles holding a slot
        with path.open(newline="", encoding="utf-8") as f:
            for r in csv.DictReader(f):
                k, v = int(r["sample"]), int(r["vehicle"])
                self.rows[(k, v)] = r
                if int(r["slot"]) > 0:
                    self.in_plane.setdefault(k, []).append(v)
        self.v0: dict[int, _Pose] = {}
        v0 = folder / "telemetry_v0.csv"
        if v0.is_file():
            with v0.open(newline="", encoding="utf-8") as f:
                for r in csv.DictReader(f):
                    self.v0[int(r["sample"])] = (float(r["x"]), float(r["y"]), float(r["theta"]))
        self.last = max(k for k, _ in self.rows)
        self.coasted: dict[tuple[int, int], _Pose] = {}
        self._coast()

    def _coast(self) -> None:
        """Rebuild the path of every vehicle missing for a while and then back (a stopped
        one): its glider held its last input and its slot."""
        by_vehicle: dict[int, list[int]] = {}
        for k, v in self.rows:
            by_vehicle.setdefault(v, []).append(k)
        for v, samples in by_vehicle.items():
            samples.sort()
            for a, b in itertools.pairwise(samples):
                if b == a + 1 or int(self.rows[(a, v)]["slot"]) == 0:
                    continue
                r = self.rows[(a, v)]
                q = np.array([float(r["x"]), float(r["y"]), float(r["theta"])])
                u = np.array([float(r[c]) for c in ("v", "s", "w")])
                for k in range(a + 1, b):
                    q = vehicle_step(q, u)
                    self.coasted[(k, v)] = (float(q[0]), float(q[1]), float(q[2]))
                    self.in_plane.setdefault(k, []).append(v)

    def pose(self, k: int, v: int) -> _Pose | None:
        if v == 0:
            return self.v0.get(k)
        r = self.rows.get((k, v))
        if r is None:
            return self.coasted.get((k, v))
        return (float(r["x"]), float(r["y"]), float(r["theta"]))

    def obstacles(self, k: int, movers: Sequence[int]) -> list[_Pose]:
        """The poses at ``k`` of the vehicles in the plane other than ``movers``."""
        poses = (self.pose(k, o) for o in self.in_plane.get(k, []) if o not in movers)
        return [pose for pose in poses if pose is not None]

    def row(self, k: int, v: int) -> dict[str, str]:
        r = self.rows.get((k, v))
        if r is None:
            raise ArgumentError(f"vehicle {v}: expected a row at sample {k}, got none")
        return r

    def error(self, k: int, v: int) -> float:
        r = self.rows.get((k, v))
        return math.inf if r is None or r["err_xy"] == "" else float(r["err_xy"])


def reform_bound(
    folder: str | Path,
    start: int,
    vehicles: Sequence[int],
    *,
    separation_m: float | None = None,
    error_m: float | None = None,
    starts: int = 12,
    seed: int = 0,
    log: Callable[[str], None] | None = None,
) -> ReformBound:
    """The earliest sample a joint plan puts every one of ``vehicles`` back in its slot
    (the slots and leaders they hold at ``start``), against the run in ``folder``.

    ``separation_m`` defaults to the run's ``controller.min_separation_m`` and
    ``error_m`` to its ``run.reform_error_m``; ``starts`` initial guesses per ``K``
    (the recorded inputs, then uniform at random in the bounds, from ``seed``). The plan
    found (inputs per sample from ``start``, per mover) is in ``plan``."""
    import casadi as ca

    run_dir = Path(folder)
    cfg_path = run_dir / "config.yaml"
    if not cfg_path.is_file():
        raise RecordError(f"{cfg_path}: not found (expected a run folder)")
    cfg = load_config(cfg_path)
    limits = cfg.controller.settings().limits
    sep = cfg.controller.min_separation_m if separation_m is None else separation_m
    err = cfg.run.reform_error_m if error_m is None else error_m
    if not sep >= 0.0:
        raise ArgumentError(f"separation_m: expected a distance >= 0 m, got {sep}")
    if not err > 0.0:
        raise ArgumentError(f"error_m: expected a distance > 0 m, got {err}")
    if not vehicles:
        raise ArgumentError("vehicles: expected at least one vehicle, got none")
    if starts < 1:
        raise ArgumentError(f"starts: expected at least 1, got {starts}")
    rec = _Record(run_dir)
    if not 1 <= start < rec.last:
        raise ArgumentError(f"start: expected a sample in 1..{rec.last - 1}, got {start}")
    movers = tuple(dict.fromkeys(vehicles))
    leaders, targets = [], []
    for v in movers:
        r = rec.row(start, v)
        if int(r["slot"]) == 0:
            raise ArgumentError(f"vehicle {v}: expected a slot at sample {start}, got none")
        if int(r["fault"]) != 0:
            raise ArgumentError(
                f"vehicle {v}: expected a vehicle without a fault at sample {start}, got "
                f"fault code {r['fault']} (its inputs and kinematics are not the plan's)"
            )
        leaders.append(int(r["leader"]))
        targets.append((float(r["target_x"]), float(r["target_y"])))
    recorded = next(
        (k for k in range(start, rec.last + 1) if all(rec.error(k, v) < err for v in movers)),
        None,
    )
    held = ("slot", "leader", "target_x", "target_y")
    for v in movers:
        for k in range(start, (rec.last if recorded is None else recorded) + 1):
            now = rec.rows.get((k, v))
            if now is not None and any(now[c] != rec.rows[(start, v)][c] for c in held):
                raise ArgumentError(
                    f"vehicle {v}: expected the slot it holds at sample {start} until it is "
                    f"back in it, got a new slot or leader at sample {k} (start later)"
                )
    lo, hi, rate = limits.lower.tolist(), limits.upper.tolist(), limits.rate.tolist()
    rng = np.random.default_rng(seed)
    opts: dict[str, Any] = {
        "ipopt.print_level": 0,
        "print_time": 0,
        "ipopt.sb": "yes",
        "ipopt.max_iter": 3000,
    }

    def feasible(end: int) -> dict[int, FloatArray] | None:
        n = end - start
        vars_, cons, lbg, ubg = [], [], [], []
        paths: dict[int, list[Any]] = {}
        for v in movers:
            u = ca.SX.sym(f"u{v}", n, 3)
            vars_.append(ca.reshape(u, -1, 1))
            q = ca.SX(list(rec.pose(start, v) or ()))
            prev = ca.SX([float(rec.row(start - 1, v)[c]) for c in ("v", "s", "w")])
            path = []
            for i in range(n):
                step = u[i, :].T
                cons.append(step - prev)
                lbg += [-r for r in rate]
                ubg += rate
                c, s = ca.cos(q[2]), ca.sin(q[2])
                q = ca.vertcat(
                    q[0] + c * step[0] - s * step[1],
                    q[1] + s * step[0] + c * step[1],
                    q[2] + step[2],
                )
                path.append(q)
                prev = step
            paths[v] = path
        cost = 0
        for v, lead, target in zip(movers, leaders, targets, strict=True):
            q = paths[v][-1]
            if lead in paths:
                lx, ly = paths[lead][-1][0], paths[lead][-1][1]
            else:
                pose = rec.pose(end, lead)
                if pose is None:
                    raise ArgumentError(f"leader {lead} of vehicle {v}: not recorded at {end}")
                lx, ly = pose[0], pose[1]
            c, s = ca.cos(q[2]), ca.sin(q[2])
            dx, dy = lx - q[0], ly - q[1]
            off = ca.sumsqr(ca.vertcat(c * dx + s * dy, -s * dx + c * dy) - ca.DM(target))
            cost += off
            cons.append(off)
            lbg.append(0.0)
            ubg.append((err - _TOL) ** 2)
        for i in range(n):
            k = start + 1 + i
            others = rec.obstacles(k, movers)
            for a, va in enumerate(movers):
                pa = paths[va][i]
                for vb in movers[a + 1 :]:
                    pb = paths[vb][i]
                    cons.append((pa[0] - pb[0]) ** 2 + (pa[1] - pb[1]) ** 2)
                    lbg.append(sep**2)
                    ubg.append(math.inf)
                for ox, oy, _ in others:
                    cons.append((pa[0] - ox) ** 2 + (pa[1] - oy) ** 2)
                    lbg.append(sep**2)
                    ubg.append(math.inf)
        solver = ca.nlpsol(
            "plan", "ipopt", {"x": ca.vertcat(*vars_), "f": cost, "g": ca.vertcat(*cons)}, opts
        )
        lbx = [lo[j] for _ in movers for j in range(3) for _ in range(n)]
        ubx = [hi[j] for _ in movers for j in range(3) for _ in range(n)]
        for trial in range(starts):
            if trial == 0:  # the inputs the controller applied
                guess = [
                    float(rec.rows.get((min(start + i, rec.last), v), rec.row(start, v))[c])
                    for v in movers
                    for c in ("v", "s", "w")
                    for i in range(n)
                ]
            else:
                guess = list(rng.uniform(lbx, ubx))
            out = solver(x0=guess, lbx=lbx, ubx=ubx, lbg=lbg, ubg=ubg)
            if solver.stats()["return_status"] != "Solve_Succeeded":
                continue  # not "acceptable": its constraint tolerance is 1e-2
            x = np.array(out["x"]).reshape(len(movers), 3, n)
            plan = {v: x[i].T.copy() for i, v in enumerate(movers)}
            if _holds(plan, end):
                return plan
        return None

    def _holds(plan: dict[int, FloatArray], end: int) -> bool:
        """The plan flown again with the kinematics keeps everything, to ``_TOL``."""
        paths = {}
        for v, inputs in plan.items():
            u_prev = np.array([float(rec.row(start - 1, v)[c]) for c in ("v", "s", "w")])
            if limits.violation(inputs, u_prev) > _TOL:
                return False
            q = np.array(rec.pose(start, v))
            path = []
            for u in inputs:
                q = vehicle_step(q, u)
                path.append(q)
            paths[v] = path
        for v, lead, target in zip(movers, leaders, targets, strict=True):
            there = paths[lead][-1] if lead in paths else np.array(rec.pose(end, lead))
            d = relative_displacement(there, paths[v][-1])
            if math.hypot(d[0] - target[0], d[1] - target[1]) >= err:
                return False
        for i in range(end - start):
            k = start + 1 + i
            others = [np.array(pose) for pose in rec.obstacles(k, movers)]
            for a, va in enumerate(movers):
                pa = paths[va][i]
                near = [paths[vb][i] for vb in movers[a + 1 :]] + others
                if any(math.hypot(*(pa[:2] - pb[:2])) < sep - _TOL for pb in near):
                    return False
        return True

    if recorded == start:  # in their slots already
        return ReformBound(start, movers, tuple(leaders), start, start, sep, err, {})
    last = rec.last if recorded is None else recorded
    bound, plan = None, {}
    for end in range(start + 1, last + 1):
        found = feasible(end)
        if log is not None:
            log(f"K = {end} ({end - start} samples): {'a plan' if found else 'none found'}")
        if found is not None:
            bound, plan = end, found
            break
    return ReformBound(start, movers, tuple(leaders), recorded, bound, sep, err, plan)
