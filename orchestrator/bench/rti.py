"""``fleet bench rti``: one real-time iteration (RTI) against the converged controller,
closed loop.

The design asks for a QP linearized around the previous profile; one such QP per
sample (``controller.max_iterations: 1``, the anchor of acados' RTI scheme) costs less
per step than iterating Gauss-Newton to convergence (the default, up to 10). What it
costs the formation is measured here, not assumed: each config runs on the in-process
engine for each seed with both settings, and the report gives the formation error and
the step time of each (the records' own figures, ``summary.json``).
"""

from __future__ import annotations

import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from fleet_agents.config import load_config
from orchestrator.inprocess import run_inprocess

__all__ = ["MODES", "run_rti_benchmark"]

MODES = {"converged": [], "rti": ["controller.max_iterations=1"]}
_FIGURES = (
    "formation_rms_error",
    "formation_rms_before_fault",
    "formation_rms_after_reform",
    "formation_max_error_after_transient",
    "min_separation",
    "solver_ms_median",
    "solver_ms_p99",
    "constraint_violations",
)


def run_rti_benchmark(
    configs: list[Path], seeds: int = 3, log: Callable[[str], None] = print
) -> dict[str, Any]:
    """Every config x seed x mode; per config and mode the mean and max of each figure."""
    rows: list[dict[str, Any]] = []
    with tempfile.TemporaryDirectory(prefix="fleet-rti-") as tmp:
        for config in configs:
            for seed in range(1, seeds + 1):
                for mode, sets in MODES.items():
                    cfg = load_config(config, [*sets, f"run.seed={seed}", "run.engine=inprocess"])
                    out = Path(tmp) / f"{config.stem}-{mode}-{seed}"
                    summary = run_inprocess(cfg, out, log=lambda _t: None, figures=False).summary
                    rows.append(
                        {"config": config.name, "mode": mode, "seed": seed}
                        | {k: summary.get(k) for k in _FIGURES}
                    )
                    rms = summary["formation_rms_error"]
                    log(f"{config.name} seed {seed} {mode}: formation RMS {rms:.4f} m")
    table = []
    for config in configs:
        for mode in MODES:
            mine = [r for r in rows if r["config"] == config.name and r["mode"] == mode]
            entry: dict[str, Any] = {"config": config.name, "mode": mode, "runs": len(mine)}
            for key in _FIGURES:
                values = [r[key] for r in mine if r[key] is not None]
                entry[key] = float(np.mean(values)) if values else None
                entry[f"{key}_max"] = float(np.max(values)) if values else None
            table.append(entry)
    return {"seeds": seeds, "rows": rows, "table": table}
