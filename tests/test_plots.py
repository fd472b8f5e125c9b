"""Run figures: drawn from the CSV files alone, for small and large fleets."""

from __future__ import annotations

import csv
import warnings
from pathlib import Path

import pytest

from orchestrator.plots import plot_run


def _write_run(folder: Path, vehicles: int, samples: int) -> None:
    fields = ["sample", "vehicle", "x", "y", "theta", "leader", "err_xy"]
    with (folder / "telemetry.csv").open("w", newline="") as fh:
        out = csv.writer(fh)
        out.writerow(fields)
        for k in range(samples):
            for v in range(1, vehicles + 1):
                out.writerow([k, v, k * 0.4 - 2.0 * v, 2.0 * (v % 7), 0.0, max(v - 1, 0), 0.1])
    with (folder / "telemetry_v0.csv").open("w", newline="") as fh:
        out = csv.writer(fh)
        out.writerow(["sample", "x", "y"])
        for k in range(samples):
            out.writerow([k, k * 0.4, 0.0])


@pytest.mark.parametrize("vehicles", [5, 100])
def test_figures_are_drawn_without_warnings(tmp_path: Path, vehicles: int) -> None:
    _write_run(tmp_path, vehicles, 12)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # e.g. a legend of 100 entries that cannot fit
        paths = plot_run(tmp_path, faulty={2: 5})
    assert [p.name for p in paths] == ["trajectories.png", "formation_error.png"]
    assert all(p.stat().st_size > 10_000 for p in paths)
