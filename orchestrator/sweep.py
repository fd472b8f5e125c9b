"""Sweeps: many runs of one base config over a grid (or list) of overrides and seeds.

A sweep file (YAML, validated like a config)::

    name: loss
    base: ../paper.yaml            # relative to the sweep file
    set: ["run.samples=100"]       # overrides for every run
    grid:                          # the cartesian product of these values ...
      channel.loss.loss_rate: [0.0, 0.1, 0.2]
    points: []                     # ... or an explicit list of override mappings
    seeds: 3                       # seeds 1..3 for every point
    jobs: 2                        # runs at once (default: the CPU count)
    engine: inprocess              # every run's engine (default: the base config's)

Every run is an ordinary run folder ``<out>/<point>-s<seed>/`` made by ``fleet run`` in
its own process group. A run counts as finished when its ``summary.json`` says so;
re-running a sweep skips finished runs and redoes broken or interrupted ones. A run that
fails is recorded as failed with its reason and does not stop the others; Ctrl-C stops
every run (each writes its partial record) and the sweep can be resumed.

Results: ``results.csv`` (one row per run: point, swept values, seed, status, every
numeric summary figure), ``aggregate.csv`` (per point and figure: mean, std, min, max
over the finished seeds), ``sweep.json`` (the resolved sweep) and one figure per
headline metric against the first swept parameter, with the spread over seeds.
"""

from __future__ import annotations

import csv
import io
import itertools
import json
import math
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, model_validator

from fleet_agents.config import RunConfig, _describe_errors, load_config
from fleet_agents.errors import ConfigError, RunError
from orchestrator.files import write_json_atomic, write_text_atomic
from orchestrator.warm import WarmChild, stop_server, warm_context

__all__ = [
    "HEADLINE_METRICS",
    "SweepSpec",
    "aggregate",
    "derived_figures",
    "finished_summaries",
    "is_sweep_file",
    "load_aggregate",
    "load_sweep",
    "run_sweep",
    "sweep_warnings",
]

HEADLINE_METRICS = (
    "formation_rms_error",
    "formation_max_error_after_transient",
    "msgs_delivered",
    "solver_ms_median",
    "solver_ms_p99",
    "n_substitutions",
    "loss_rate_measured",
    "wall_s",
)


class SweepSpec(BaseModel):
    model_config = ConfigDict(extra="forbid", strict=True, frozen=True)

    name: Annotated[str, Field(pattern=r"^[A-Za-z0-9_-]{1,64}$")]
    base: str
    set: list[str] = Field(default_factory=list)
    grid: dict[str, Annotated[list[Any], Field(min_length=1)]] = Field(default_factory=dict)
    points: list[dict[str, Any]] = Field(default_factory=list)
    seeds: Annotated[int, Field(ge=1, le=1000)] = 1
    jobs: Annotated[int, Field(ge=1, le=64)] | None = None
    engine: Literal["process", "inprocess"] | None = None
    """The engine of every run (default: the base config's ``run.engine``)."""

    @model_validator(mode="after")
    def _one_of(self) -> SweepSpec:
        if bool(self.grid) == bool(self.points):
            raise ValueError("give either grid (a product of values) or points (a list)")
        return self

    def overrides(self, point: dict[str, Any]) -> list[str]:
        """The ``--set`` overrides of one point's runs (without the seed)."""
        engine = [f"run.engine={self.engine}"] if self.engine else []
        return [*self.set, *engine, *(f"{k}={json.dumps(v)}" for k, v in point.items())]

    def point_overrides(self) -> list[dict[str, Any]]:
        """Every point as {key.path: value}, in a stable order."""
        if self.points:
            return [dict(p) for p in self.points]
        keys = list(self.grid)
        return [
            dict(zip(keys, values, strict=True))
            for values in itertools.product(*(self.grid[k] for k in keys))
        ]


def _point_id(index: int, overrides: dict[str, Any]) -> str:
    parts = []
    for key, value in overrides.items():
        short = key.split(".")[-1]
        if isinstance(value, str | int | float):
            text = str(value)
        else:
            text = json.dumps(value, separators=(",", ":"))
        parts.append(f"{short}={text}"[:24])
    label = "_".join(parts)
    safe = "".join(c if c.isalnum() or c in "=._-" else "-" for c in label)
    return f"p{index:03d}-{safe}"[:80]


_SWEEP_ONLY_KEYS = frozenset(SweepSpec.model_fields) - frozenset(RunConfig.model_fields)
"""Top-level keys a sweep file has and a run config never has (base, grid, seeds, ...)."""


