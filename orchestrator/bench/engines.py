"""``fleet bench engines``: the process engine and the in-process engine side by side.

In one run, so both are measured on the same machine at the same time:

- the paper run (``configs/paper.yaml``) on each engine, ``repeats`` times, alternating:
  ``sim_s`` (first sample to last, from ``summary.json``: no interpreter start, config
  loading or figures) and the end-to-end wall time of ``fleet run`` as a user runs it
  (a fresh interpreter: imports, router, processes, record and figures included);
- the loss sweep (``configs/sweeps/loss.yaml``, 18 runs) on each engine: wall time of
  :func:`run_sweep` (what ``fleet sweep`` runs) with the sweep's own ``jobs``.

Every record is checked byte for byte between the engines (paper run), so the table
compares two engines that did the same thing.
"""

from __future__ import annotations

import json
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

from orchestrator.sweep import load_sweep, run_sweep

__all__ = ["run_engines_benchmark"]

_ENGINES = ("process", "inprocess")
_FILES = ("telemetry.csv", "telemetry_v0.csv", "channel.csv")


def _quiet(_text: str) -> None:
    pass


def _fleet(*args: str) -> float:
    t0 = time.monotonic()
    proc = subprocess.run(
        [sys.executable, "-m", "orchestrator.cli", *args], capture_output=True, text=True
    )
    wall = time.monotonic() - t0
    if proc.returncode != 0:
        raise RuntimeError(f"fleet {' '.join(args)} failed:\n{proc.stdout}\n{proc.stderr}")
    return wall


def run_engines_benchmark(
    config: Path,
    sweep: Path | None,
    repeats: int = 3,
    log: Callable[[str], None] = _quiet,
) -> dict[str, Any]:
    runs: dict[str, list[dict[str, float]]] = {e: [] for e in _ENGINES}
    sweeps: dict[str, float] = {}
    identical = True
    with tempfile.TemporaryDirectory(prefix="fleet-bench-engines-") as tmp:
        for i in range(repeats):
            outs = {}
            for engine in _ENGINES:
                out = Path(tmp) / f"{engine}-{i}"
                wall = _fleet("run", str(config), "--engine", engine, "--out", str(out))
                summary = json.loads((out / "summary.json").read_text())
                runs[engine].append({"sim_s": summary["sim_s"], "wall_s": wall})
                outs[engine] = out
                log(
                    f"paper run {i + 1}/{repeats} {engine}: sim {summary['sim_s']:.3f} s, "
                    f"end to end {wall:.2f} s"
                )
            identical &= all(
                (outs["process"] / f).read_bytes() == (outs["inprocess"] / f).read_bytes()
                for f in _FILES
            )
        if sweep is not None:
            spec, base = load_sweep(sweep)
            for engine in _ENGINES:
                t0 = time.monotonic()
                run_sweep(
                    spec.model_copy(update={"engine": engine}),
                    base,
                    Path(tmp) / f"sweep-{engine}",
                    log=_quiet,
                )
                sweeps[engine] = time.monotonic() - t0
                log(f"loss sweep {engine}: {sweeps[engine]:.1f} s")

    def med(engine: str, key: str) -> float:
        return statistics.median(r[key] for r in runs[engine])

    return {
        "repeats": repeats,
        "records_identical": identical,
        "paper": {
            e: {"sim_s": med(e, "sim_s"), "wall_s": med(e, "wall_s"), "runs": runs[e]}
            for e in _ENGINES
        },
        "sim_speedup": med("process", "sim_s") / med("inprocess", "sim_s"),
        "wall_speedup": med("process", "wall_s") / med("inprocess", "wall_s"),
        "sweep_s": sweeps,
        "sweep_ratio": sweeps["inprocess"] / sweeps["process"] if sweeps else None,
    }
