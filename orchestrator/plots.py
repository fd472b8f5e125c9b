"""Figures of a run, drawn from its CSV files (so ``fleet plot RUN_DIR`` can redraw them).

- ``trajectories.png``: like the paper's Fig. 3: each vehicle's track in its own colour,
  V0 dashed, the fleet frozen at five instants (triangles along the heading, thin lines
  from leader to follower), faulty vehicles circled.
- ``formation_error.png``: each vehicle's formation error |d_xy - d̄_xy| over time.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path
from typing import Any, Literal

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.axes import Axes
from matplotlib.lines import Line2D
from matplotlib.ticker import FixedLocator, FuncFormatter, NullLocator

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
_ERROR_TICKS = (0.0, 0.05, 0.1, 0.2, 0.5, 1.0, 2.0, 5.0, 10.0, 20.0, 50.0, 100.0, 1000.0)


def _trajectory_marks(with_faulty: bool) -> list[Line2D]:
    """Legend entries of the marks of the trajectory figure (not of the vehicles)."""
    marks = [
        Line2D([], [], ls="none", marker=(3, 0, 0), ms=8, color="0.3", label="heading at k"),
        Line2D([], [], color="0.6", lw=0.8, label="follower to leader"),
    ]
    if with_faulty:
        marks.append(
            Line2D([], [], ls="none", marker="o", ms=10, mfc="none", mec="red", label="faulty")
        )
    return marks


def _legend(
    ax: Axes,
    n_vehicles: int,
    loc: Literal["best", "upper right"],
    marks: list[Line2D] | None = None,
) -> None:
    """One entry per vehicle up to 20 vehicles (plus the marks, and the moments drawn);
    a larger fleet gets a note instead (its colours cycle, and a hundred entries would
    not fit the figure)."""
    if n_vehicles <= _MAX_LEGEND:
        handles, _ = ax.get_legend_handles_labels()
        ax.legend(handles=[*handles, *(marks or [])], loc=loc, fontsize=7, ncol=2)
    else:
        ax.text(
            0.01,
            0.99,
            f"{n_vehicles} vehicles (colours cycle)",
            transform=ax.transAxes,
            va="top",
            fontsize=8,
        )


def _substitutions(folder: Path) -> list[dict[str, Any]]:
    """The substitutions of ``summary.json`` (none if the folder has no summary yet)."""
    path = folder / "summary.json"
    if not path.is_file():
        return []
    subs: list[dict[str, Any]] = json.loads(path.read_text(encoding="utf-8")).get(
        "substitutions", []
    )
    return subs


def _mark_moments(ax: Axes, subs: list[dict[str, Any]]) -> None:
    """Vertical lines at every fault, detection and re-formation, in the legend."""
    styles = {
        "k_fault": ("fault", "red", "--"),
        "k_detected": ("detected", "darkorange", ":"),
        "k_reformed": ("re-formed", "green", "-."),
    }
    for s in subs:
        for key, (what, colour, style) in styles.items():
            k = s.get(key)
            if k is not None:
                ax.axvline(k, color=colour, ls=style, lw=1.2, label=f"V{s['faulty']} {what} ({k})")


def plot_run(
    run_dir: str | Path,
    faulty: dict[int, int] | set[int] | None = None,
    substitutions: list[dict[str, Any]] | None = None,
) -> list[Path]:
    """Draw both figures into ``run_dir``; returns their paths. ``substitutions`` (by
    default ``summary.json``'s) mark the moments of every fault; ``faulty`` (by default
    from them): the vehicles to circle, from the sample given (a set: throughout)."""
    folder = Path(run_dir)
    subs = _substitutions(folder) if substitutions is None else substitutions
    if faulty is None:  # circled from its first departure on
        faulty = {}
        for s in subs:
            k = s["k_detected"] if s["k_fault"] is None else s["k_fault"]
            faulty[s["faulty"]] = min(k, faulty.get(s["faulty"], k))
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
            at = [by[(k, v)] for v in vehicles if (k, v) in by]
            if at:  # the instant's sample, above the fleet
                top = max(at, key=lambda r: _f(r["y"]))
                ax.annotate(
                    f"k={k}",
                    (_f(top["x"]), _f(top["y"])),
                    xytext=(0, 10),
                    textcoords="offset points",
                    ha="center",
                    fontsize=8,
                    color="0.25",
                )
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
    ax.set_title("Trajectories (fleet frozen at five instants, sample k of each marked)")
    _legend(ax, len(vehicles), loc="best", marks=_trajectory_marks(bool(since)))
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
    _mark_moments(ax, subs)
    ax.set_xlabel("sample")
    ax.set_ylabel("formation error |d - d̄| (m)")
    ax.set_yscale("symlog", linthresh=0.1, linscale=0.5)
    ax.set_ylim(bottom=0.0)
    ceiling = ax.get_ylim()[1]
    ax.yaxis.set_major_locator(FixedLocator([t for t in _ERROR_TICKS if t <= ceiling]))
    ax.yaxis.set_major_formatter(FuncFormatter(lambda y, _: f"{y:g}"))
    ax.yaxis.set_minor_locator(NullLocator())
    ax.set_title("Formation error (linear below 0.1 m, logarithmic above)", fontsize=10)
    ax.grid(True, alpha=0.3)
    _legend(ax, len(vehicles), loc="upper right")
    err = folder / "formation_error.png"
    fig.tight_layout()
    fig.savefig(err)
    plt.close(fig)
    return [traj, err]