def _sweep_mapping(data: Any) -> bool:
    """A sweep's top level: some sweep-only key and no run config section."""
    return (
        isinstance(data, dict)
        and bool(data.keys() & _SWEEP_ONLY_KEYS)
        and not data.keys() & RunConfig.model_fields.keys()
    )


def is_sweep_file(path: str | Path) -> bool:
    """Whether ``path`` reads as a sweep file (for a clearer error when it is given as a
    run config); False for anything unreadable."""
    try:
        return _sweep_mapping(yaml.safe_load(Path(path).read_text(encoding="utf-8")))
    except (OSError, UnicodeDecodeError, yaml.YAMLError):
        return False


def load_sweep(path: str | Path) -> tuple[SweepSpec, Path]:
    """Read and validate a sweep file; every point's config is validated too.

    Returns the spec and the base config's path.
    """
    file = Path(path)
    if not file.is_file():
        raise ConfigError(f"{file}: sweep file not found")
    try:
        data = yaml.safe_load(file.read_text(encoding="utf-8"))
    except yaml.YAMLError as exc:
        raise ConfigError(f"{file}: not valid YAML: {exc}") from None
    if not isinstance(data, dict):
        raise ConfigError(f"{file}: expected a mapping at the top level, got {type(data).__name__}")
    if data.keys() & RunConfig.model_fields.keys() and not data.keys() & _SWEEP_ONLY_KEYS:
        raise ConfigError(f"{file}: this is a run config, not a sweep file: use fleet run {file}")
    try:
        spec = SweepSpec.model_validate(data)
    except ValidationError as exc:
        raise ConfigError(_describe_errors(exc, str(file), SweepSpec)) from None
    base = (file.parent / spec.base).resolve()
    for i, point in enumerate(spec.point_overrides()):
        overrides = spec.overrides(point)
        try:
            load_config(base, overrides)
        except ConfigError as exc:
            raise ConfigError(f"{file}: point {i} {point} is not a valid config:\n{exc}") from None
    return spec, base


def derived_figures(summary: dict[str, Any]) -> dict[str, float]:
    """The figures a sweep adds to a run's summary: ``n_substitutions`` and, when the
    channel decided anything, ``loss_rate_measured`` (1 - delivered / decisions)."""
    out = {"n_substitutions": float(len(summary.get("substitutions", [])))}
    decisions = summary.get("channel_decisions") or 0
    if decisions:
        out["loss_rate_measured"] = 1.0 - summary.get("msgs_delivered", 0) / decisions
    return out


def sweep_warnings(spec: SweepSpec, base: Path) -> list[str]:
    """The warnings of the points' configs (:meth:`RunConfig.warnings`), each once with
    the points it concerns."""
    points: dict[str, list[int]] = {}
    overrides = spec.point_overrides()
    for i, point in enumerate(overrides):
        for text in load_config(base, spec.overrides(point)).warnings():
            points.setdefault(text, []).append(i)
    out = []
    for text, ids in points.items():
        which = f"point{'s' if len(ids) > 1 else ''} {', '.join(map(str, ids))}"
        if len(ids) == len(overrides) > 1:
            which = "every point"
        out.append(f"{text} ({which})")
    return out


def _numeric(summary: dict[str, Any]) -> dict[str, float]:
    out: dict[str, float] = {}
    for key, value in summary.items():
        if isinstance(value, bool):
            continue
        if isinstance(value, int | float) and math.isfinite(value):
            out[key] = float(value)
    out.update(derived_figures(summary))
    return out


def _finished(run_dir: Path) -> dict[str, Any] | None:
    try:
        summary: dict[str, Any] = json.loads((run_dir / "summary.json").read_text())
    except (OSError, ValueError):
        return None
    if summary.get("interrupted") or summary.get("samples_completed") != summary.get("samples"):
        return None
    return summary


def finished_summaries(folder: Path) -> dict[str, dict[str, Any]]:
    """The summaries of a sweep folder's finished runs (what its aggregate is made of),
    by run folder name."""
    found = {}
    for run_dir in sorted(p for p in folder.iterdir() if p.is_dir()):
        summary = _finished(run_dir)
        if summary is not None:
            found[run_dir.name] = summary
    return found


