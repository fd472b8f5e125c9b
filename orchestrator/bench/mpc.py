"""``fleet bench mpc``: the controller against the reference solver on the same instances.

Two instance sets, both seeded:

- ``closed_loop``: every control step of the paper scenario (wedge of 5, 150 samples by default,
  randomly moving V0, measurement noise), i.e. what an agent actually solves each
  sample, warm started from its own previous solution. The controller is timed inside
  the loop, as it runs.
- ``random``: the stress instances of the tests (random displacements, 25% large
  enough to saturate the inputs; random previous and leader profiles; leader ages
  1..p-1), each solved cold by one controller in sequence, ``repeats`` times.

A third set, ``separation``, times the random instances again with 1-3 neighbours'
paths crossing each follower's planned path (:func:`neighbour_paths`), with and
without the separation constraints, same controller settings, same instances: the
step-time cost of collision avoidance, how often the returned profile keeps the
separation over the whole horizon, and (1a)-(1b).

The reference (SciPy SLSQP with finite-difference gradients, the analogue of the
paper's fmincon) solves every instance once, from the same initial guess as the
controller; so does IPOPT with exact derivatives (casadi, the optional ``bench`` extra;
left out when it is not installed), the baseline a serious NLP solver sets.
Top-level figures pool both sets; each set is also reported on its own.
Wall-clock times on a shared 2-core VM vary by tens of percent between runs, so the
controller's figures pool all repeats.
"""

from __future__ import annotations

import platform
import time
from collections.abc import Callable
from dataclasses import asdict, replace
from typing import Any

import numpy as np

from fleet_agents.control.mpc import DmpcController, StepResult
from fleet_agents.control.params import MpcSettings
from fleet_agents.control.prediction import own_positions
from fleet_agents.formation.shapes import wedge
from fleet_agents.mission.paths import random_path
from fleet_agents.simulation import simulate_formation
from orchestrator.bench.instances import MpcInstance, neighbour_paths, random_instances
from orchestrator.bench.ipopt_solver import IpoptReference, ipopt_available
from orchestrator.bench.reference_solver import reference_cost, solve_reference

__all__ = ["PAPER_MS_PER_STEP", "run_mpc_benchmark"]

PAPER_MS_PER_STEP = 2000.0
"""The paper's figure: 2 s per sample per agent (Matlab fmincon, Core 2 Duo 2 GHz)."""

Progress = Callable[[str, int, int], None]


def _stats_ms(times_s: list[float]) -> dict[str, float]:
    arr = np.asarray(times_s) * 1e3
    return {
        "median_ms": float(np.median(arr)),
        "p99_ms": float(np.percentile(arr, 99)),
        "mean_ms": float(arr.mean()),
        "max_ms": float(arr.max()),
    }


def _collect_closed_loop(
    settings: MpcSettings, seed: int, samples: int
) -> list[tuple[MpcInstance, StepResult]]:
    steps: list[tuple[MpcInstance, StepResult]] = []

    def observe(_k: int, _slot: int, inst: MpcInstance, res: StepResult) -> None:
        steps.append((inst, res))

    ref = random_path(samples, np.random.default_rng(seed))
    simulate_formation(wedge(5), ref, settings=settings, seed=seed, observer=observe)
    return steps


def _time_random(
    settings: MpcSettings,
    instances: list[MpcInstance],
    repeats: int,
    progress: Progress | None,
) -> tuple[list[StepResult], list[float]]:
    ctrl = DmpcController(settings)
    times: list[float] = []
    results: list[StepResult] = []
    for rep in range(repeats):
        for i, inst in enumerate(instances):
            res = ctrl.step(*inst.args())
            times.append(res.solve_time_s)
            if rep == 0:
                results.append(res)
            if progress:
                progress(
                    "controller (random)", rep * len(instances) + i + 1, repeats * len(instances)
                )
    return results, times


