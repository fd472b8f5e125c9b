"""From a config to a DataFrame, a figure and a sweep, in Python: what a notebook does.

Run it from the repository root (the test suite runs it too)::

    python docs/examples/notebook.py [OUT_FOLDER]
"""

from __future__ import annotations

import sys
import tempfile
from pathlib import Path

import matplotlib

matplotlib.use("Agg")  # no display needed; a notebook shows the figures inline

import orchestrator

ROOT = Path(__file__).resolve().parents[2]


def main(out: Path) -> None:

    # 1. One run: the paper's scenario on the in-process engine (same record as processes).
    run = orchestrator.run(ROOT / "configs" / "paper.yaml", engine="inprocess", out=out / "paper")
    for s in run.summary["substitutions"]:
        print(
            f"V{s['faulty']} ({s['kind']}) at {s['k_fault']}: detected {s['k_detected']}, "
            f"V{s['substitute']} takes slot {s['slot']}, re-formed {s['k_reformed']}"
        )
    print(f"formation error after re-forming: {run.summary['formation_rms_after_reform']:.3f} m")

    # 2. The record as DataFrames: each vehicle's formation error over time.
    error = run.telemetry.pivot(index="sample", columns="vehicle", values="err_xy")
    print(error.describe().loc[["mean", "max"]].round(3))
    ax = error.plot(logy=True, figsize=(7, 3), title="formation error (m)")
    ax.figure.savefig(out / "formation_error_by_vehicle.png")

    # What the acoustic channel did, per receiver.
    print(run.channel.groupby(["receiver", "outcome"]).size().unstack(fill_value=0))

    # 3. A small sweep: formation error against the loss rate, two seeds per point.
    sweep_file = out / "loss.yaml"
    sweep_file.write_text(
        f"name: loss-small\nbase: {ROOT / 'configs' / 'paper.yaml'}\n"
        'set: ["run.samples=60", "faults=[]", "run.engine=inprocess",\n'
        '      "channel.loss={kind: gilbert_elliott, loss_rate: 0.0, mean_burst: 2.0}"]\n'
        "grid:\n  channel.loss.loss_rate: [0.0, 0.3]\nseeds: 2\njobs: 2\n",
        encoding="utf-8",
    )
    sweep = orchestrator.run_sweep(sweep_file, out=out / "sweep")
    table = sweep.aggregate[sweep.aggregate["metric"] == "formation_rms_error"]
    print(table[["channel.loss.loss_rate", "n", "mean", "max"]].to_string(index=False))
    print(f"record in {out}")


if __name__ == "__main__":  # a script that starts runs needs the guard (multiprocessing)
    main(Path(sys.argv[1]) if len(sys.argv) > 1 else Path(tempfile.mkdtemp(prefix="fleet-")))