def aggregate(rows: list[dict[str, Any]], keys: list[str]) -> list[dict[str, Any]]:
    """Per point and numeric figure: mean, std (population), min, max over finished runs."""
    out = []
    points: dict[str, list[dict[str, Any]]] = {}
    for row in rows:
        if row["status"] == "finished":
            points.setdefault(row["point"], []).append(row)
    skip = {"point", "seed", "status", "reason", *keys}
    for point, runs in sorted(points.items()):
        figures = sorted(
            {k for r in runs for k, v in r.items() if k not in skip and isinstance(v, float)}
        )
        for fig in figures:
            values = np.array([r[fig] for r in runs if isinstance(r.get(fig), float)])
            out.append(
                {
                    "point": point,
                    **{k: runs[0][k] for k in keys},
                    "metric": fig,
                    "n": len(values),
                    "mean": float(values.mean()),
                    "std": float(values.std()),
                    "min": float(values.min()),
                    "max": float(values.max()),
                }
            )
    return out


def _csv(rows: list[dict[str, Any]], columns: list[str]) -> str:
    buf = io.StringIO()
    writer = csv.DictWriter(buf, fieldnames=columns, extrasaction="ignore", lineterminator="\n")
    writer.writeheader()
    for row in rows:
        writer.writerow({c: ("" if row.get(c) is None else row.get(c)) for c in columns})
    return buf.getvalue()


def _figures(out: Path, agg: list[dict[str, Any]], keys: list[str]) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if not keys:
        return []
    key = keys[0]
    paths = []
    for metric in HEADLINE_METRICS:
        pts = [a for a in agg if a["metric"] == metric]
        xs = [a[key] for a in pts]
        if not pts or not all(isinstance(x, int | float) for x in xs):
            continue
        order = np.argsort(xs)
        x = np.array(xs, dtype=float)[order]
        mean = np.array([pts[i]["mean"] for i in order])
        std = np.array([pts[i]["std"] for i in order])
        lo = np.array([pts[i]["min"] for i in order])
        hi = np.array([pts[i]["max"] for i in order])
        fig, ax = plt.subplots(figsize=(6, 4), dpi=110)
        ax.fill_between(x, lo, hi, alpha=0.15, label="min-max over seeds")
        ax.fill_between(x, mean - std, mean + std, alpha=0.3, label="mean ± std")
        ax.plot(x, mean, "o-", label="mean")
        ax.set_xlabel(key)
        ax.set_ylabel(metric)
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8)
        fig.tight_layout()
        path = out / f"{metric}.png"
        fig.savefig(path)
        plt.close(fig)
        paths.append(path)
    return paths


SWEEP_PRELOAD = ("orchestrator.cli", "orchestrator.inprocess", "orchestrator.plots")
"""What the warm server of in-process runs imports before it forks them."""


def _sweep_run(argv: list[str]) -> int:
    """A sweep run forked from the warm server (its own session and log, the sweep as
    the parent it watches: :func:`orchestrator.warm.enter_child`)."""
    from orchestrator.cli import main

    return main(argv)


def _warm_run(argv: list[str], log_file: Path) -> WarmChild:
    """An in-process run forked from a server that has imported the engine, the record
    and the figures once, instead of a new interpreter per run."""
    env = {"FLEET_PARENT_PID": str(os.getpid())}
    title = " ".join(["fleet-sweep-run", *argv])  # ps shows what runs, not the server's
    ctx = warm_context(SWEEP_PRELOAD)
    return WarmChild(ctx, _sweep_run, (argv,), str(log_file), env, name="sweep run", title=title)


