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

Then fixed density (``--density-config``, default ``configs/spread.yaml``: a wedge 50 m
apart, modems that reach 700 m): fleets of 50, 100 and 250 in real time with spatial
cells, the largest again with every packet to every modem, for reference, and the same
fleets in process: whether an agent's cost grows with its neighbours or with N.
"""

from __future__ import annotations

import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from fleet_agents.config import load_config
from orchestrator.inprocess import run_inprocess
from orchestrator.launch import run_fleet

__all__ = ["run_density_benchmark", "run_fleet_benchmark", "run_memory_benchmark"]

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


def _realtime_row(
    config_path: Path,
    n: int,
    samples: int,
    folder: Path,
    log: Callable[[str], None],
    overrides: tuple[str, ...] = (),
) -> dict[str, Any]:
    """One real-time run of ``n`` vehicles: its deadline, CPU and memory figures."""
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
            *overrides,
        ],
    )
    extra = "".join(f" {o}" for o in overrides)
    log(f"N = {n}{extra}: {samples} samples in real time ...")
    t0 = time.monotonic()
    out = run_fleet(config, folder, log=log)
    s = out.summary
    expected = n * samples  # a skipped sample has no telemetry row, but an ack
    return {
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
        # packets each modem decided per sample it ran: the neighbours it hears
        "decided_per_agent_sample": s["channel_decisions"] / max(1, s["telemetry_rows"]),
        "wall_s": time.monotonic() - t0,
    }


def _inprocess_row(
    config_path: Path, n: int, samples: int, folder: Path, cells: bool
) -> dict[str, Any]:
    """One in-process run of ``n`` vehicles: the CPU of an agent-sample without Zenoh
    or the operating system's scheduler (one process, virtual time)."""
    config = load_config(
        config_path,
        [
            f"fleet.vehicles={n}",
            f"run.samples={samples}",
            "run.engine=inprocess",
            f"channel.cells={'true' if cells else 'false'}",
            f"run.name=inproc{n}",
        ],
    )
    cpu0 = time.process_time()
    out = run_inprocess(config, folder, log=_quiet, figures=False)
    s = out.summary
    return {
        "vehicles": n,
        "cells": cells,
        "samples": samples,
        "ms_per_agent_sample": 1e3 * s["sim_s"] / (n * samples),
        "cpu_s": time.process_time() - cpu0,
        "decided_per_agent_sample": s["channel_decisions"] / max(1, s["telemetry_rows"]),
    }


def run_density_benchmark(
    config_path: Path,
    sizes: list[int],
    samples: int,
    log: Callable[[str], None] = _quiet,
) -> dict[str, Any]:
    """Fleets of growing size at fixed density (``config_path`` sets the spacing and the
    range): real time with spatial cells per size, then the largest size with every
    packet to every modem (``channel.cells=false``) for reference; and the same sizes in
    process, where an agent-sample's cost is free of Zenoh and of the scheduler."""
    rows, inprocess = [], []
    with tempfile.TemporaryDirectory(prefix="fleet-bench-density-") as tmp:
        runs = [(n, True) for n in sizes] + ([(max(sizes), False)] if sizes else [])
        for n, cells in runs:
            overrides = () if cells else ("channel.cells=false",)
            row = _realtime_row(
                config_path, n, samples, Path(tmp) / f"rt{n}{cells}", log, overrides
            )
            rows.append({**row, "cells": cells})
        for n, cells in runs:
            log(f"N = {n} in process, cells {'on' if cells else 'off'} ...")
            inprocess.append(
                _inprocess_row(config_path, n, samples, Path(tmp) / f"ip{n}{cells}", cells)
            )
    return {
        "config": str(config_path),
        "realtime": rows,
        "inprocess": inprocess,
        "targets": {"deadline_miss_pct_at_250": 0.1, "cpu_ratio_250_to_50": 1.5},
    }


def run_fleet_benchmark(
    config_path: Path,
    sizes: list[int],
    samples: int,
    log: Callable[[str], None] = _quiet,
    memory_sizes: list[int] | None = None,
    memory_samples: int = 20,
    density_config: Path | None = None,
    density_sizes: list[int] | None = None,
) -> dict[str, Any]:
    with tempfile.TemporaryDirectory(prefix="fleet-bench-") as tmp:
        rows = [_realtime_row(config_path, n, samples, Path(tmp) / f"n{n}", log) for n in sizes]
        paper = load_config(config_path)
        log("paper run in lockstep ...")
        t0 = time.monotonic()
        out = run_fleet(paper, Path(tmp) / "paper", log=log)
        paper_wall = time.monotonic() - t0
    memory = run_memory_benchmark(config_path, memory_sizes or [], memory_samples, log)
    density = None
    if density_config is not None and density_sizes:
        density = run_density_benchmark(density_config, density_sizes, samples, log)
    return {
        "sizes": rows,
        "memory": memory,
        "memory_samples": memory_samples,
        "density": density,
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
