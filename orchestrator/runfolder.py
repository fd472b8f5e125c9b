"""The run folder both engines write: the resolved config, the status, the record, the
figures (see the README's "A run folder")."""

from __future__ import annotations

import json
import os
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from fleet_agents.config import RunConfig, config_hash, dump_config
from fleet_agents.mission.leader import VirtualLeader
from orchestrator.files import write_json_atomic, write_text_atomic
from orchestrator.plots import plot_run
from orchestrator.record import Recorder

__all__ = [
    "Progress",
    "RunOutcome",
    "base_meta",
    "draw_figures",
    "finish_record",
    "start_folder",
    "write_status",
]

Progress = Callable[[int, int], None]
"""``progress(samples_done, samples)``, called after every sample."""


@dataclass
class RunOutcome:
    """Where the record is and what it says."""

    run_dir: Path
    summary: dict[str, Any]
    crashed: list[dict[str, Any]] = field(default_factory=list)


def start_folder(config: RunConfig, run_dir: Path) -> None:
    """Create ``run_dir`` with ``config.yaml`` (resolved) and ``config.json`` (the same,
    for the processes: they need no YAML library)."""
    run_dir.mkdir(parents=True, exist_ok=True)
    write_text_atomic(run_dir / "config.yaml", dump_config(config))
    write_text_atomic(run_dir / "config.json", json.dumps(config.model_dump(mode="json")))


def write_status(run_dir: Path, config: RunConfig, state: str, sample: int, **extra: Any) -> None:
    """``status.json``: where the run is (for people and tests; written atomically)."""
    write_json_atomic(
        run_dir / "status.json",
        {
            "state": state,
            "sample": sample,
            "samples": config.run.samples,
            "engine": config.run.engine,
            "orchestrator_pid": os.getpid(),
            **extra,
        },
    )


def base_meta(config: RunConfig, run_id: str, completed: int, wall_s: float) -> dict[str, Any]:
    """The summary fields every engine reports."""
    return {
        "run_id": run_id,
        "engine": config.run.engine,
        "n_vehicles": config.fleet.vehicles,
        "samples": config.run.samples,
        "samples_completed": completed,
        "clock": config.run.clock,
        "seed": config.run.seed,
        "config_hash": config_hash(config),
        "wall_s": wall_s,
    }


def finish_record(
    recorder: Recorder,
    run_dir: Path,
    config: RunConfig,
    meta: dict[str, Any],
) -> dict[str, Any]:
    """Write the record files and ``summary.json``; returns the summary. V0's record
    (``telemetry_v0.csv``) comes from the mission plan, as the vehicles compute it."""
    settings = config.controller.settings()
    leader = VirtualLeader(
        config.reference_inputs(),
        settings.horizon,
        config.run.sample_period_s,
        np.asarray(config.fleet.v0_start),
    )
    for k in range(int(meta["samples_completed"])):
        recorder.add(leader.state(k))
    return recorder.write(
        run_dir,
        meta,
        settings.limits,
        config.run.transient_samples,
        shapes=config.shape_set(),
        fault_samples={f.vehicle: f.at_sample for f in config.faults},
        reform_error_m=config.run.reform_error_m,
    )


def draw_figures(run_dir: Path, summary: dict[str, Any], log: Callable[[str], None]) -> None:
    """``trajectories.png`` and ``formation_error.png``, the faulty vehicles marked."""
    try:
        plot_run(
            run_dir,
            faulty={s["faulty"]: s["k_fault"] or s["k_detected"] for s in summary["substitutions"]},
        )
    except Exception as exc:  # a figure must not lose a record
        log(f"plots failed: {exc}")
