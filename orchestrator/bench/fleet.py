"""``fleet bench fleet``: how many gliders this machine runs in real time, and at what cost.

For each fleet size N: the paper's config scaled to N vehicles, realtime clock, sample
period 1 s, time scale 1 (wall-clock real time), for a fixed number of samples. Reported
per N: deadline misses (samples that ended after the next should have started), agent
memory (max RSS over the run), CPU time per agent-sample, the orchestrator's CPU (its
router and recorder, in % of one core), start-up and wall time. Then
the wall time of the paper run in lockstep, end to end (process start-up included).

Then memory and start-up by how local agents start (``run.agent_start``), side by side
in one run: ``exec`` (a new interpreter per agent, the baseline) and ``fork`` (forked
from the warm server). Per N and mode, a short lockstep run: RSS, PSS and USS per agent
(``/proc/PID/smaps_rollup``: PSS is the figure that adds up to what the fleet uses),
start-up wall time from launch to the last Hello, and the agents' CPU before it.
"""

from __future__ import annotations

import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from fleet_agents.config import load_config
from orchestrator.launch import run_fleet

__all__ = ["run_fleet_benchmark", "run_memory_benchmark"]

START_MODES = ("exec", "fork")
"""Baseline first: a new interpreter per agent, then forked from the warm server."""


def _quiet(_text: str) -> None:
    pass


def run_memory_benchmark(
    config_path: Path,
    sizes: list[int],
    samples: int = 20,
    log: Callable[[str], None] = _quiet,
) -> list[dict[str, Any]]:
    """Memory and start-up per fleet size and agent start mode (lockstep runs)."""
    rows = []
    with tempfile.TemporaryDirectory(prefix="fleet-bench-mem-") as tmp:
        for n in sizes:
            for mode in START_MODES:
                config = load_config(
                    config_path,
                    [
                        f"fleet.vehicles={n}",
                        "run.clock=lockstep",
                        f"run.agent_start={mode}",
                        f"run.samples={samples}",
                        "run.startup_timeout_s=600",
                        "faults=[]",
                        f"run.name=mem{n}{mode}",
                    ],
                )
                log(f"N = {n}, agents by {mode}: {samples} lockstep samples ...")
                out = run_fleet(config, Path(tmp) / f"n{n}{mode}", log=log)
                s = out.summary
                rows.append(
                    {
                        "vehicles": n,
                        "agent_start": mode,
                        "startup_s": s["startup_s"],
                        "agent_startup_cpu_s": s["agent_startup_cpu_s"],
                        **{
                            f"agent_{kind}_{stat}_mb": s[f"agent_{kind}_{stat}_mb"]
                            for kind in ("rss", "pss", "uss")
                            for stat in ("median", "max")
                        },
                        "crashed": len(s["crashed"]),
                    }
                )
    return rows


def run_fleet_benchmark(
    config_path: Path,
    sizes: list[int],
    samples: int,
    log: Callable[[str], None] = _quiet,
    memory_sizes: list[int] | None = None,
    memory_samples: int = 20,
) -> dict[str, Any]:
    rows = []
    with tempfile.TemporaryDirectory(prefix="fleet-bench-") as tmp:
        for n in sizes:
            config = load_config(
                config_path,
                [
                    f"fleet.vehicles={n}",
                    "run.clock=realtime",
                    "run.sample_period_s=1.0",
                    "run.time_scale=1.0",
                    f"run.samples={samples}",
                    "run.startup_timeout_s=600",
                    f"run.name=bench{n}",
                ],
            )
            log(f"N = {n}: {samples} samples in real time ...")
            t0 = time.monotonic()
            out = run_fleet(config, Path(tmp) / f"n{n}", log=log)
            s = out.summary
            expected = n * samples  # a skipped sample has no telemetry row, but an ack
            rows.append(
                {
                    "vehicles": n,
                    "samples": samples,
                    "agent_samples": s["telemetry_rows"],
                    "agent_samples_expected": expected,
                    "deadline_misses": s["deadline_misses"],
                    "deadline_miss_pct": 100.0 * s["deadline_misses"] / expected,
                    "agent_rss_max_mb": s["agent_rss_max_mb"],
                    "agent_rss_median_mb": s["agent_rss_median_mb"],
                    "cpu_ms_per_agent_sample": s["cpu_ms_per_agent_sample"],
                    "orchestrator_cpu_pct": s["orchestrator_cpu_pct"],
                    "solver_ms_median": s["solver_ms_median"],
                    "solver_ms_p99": s["solver_ms_p99"],
                    "barrier_missing": s["barrier_missing"],
                    "crashed": len(s["crashed"]),
                    "wall_s": time.monotonic() - t0,
                }
            )
        paper = load_config(config_path)
        log("paper run in lockstep ...")
        t0 = time.monotonic()
        out = run_fleet(paper, Path(tmp) / "paper", log=log)
        paper_wall = time.monotonic() - t0
    memory = run_memory_benchmark(config_path, memory_sizes or [], memory_samples, log)
    return {
        "sizes": rows,
        "memory": memory,
        "memory_samples": memory_samples,
        "paper_lockstep_wall_s": paper_wall,
        "paper_lockstep_run_wall_s": out.summary["wall_s"],
        "paper_samples": paper.run.samples,
        "paper_vehicles": paper.fleet.vehicles,
        "targets": {
            "deadline_miss_pct_at_100": 0.1,
            "agent_rss_max_mb": 80.0,
            "agent_pss_max_mb_at_100_fork": 30.0,
            "startup_s_at_100_fork": 10.0,
            "paper_lockstep_wall_s": 10.0,
        },
    }