def _time_separation(
    settings: MpcSettings,
    instances: list[MpcInstance],
    seed: int,
    repeats: int,
    progress: Progress | None,
) -> dict[str, Any]:
    """The random instances with crossing neighbours: without constraints, with them,
    and with them but without the consistency rule (each instance's previous profile,
    random, stands for the path the vehicle broadcast)."""
    rng = np.random.default_rng(seed + 7)
    paths = [
        neighbour_paths(rng, inst, int(rng.integers(1, 4)), settings.limits) for inst in instances
    ]
    out: dict[str, Any] = {"instances": len(instances), "repeats": repeats}
    loose = replace(settings, consistency_m=None)
    for label, use, chosen in (
        ("without", False, settings),
        ("with", True, settings),
        ("with, no consistency rule", True, loose),
    ):
        ctrl = DmpcController(chosen)
        times: list[float] = []
        kept = short = 0
        worst = 0.0
        violation = 0.0
        constrained = 0
        for rep in range(repeats):
            for i, (inst, near) in enumerate(zip(instances, paths, strict=True)):
                res = ctrl.step(*inst.args(), near if use else ())
                times.append(res.solve_time_s)
                if rep == 0:
                    gap = min(
                        float(np.sqrt(((own_positions(res.profile)[0] - q) ** 2).sum(axis=1)).min())
                        for q in near
                    )
                    kept += gap >= settings.min_separation_m - 1e-6
                    short += gap < settings.min_separation_m - 1e-6
                    worst = max(worst, settings.min_separation_m - gap)
                    violation = max(violation, settings.limits.violation(res.profile, inst.u_prev))
                    constrained += res.neighbours > 0
                if progress:
                    progress(
                        f"separation ({label})",
                        rep * len(instances) + i + 1,
                        repeats * len(instances),
                    )
        out[label] = {
            **_stats_ms(times),
            "separation_kept": kept,
            "separation_short": short,
            "worst_shortfall_m": max(0.0, worst),
            "constraint_violation_max": violation,
            "constrained_steps": constrained,
        }
    out["median_ratio"] = out["with"]["median_ms"] / out["without"]["median_ms"]
    return out


def _evaluate(
    name: str,
    settings: MpcSettings,
    instances: list[MpcInstance],
    results: list[StepResult],
    controller_times: list[float],
    progress: Progress | None,
    dump: list[dict[str, Any]] | None,
    ipopt: IpoptReference | None = None,
) -> dict[str, Any]:
    ref_times, gaps, violations, iters = [], [], [], []
    ipopt_times: list[float] = []
    ipopt_gaps: list[float] = []
    ipopt_failed = 0
    lim = settings.limits
    for i, (inst, res) in enumerate(zip(instances, results, strict=True)):
        ref = solve_reference(*inst.args(), settings)
        ours = reference_cost(res.profile, *inst.args(), settings)
        ref_times.append(ref.solve_time_s)
        gaps.append((ours - ref.cost) / max(abs(ref.cost), 1e-12))
        if ipopt is not None:
            nlp = ipopt.solve(*inst.args())
            ipopt_times.append(nlp.solve_time_s)
            ipopt_gaps.append((ours - nlp.cost) / max(abs(nlp.cost), 1e-12))
            ipopt_failed += not nlp.success
        violations.append(lim.violation(res.profile, inst.u_prev))
        iters.append(res.iterations)
        if dump is not None:
            dump.append(
                {
                    "set": name,
                    **inst.as_dict(),
                    "controller_U": res.profile.tolist(),
                    "controller_cost": ours,
                    "controller_status": res.status.value,
                    "controller_iterations": res.iterations,
                    "reference_U": ref.profile.tolist(),
                    "reference_cost": ref.cost,
                    "reference_success": ref.success,
                }
            )
        if progress:
            progress(f"reference ({name})", i + 1, len(instances))
    return {
        "instances": len(instances),
        "controller": {**_stats_ms(controller_times), "mean_iterations": float(np.mean(iters))},
        "reference": _stats_ms(ref_times),
        "cost_gaps": gaps,
        "violations": violations,
        "controller_times": controller_times,
        "reference_times": ref_times,
        "iterations": iters,
        "ipopt_times": ipopt_times,
        "ipopt_gaps": ipopt_gaps,
        "ipopt_failed": ipopt_failed,
    }


