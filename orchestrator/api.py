"""The Python API: run a fleet and read its record, from a script or a notebook.

::

    import orchestrator

    run = orchestrator.run("configs/paper.yaml", overrides=["run.seed=2"], engine="inprocess")
    run.summary["formation_rms_after_reform"]        # m
    run.telemetry.groupby("vehicle")["err_xy"].max()  # a pandas DataFrame per file
    again = orchestrator.load_run(run.folder)         # the same record, read back
    sweep = orchestrator.run_sweep("configs/sweeps/loss.yaml")
    sweep.results                                     # one row per run, its figures

:func:`run` blocks until the run is over and works where an event loop is already
running (Jupyter, or inside ``asyncio.run``): the fleet then runs on a worker thread.
The columns, units and dtypes of every table are in ``docs/RECORDS.md``.
"""

from __future__ import annotations

import asyncio
import concurrent.futures
import json
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

from fleet_agents.config import RunConfig, apply_overrides, load_config, parse_config
from fleet_agents.errors import ArgumentError, RecordError

if TYPE_CHECKING:
    import pandas as pd

__all__ = ["Run", "Sweep", "load_run", "run", "run_sweep"]


def _quiet(_text: str) -> None:
    pass


@dataclass
class Run:
    """A run folder and what it records. The tables are read on first use."""

    folder: Path
    summary: dict[str, Any]
    config: RunConfig
    _tables: dict[str, Any] = field(default_factory=dict, repr=False)

    def _csv(self, name: str) -> pd.DataFrame:
        import pandas as pd

        if name not in self._tables:
            path = self.folder / name
            if not path.is_file():
                raise RecordError(f"{path}: not found (is the run cut? fleet summarize it)")
            self._tables[name] = pd.read_csv(path)
        table: pd.DataFrame = self._tables[name]
        return table

    @property
    def telemetry(self) -> pd.DataFrame:
        """``telemetry.csv``: one row per vehicle and sample."""
        return self._csv("telemetry.csv")

    @property
    def v0(self) -> pd.DataFrame:
        """``telemetry_v0.csv``: the virtual leader's pose per sample."""
        return self._csv("telemetry_v0.csv")

    @property
    def channel(self) -> pd.DataFrame:
        """``channel.csv``: every channel decision at every receiver."""
        return self._csv("channel.csv")

    @property
    def timing(self) -> pd.DataFrame:
        """``timing.csv``: the wall-clock figures per vehicle and sample."""
        return self._csv("timing.csv")

    @property
    def events(self) -> pd.DataFrame:
        """``events.jsonl``: one row per event (columns: the union of the events' keys)."""
        import pandas as pd

        if "events" not in self._tables:
            path = self.folder / "events.jsonl"
            if not path.is_file():
                raise RecordError(f"{path}: not found (is the run cut? fleet summarize it)")
            rows = [json.loads(line) for line in path.read_text(encoding="utf-8").splitlines()]
            self._tables["events"] = pd.DataFrame(rows)
        table: pd.DataFrame = self._tables["events"]
        return table


def load_run(path: str | Path) -> Run:
    """The run in folder ``path`` (a :class:`RecordError` if it is not a finished run
    folder: a cut run is rebuilt first with ``fleet summarize``)."""
    folder = Path(path)
    summary_file = folder / "summary.json"
    config_file = folder / "config.json"
    if not config_file.is_file():
        raise RecordError(f"{folder}: not a run folder (expected config.json in it)")
    if not summary_file.is_file():
        raise RecordError(
            f"{folder}: no summary.json: the run is going on or was cut "
            f"(fleet summarize {folder} rebuilds a cut run)"
        )
    config = RunConfig.model_validate(json.loads(config_file.read_text(encoding="utf-8")))
    summary = json.loads(summary_file.read_text(encoding="utf-8"))
    return Run(folder, summary, config)


def _config(config: str | Path | RunConfig | dict[str, Any], overrides: list[str]) -> RunConfig:
    if isinstance(config, str | Path):
        return load_config(config, overrides)
    if isinstance(config, RunConfig):
        data = config.model_dump(mode="json")
    elif isinstance(config, dict):
        data = config
    else:
        raise ArgumentError(
            f"config: expected a path, a RunConfig or a dict, got {type(config).__name__}"
        )
    return parse_config(apply_overrides(data, overrides), "config")


def run(
    config: str | Path | RunConfig | dict[str, Any],
    *,
    overrides: Iterable[str] = (),
    out: str | Path | None = None,
    engine: Literal["process", "inprocess"] | None = None,
    log: Callable[[str], None] = _quiet,
) -> Run:
    """Run the fleet of ``config`` (a YAML path, a :class:`RunConfig` or a dict) and
    return its record. ``overrides``: ``"key.path=value"`` strings, as ``--set``;
    ``out``: the run folder (default ``runs/<name>-<time>-<id>``); ``engine``: the
    config's (``run.engine``) unless given; ``log``: where the run's messages go."""
    from orchestrator.launch import default_run_dir, run_fleet

    sets = list(overrides)
    if engine is not None:
        sets.append(f"run.engine={engine}")
    cfg = _config(config, sets)
    folder = Path(out) if out is not None else default_run_dir(cfg)
    try:
        asyncio.get_running_loop()
    except RuntimeError:
        outcome = run_fleet(cfg, folder, log=log)
    else:  # a loop runs in this thread (Jupyter): the fleet gets a thread of its own
        with concurrent.futures.ThreadPoolExecutor(1, thread_name_prefix="fleet-run") as pool:
            outcome = pool.submit(run_fleet, cfg, folder, None, log).result()
    return load_run(outcome.run_dir)


@dataclass
class Sweep:
    """A sweep folder: ``results`` (one row per run: the swept values, the seed and the
    run's figures; ``results.csv``), ``aggregate`` (per point and figure: n, mean, std,
    min, max; ``aggregate.csv``), the figures drawn, and how many runs were already
    done (a resumed sweep redoes none of them)."""

    folder: Path
    results: pd.DataFrame
    aggregate: pd.DataFrame
    figures: list[Path]
    skipped: int

    def run(self, name: str) -> Run:
        """One run of the sweep by its folder name (as in ``results["point"]`` plus the
        seed: ``<point>-s<seed>``)."""
        return load_run(self.folder / name)


def run_sweep(
    sweep: str | Path,
    *,
    out: str | Path | None = None,
    jobs: int | None = None,
    log: Callable[[str], None] = _quiet,
) -> Sweep:
    """Run (or resume) the sweep file ``sweep`` into ``out`` (default
    ``runs/sweep-<name>``), ``jobs`` runs at once (default: the sweep's)."""
    import pandas as pd

    from orchestrator.sweep import load_sweep
    from orchestrator.sweep import run_sweep as run_sweep_folder

    spec, base = load_sweep(sweep)
    folder = Path(out) if out is not None else Path("runs") / f"sweep-{spec.name}"
    result = run_sweep_folder(spec, base, folder, jobs=jobs, log=log)
    return Sweep(
        folder,
        pd.read_csv(folder / "results.csv"),
        pd.read_csv(folder / "aggregate.csv"),
        list(result["figures"]),
        int(result["skipped"]),
    )
