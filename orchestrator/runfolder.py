"""The run folder both engines write: the resolved config, the status, the record, the
figures (see the README's "A run folder")."""

from __future__ import annotations

import json
import os
import secrets
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from fleet_agents.comm.bus import FleetKeys
from fleet_agents.config import FaultSpec, RunConfig, config_hash, dump_config
from fleet_agents.errors import RecordError
from fleet_agents.mission.leader import VirtualLeader
from fleet_agents.wire.codec import Codec
from orchestrator.files import replace_small_file, write_json_atomic, write_text_atomic
from orchestrator.journal import JOURNAL_NAME
from orchestrator.plots import plot_run
from orchestrator.record import Recorder

__all__ = [
    "Progress",
    "RunOutcome",
    "base_meta",
    "draw_figures",
    "finish_record",
    "read_status",
    "start_folder",
    "summarize_folder",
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


def write_status(
    run_dir: Path,
    config: RunConfig,
    state: str,
    sample: int,
    complete: int | None = None,
    **extra: Any,
) -> None:
    """``status.json``: where the run is (written atomically, after every sample while
    the run goes on). ``sample``: where the fleet is (realtime: the leading vehicle);
    ``complete`` (default ``sample``): the samples every vehicle completed, so
    ``last_complete_sample`` is ``complete - 1``. A folder whose status says
    ``running`` while its ``orchestrator_pid`` is gone was cut (``fleet summarize``
    says so and rebuilds the record)."""
    done = sample if complete is None else complete
    status = {
        "state": state,
        "sample": sample,
        "last_complete_sample": done - 1 if done > 0 else None,
        "samples": config.run.samples,
        "engine": config.run.engine,
        "orchestrator_pid": os.getpid(),
        "updated_wall": round(time.time(), 3),
        **extra,
    }
    if state in ("starting", "running"):  # after every sample: cheap, no fsync
        replace_small_file(run_dir / "status.json", json.dumps(status, indent=2) + "\n")
    else:
        write_json_atomic(run_dir / "status.json", status)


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
    (``telemetry_v0.csv``) comes from the mission plan, as the vehicles compute it; the
    summary's ``environment`` is the one the ``run_started`` event recorded (null when
    the journal lost it)."""
    meta = {**meta, "environment": _run_started(recorder).get("environment")}
    settings = config.controller.settings()
    leader = VirtualLeader(
        config.reference_inputs(),
        settings.horizon,
        config.run.sample_period_s,
        np.asarray(config.fleet.v0_start),
    )
    recorded = max((k for k, _ in recorder.telemetry), default=-1) + 1
    for k in range(max(int(meta["samples_completed"]), recorded)):
        recorder.add(leader.state(k))
    return recorder.write(
        run_dir,
        meta,
        settings.limits,
        config.run.transient_samples,
        shapes=config.shape_set(),
        faults=[(f.vehicle, f.at_sample, _fault_kind(f)) for f in config.faults],
        reform_error_m=config.run.reform_error_m,
    )


def _run_started(recorder: Recorder) -> dict[str, Any]:
    """The record's ``run_started`` event ({} when the journal lost it)."""
    return next((e for e in recorder.events if e.get("event") == "run_started"), {})


def _fault_kind(fault: FaultSpec) -> str:
    """A fault in a few words: ``actuator w bias``, ``modem mute``, ``kill``."""
    if fault.kind == "actuator":
        return f"actuator {fault.channel} {fault.mode}"
    if fault.kind == "modem":
        return f"modem {fault.mode}"
    if fault.kind == "stop":
        return f"stop {fault.duration} samples"
    return fault.kind


def draw_figures(run_dir: Path, summary: dict[str, Any], log: Callable[[str], None]) -> None:
    """``trajectories.png`` and ``formation_error.png``, the faulty vehicles marked."""
    try:
        plot_run(run_dir, substitutions=summary["substitutions"])
    except Exception as exc:  # a figure must not lose a record
        log(f"plots failed: {exc}")


def read_status(run_dir: Path) -> dict[str, Any]:
    """``status.json`` of a run folder (``{}`` when the run was cut before writing one);
    a :class:`RecordError` when ``run_dir`` is not a run folder."""
    if not (run_dir / "config.json").is_file():
        raise RecordError(f"{run_dir}: not a run folder (expected config.json in it)")
    path = run_dir / "status.json"
    if not path.is_file():
        return {}
    try:
        status: dict[str, Any] = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return {}  # e.g. empty after a power cut: the journal says more
    return status if isinstance(status, dict) else {}


def _pid_alive(pid: Any) -> bool:
    if not isinstance(pid, int) or pid <= 0:
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True


def _acked_by_all(recorder: Recorder) -> int:
    """Samples 0..n-1 that every vehicle which acked sample 0 acked: ``n``."""
    first = {v for k, v in recorder.acks if k == 0}
    n = 0
    while first and all((n, v) in recorder.acks for v in first):
        n += 1
    return n


def summarize_folder(run_dir: Path, log: Callable[[str], None] = print) -> RunOutcome:
    """Rebuild the record of a run that was cut (its orchestrator killed, the machine
    stopped) from its journal: the record files, ``summary.json`` (``cut: true``) and
    the figures, and ``status.json`` says ``cut``. A complete run folder is left as it
    is (its figures are redrawn). A run still going on is a :class:`RecordError`."""
    status = read_status(run_dir)
    journal = run_dir / JOURNAL_NAME
    if status.get("state") in ("starting", "running") and _pid_alive(
        status.get("orchestrator_pid")
    ):
        raise RecordError(
            f"{run_dir}: the run is still going on (orchestrator pid "
            f"{status['orchestrator_pid']} is alive): expected a finished or cut run"
        )
    summary_file = run_dir / "summary.json"
    if status.get("state") in ("done", "interrupted") and summary_file.is_file():
        journal.unlink(missing_ok=True)  # killed after the record, before this cleanup
    if not journal.is_file() and summary_file.is_file():
        summary = json.loads(summary_file.read_text(encoding="utf-8"))
        draw_figures(run_dir, summary, log)
        return RunOutcome(run_dir, summary)
    config = RunConfig.model_validate(json.loads((run_dir / "config.json").read_text()))
    settings = config.controller.settings()
    run_id = str(status.get("run_id", run_dir.name))
    codec = Codec(secrets.token_bytes(32), settings.horizon, settings.limits)

    def bad(error: RecordError) -> None:
        log(f"warning: {error}; the record is rebuilt from the entries before it")

    recorder = (
        Recorder.from_journal(journal, FleetKeys(run_id), codec, bad)
        if journal.is_file()
        else Recorder(None, FleetKeys(run_id), codec)
    )
    last = status.get("last_complete_sample")
    # no status (or an unreadable one): the samples every vehicle acked
    completed = last + 1 if isinstance(last, int) else _acked_by_all(recorder)
    started = _run_started(recorder).get("t_wall")
    wall = 0.0 if started is None else max(0.0, status.get("updated_wall", started) - started)
    meta: dict[str, Any] = {
        **base_meta(config, run_id, completed, wall),
        "sim_s": None,
        "interrupted": True,
        "cut": True,
        "crashed": [],
    }
    summary = finish_record(recorder, run_dir, config, meta)
    write_status(run_dir, config, "cut", completed, run_id=run_id)
    journal.unlink(missing_ok=True)
    draw_figures(run_dir, summary, log)
    return RunOutcome(run_dir, summary)