def _summarize(parts: list[dict[str, Any]]) -> dict[str, Any]:
    ctrl_t = [t for p in parts for t in p["controller_times"]]
    ref_t = [t for p in parts for t in p["reference_times"]]
    gaps = [g for p in parts for g in p["cost_gaps"]]
    viol = [v for p in parts for v in p["violations"]]
    iters = [i for p in parts for i in p["iterations"]]
    ctrl = {**_stats_ms(ctrl_t), "mean_iterations": float(np.mean(iters))}
    ref = _stats_ms(ref_t)
    out: dict[str, Any] = {
        "instances": sum(p["instances"] for p in parts),
        "controller": ctrl,
        "reference": ref,
        "speedup_median": ref["median_ms"] / ctrl["median_ms"],
        "cost_gap_max_rel": float(max(gaps)),
        "cost_gap_median_rel": float(np.median(gaps)),
        "constraint_violation_max": float(max(viol)),
        "ipopt": None,
    }
    ip_t = [t for p in parts for t in p["ipopt_times"]]
    if ip_t:
        ip_gaps = [g for p in parts for g in p["ipopt_gaps"]]
        ip = _stats_ms(ip_t)
        out["ipopt"] = {
            **ip,
            "speedup_median": ip["median_ms"] / ctrl["median_ms"],
            "cost_gap_max_rel": float(max(ip_gaps)),
            "cost_gap_median_rel": float(np.median(ip_gaps)),
            "failed": sum(p["ipopt_failed"] for p in parts),
        }
    return out


def run_mpc_benchmark(
    *,
    instances: int = 300,
    seed: int = 0,
    repeats: int = 3,
    samples: int = 150,
    settings: MpcSettings | None = None,
    progress: Progress | None = None,
    dump: list[dict[str, Any]] | None = None,
    use_ipopt: bool = True,
) -> dict[str, Any]:
    """Run both instance sets; return the report (see the module docstring). IPOPT
    takes part when ``use_ipopt`` and casadi is installed (``report["ipopt"]``: None
    otherwise)."""
    cfg = settings or MpcSettings()
    t0 = time.perf_counter()
    ipopt = IpoptReference(cfg) if use_ipopt and ipopt_available() else None
    steps = _collect_closed_loop(cfg, seed + 1, samples)
    cl_inst = [s[0] for s in steps]
    cl_res = [s[1] for s in steps]
    closed = _evaluate(
        "closed_loop", cfg, cl_inst, cl_res, [r.solve_time_s for r in cl_res], progress, dump, ipopt
    )
    rnd_inst = random_instances(seed, instances, cfg.horizon, cfg.limits)
    rnd_res, rnd_times = _time_random(cfg, rnd_inst, repeats, progress)
    rnd = _evaluate("random", cfg, rnd_inst, rnd_res, rnd_times, progress, dump, ipopt)
    report = _summarize([closed, rnd])
    report["sets"] = {"closed_loop": _summarize([closed]), "random": _summarize([rnd])}
    report["separation"] = _time_separation(cfg, rnd_inst, seed, repeats, progress)
    report["repeats_random"] = repeats
    report["closed_loop_samples"] = samples
    report["seed"] = seed
    report["paper_ms_per_step"] = PAPER_MS_PER_STEP
    report["settings"] = {
        "horizon": cfg.horizon,
        "max_iterations": cfg.max_iterations,
        "cost_rtol": cfg.cost_rtol,
        "step_tol": cfg.step_tol,
        "osqp_eps": cfg.osqp_eps,
        "terminal_constraint": cfg.terminal_constraint,
        "min_separation_m": cfg.min_separation_m,
        "safety_radius_m": cfg.safety_radius_m,
        "limits": asdict(cfg.limits),
        "weights": asdict(cfg.weights),
    }
    report["machine"] = {
        "python": platform.python_version(),
        "processor": platform.machine(),
        "cpus": _cpu_count(),
    }
    report["wall_s"] = time.perf_counter() - t0
    return report


def _cpu_count() -> int:
    import os

    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1
