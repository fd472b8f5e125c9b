"""Figures of a run, drawn from its CSV files (so ``fleet plot RUN_DIR`` can redraw them).

- ``trajectories.png``: like the paper's Fig. 3: each vehicle's track in its own colour,
  V0 dashed, the fleet frozen at five instants (triangles along the heading, thin lines
  from leader to follower), faulty vehicles circled.
- ``formation_error.png``: each vehicle's formation error |d_xy - d̄_xy| over time.
"""

from __future__ import annotations

import csv
from pathlib import Path
from typing import Literal

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.axes import Axes

from fleet_agents.errors import FleetError

__all__ = ["plot_run"]


def _read(path: Path) -> list[dict[str, str]]:
    if not path.is_file():
        raise FleetError(f"{path}: not found (is this a run folder?)")
    with path.open(newline="", encoding="utf-8") as fh:
        return list(csv.DictReader(fh))


def _f(value: str) -> float:
    return float(value) if value != "" else float("nan")


_MAX_LEGEND = 20


def _legend(ax: Axes, n_vehicles: int, loc: Literal["best", "upper right"]) -> None:
    """One entry per vehicle up to 20 vehicles; a larger fleet gets a note instead (its
    colours cycle, and a hundred entries would not fit the figure)."""
    if n_vehicles <= _MAX_LEGEND:
        ax.legend(loc=loc, fontsize=7, ncol=2)
    else:
        ax.text(
            0.01,
            0.99,
            f"{n_vehicles} vehicles (colours cycle)",
            transform=ax.transAxes,
            va="top",
            fontsize=8,
        )


def plot_run(run_dir: str | Path, faulty: dict[int, int] | set[int] | None = None) -> list[Path]:
    """Draw both figures into ``run_dir``; returns their paths."""
    folder = Path(run_dir)
    rows = _read(folder / "telemetry.csv")
    v0 = _read(folder / "telemetry_v0.csv")
    vehicles = sorted({int(r["vehicle"]) for r in rows})
    samples = sorted({int(r["sample"]) for r in rows})
    by = {(int(r["sample"]), int(r["vehicle"])): r for r in rows}
    colours = plt.get_cmap("tab10" if len(vehicles) <= 10 else "tab20")
    # vehicle -> first sample to circle it at (a set: circle it throughout)
    since = faulty if isinstance(faulty, dict) else dict.fromkeys(faulty or set(), 0)

    fig, ax = plt.subplots(figsize=(8, 6), dpi=120)
    if v0:
        ax.plot([_f(r["x"]) for r in v0], [_f(r["y"]) for r in v0], "k--", lw=1, label="V0")
    for i, v in enumerate(vehicles):
        pts = [(by[(k, v)]["x"], by[(k, v)]["y"]) for k in samples if (k, v) in by]
        xy = np.array([(_f(x), _f(y)) for x, y in pts])
        if len(xy):
            ax.plot(xy[:, 0], xy[:, 1], color=colours(i % colours.N), lw=1.2, label=f"V{v}")
    if samples:
        frozen = sorted({samples[int(j)] for j in np.linspace(0, len(samples) - 1, 5)})
        for k in frozen:
            for i, v in enumerate(vehicles):
                r = by.get((k, v))
                if r is None:
                    continue
                x, y, th = _f(r["x"]), _f(r["y"]), _f(r["theta"])
                ax.plot(
                    x, y, marker=(3, 0, np.degrees(th) - 90), ms=9, color=colours(i % colours.N)
                )
                lead = int(r["leader"])
                lr = by.get((k, lead)) if lead else None
                if lr is not None:
                    ax.plot([x, _f(lr["x"])], [y, _f(lr["y"])], color="0.6", lw=0.6)
                if v in since and k >= since[v]:
                    ax.plot(x, y, "o", ms=16, mfc="none", mec="red", mew=1.5)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.set_title("Trajectories (fleet frozen at five instants)")
    _legend(ax, len(vehicles), loc="best")
    traj = folder / "trajectories.png"
    fig.tight_layout()
    fig.savefig(traj)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(8, 4), dpi=120)
    for i, v in enumerate(vehicles):
        ks = [k for k in samples if (k, v) in by]
        ax.plot(
            ks,
            [_f(by[(k, v)]["err_xy"]) for k in ks],
            color=colours(i % colours.N),
            lw=1,
            label=f"V{v}",
        )
    ax.set_xlabel("sample")
    ax.set_ylabel("formation error |d - d̄| (m)")
    ax.set_yscale("symlog", linthresh=0.1)
    ax.grid(True, alpha=0.3)
    _legend(ax, len(vehicles), loc="upper right")
    err = folder / "formation_error.png"
    fig.tight_layout()
    fig.savefig(err)
    plt.close(fig)
    return [traj, err]