def run_sweep(
    spec: SweepSpec,
    base: Path,
    out: Path,
    *,
    jobs: int | None = None,
    progress: Callable[[int, int], None] | None = None,
    log: Callable[[str], None] = print,
) -> dict[str, Any]:
    """Run (or resume) the sweep into ``out``; returns {"rows", "aggregate", "figures",
    "keys", "skipped"} (``skipped``: the runs already finished in ``out``, not redone)."""
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise RunError(f"{out}: cannot create the sweep folder: {exc.strerror or exc}") from None
    write_json_atomic(out / "sweep.json", spec.model_dump(mode="json"))
    points = spec.point_overrides()
    keys = sorted({k for p in points for k in p})
    runs = []
    inprocess: set[str] = set()  # points whose runs fork from the warm server
    for i, point in enumerate(points):
        pid = _point_id(i, point)
        if load_config(base, spec.overrides(point)).run.engine == "inprocess":
            inprocess.add(pid)
        for seed in range(1, spec.seeds + 1):
            runs.append((pid, point, seed, out / f"{pid}-s{seed}"))
    width = jobs or spec.jobs or os.cpu_count() or 1
    todo = [r for r in runs if _finished(r[3]) is None]
    done = skipped = len(runs) - len(todo)
    if done:
        log(f"resuming: {done} of {len(runs)} runs already finished, skipped")
    failures: dict[Path, str] = {}
    active: list[tuple[subprocess.Popen[bytes] | WarmChild, Path]] = []
    if progress:
        progress(done, len(runs))
    try:
        while todo or active:
            while todo and len(active) < width:
                pid, point, seed, run_dir = todo.pop(0)
                if run_dir.exists():  # broken or interrupted: redo from scratch
                    _remove_tree(run_dir)
                args = [
                    sys.executable,
                    "-m",
                    "orchestrator.cli",
                    "run",
                    str(base),
                    "--out",
                    str(run_dir),
                    "--set",
                    f"run.seed={seed}",
                ]
                for item in spec.overrides(point):
                    args += ["--set", item]
                log_file = out / f"{run_dir.name}.log"
                proc: subprocess.Popen[bytes] | WarmChild
                if pid in inprocess:
                    proc = _warm_run(args[3:], log_file)  # no interpreter start per run
                else:
                    with log_file.open("wb") as fh:
                        proc = subprocess.Popen(
                            args,
                            stdout=fh,
                            stderr=subprocess.STDOUT,
                            stdin=subprocess.DEVNULL,
                            start_new_session=True,
                            env=dict(os.environ, FLEET_PARENT_PID=str(os.getpid())),
                        )
                active.append((proc, run_dir))
            time.sleep(0.1)  # poll the running sweeps
            for proc, run_dir in list(active):
                if proc.poll() is None:
                    continue
                active.remove((proc, run_dir))
                if proc.returncode != 0 or _finished(run_dir) is None:
                    tail = (out / f"{run_dir.name}.log").read_text(errors="replace")[-400:]
                    failures[run_dir] = f"exit code {proc.returncode}: {tail.strip()[-300:]}"
                    log(f"{run_dir.name} failed: exit code {proc.returncode}")
                done += 1
                if progress:
                    progress(done, len(runs))
    except KeyboardInterrupt:
        log("interrupted: stopping every run")
        for proc, _ in active:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGINT)
        for proc, _ in active:
            try:
                proc.wait(timeout=60)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
        raise
    finally:
        for proc, _ in active:  # nothing outlives the sweep
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait(timeout=10)
        if inprocess:
            stop_server()  # the warm server of the in-process runs
    rows = []
    for pid, point, seed, run_dir in runs:
        summary = _finished(run_dir)
        row: dict[str, Any] = {"point": pid, **point, "seed": seed}
        if summary is None:
            row["status"] = "failed"
            row["reason"] = failures.get(run_dir, "no complete record")
        else:
            row["status"] = "finished"
            row.update(_numeric(summary))
            row["seed"] = seed  # an id: 1, not the float 1.0 of the summary's figures
        rows.append(row)
    metric_cols = sorted(
        {k for r in rows for k in r} - {"point", "seed", "status", "reason", *keys}
    )
    columns = ["point", *keys, "seed", "status", "reason", *metric_cols]
    write_text_atomic(out / "results.csv", _csv(rows, columns))
    agg = aggregate(rows, keys)
    write_text_atomic(
        out / "aggregate.csv",
        _csv(agg, ["point", *keys, "metric", "n", "mean", "std", "min", "max"]),
    )
    figures = _figures(out, agg, keys)
    return {"rows": rows, "aggregate": agg, "figures": figures, "keys": keys, "skipped": skipped}


def _remove_tree(path: Path) -> None:
    import shutil

    shutil.rmtree(path, ignore_errors=True)


def load_aggregate(folder: Path) -> tuple[list[dict[str, Any]], list[str]]:
    """A finished sweep folder's ``aggregate.csv`` (numbers as floats) and its swept keys."""
    with (folder / "aggregate.csv").open(encoding="utf-8") as fh:
        agg: list[dict[str, Any]] = list(csv.DictReader(fh))
    for a in agg:
        for k in ("mean", "std", "min", "max"):
            a[k] = float(a[k])
        a["n"] = int(a["n"])
    spec_file = folder / "sweep.json"
    spec = json.loads(spec_file.read_text()) if spec_file.is_file() else {}
    keys = sorted(spec.get("grid", {})) or sorted({k for pt in spec.get("points", []) for k in pt})
    return agg, keys
