"""Sweeps: a small one end to end with real processes, resume, aggregates, bad input."""

from __future__ import annotations

import contextlib
import json
from pathlib import Path
from typing import Any

import pandas as pd
import pytest

from fleet_agents.errors import ConfigError
from orchestrator.cli import main
from orchestrator.sweep import load_aggregate, load_sweep, run_sweep

ROOT = Path(__file__).parent.parent


def _sweep_file(tmp_path: Path, body: str) -> Path:
    path = tmp_path / "sweep.yaml"
    path.write_text(f"base: {ROOT / 'configs' / 'paper.yaml'}\n{body}")
    return path


SMALL = """name: small
set: ["run.samples=15", "faults=[]", "run.transient_samples=5"]
grid:
  controller.horizon: [3, 5]
seeds: 2
jobs: 2
"""


@pytest.mark.zenoh
def test_a_small_sweep_end_to_end_resumes_and_aggregates(tmp_path: Path) -> None:
    spec, base = load_sweep(_sweep_file(tmp_path, SMALL))
    out = tmp_path / "out"
    result = run_sweep(spec, base, out, log=lambda _t: None)
    rows = pd.read_csv(out / "results.csv")
    assert len(rows) == 4
    assert set(rows["status"]) == {"finished"}
    assert sorted(rows["controller.horizon"].unique()) == [3, 5]
    assert sorted(rows["seed"].unique()) == [1, 2]
    # every run is an ordinary run folder
    run_dirs = sorted(p for p in out.iterdir() if p.is_dir())
    assert len(run_dirs) == 4
    assert all((p / "telemetry.csv").is_file() for p in run_dirs)
    # the aggregate equals what the per-run table gives
    agg = pd.read_csv(out / "aggregate.csv")
    for metric in ("formation_rms_error", "solver_ms_median", "msgs_delivered"):
        recomputed = rows.groupby("controller.horizon")[metric].agg(["mean", "std", "min", "max"])
        recomputed["std"] = rows.groupby("controller.horizon")[metric].std(ddof=0)
        mine = agg[agg["metric"] == metric].set_index("controller.horizon")
        for col in ("mean", "std", "min", "max"):
            assert mine[col].to_numpy() == pytest.approx(recomputed[col].to_numpy(), rel=1e-12)
    assert (out / "formation_rms_error.png").is_file()
    assert len(result["figures"]) >= 3
    # resume: finished runs are skipped, a broken one is redone
    stamps = {p.name: (p / "summary.json").stat().st_mtime_ns for p in run_dirs}
    broken = run_dirs[0]
    (broken / "summary.json").unlink()
    messages: list[str] = []
    run_sweep(spec, base, out, log=messages.append)
    assert any("3 of 4 runs already finished" in m for m in messages)
    for p in run_dirs[1:]:
        assert (p / "summary.json").stat().st_mtime_ns == stamps[p.name]
    assert json.loads((broken / "summary.json").read_text())["samples_completed"] == 15


@pytest.mark.zenoh
def test_a_failing_run_is_recorded_and_does_not_stop_the_others(tmp_path: Path) -> None:
    body = """name: failing
set: ["run.samples=10", "faults=[]"]
points:
  - {run.startup_timeout_s: 0.001}
  - {run.startup_timeout_s: 60.0}
seeds: 1
jobs: 2
"""
    spec, base = load_sweep(_sweep_file(tmp_path, body))
    result = run_sweep(spec, base, tmp_path / "out", log=lambda _t: None)
    status = {r["point"].split("-")[0]: r for r in result["rows"]}
    assert status["p000"]["status"] == "failed"
    assert "exit code 2" in status["p000"]["reason"]
    assert status["p001"]["status"] == "finished"


@pytest.mark.parametrize(
    ("body", "message"),
    [
        (
            "name: x\nseeds: 2\ngird: {run.seed: [1]}\n",
            r"gird: unknown key \(did you mean 'grid'\?\)",
        ),
        ("name: x\n", "give either grid"),
        ("name: x\ngrid: {controller.horizon: [3, 99]}\n", "point 1"),
        ("name: x\ngrid: {fleet.vehicels: [3]}\n", "fleet.vehicels: unknown key"),
        ("name: x\nseeds: 0\ngrid: {run.seed: [1]}\n", "seeds"),
    ],
)
def test_bad_sweep_files_get_clear_errors(tmp_path: Path, body: str, message: str) -> None:
    path = _sweep_file(tmp_path, body)
    with pytest.raises(ConfigError, match=message) as info:
        load_sweep(path)
    assert str(path) in str(info.value)


def test_every_sweep_in_configs_validates() -> None:
    files = sorted((ROOT / "configs" / "sweeps").glob("*.yaml"))
    assert {f.stem for f in files} >= {"loss", "horizon", "fleet_size", "fault_each"}
    for f in files:
        spec, _ = load_sweep(f)
        assert spec.point_overrides()


@pytest.mark.zenoh
def test_ctrl_c_stops_every_run_and_the_sweep_resumes_them(tmp_path: Path) -> None:
    import os
    import signal
    import subprocess
    import sys
    import time

    from tests.procs import alive

    body = """name: forever
set: ["run.samples=100000", "faults=[]"]
grid:
  controller.horizon: [3, 5]
seeds: 1
jobs: 2
"""
    sweep = _sweep_file(tmp_path, body)
    out = tmp_path / "out"
    proc = subprocess.Popen(
        [sys.executable, "-m", "orchestrator.cli", "sweep", str(sweep), "--out", str(out)],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        start_new_session=True,
    )
    children: list[int] = []
    try:
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline:
            states = []
            for status in out.glob("*/status.json"):
                with contextlib.suppress(ValueError):
                    states.append(json.loads(status.read_text()))
            if len(states) == 2 and all(
                s["state"] == "running" and s["sample"] >= 10 for s in states
            ):
                children = [s["orchestrator_pid"] for s in states]
                children += [pid for s in states for pid in s["children"].values()]
                break
            time.sleep(0.05)  # polls the runs' status files
        # 2 x (orchestrator + 5 agents + the warm server the agents fork from)
        assert len(children) == 2 * 7, "the runs did not start"
        proc.send_signal(signal.SIGINT)
        output, _ = proc.communicate(timeout=90)
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    assert proc.returncode == 130, output[-2000:]
    assert alive(children) == []
    for summary in out.glob("*/summary.json"):
        assert json.loads(summary.read_text())["interrupted"] is True


@pytest.mark.processes
def test_an_inprocess_sweep_forks_warm_runs_with_the_same_records(tmp_path: Path) -> None:
    """engine: inprocess runs fork from a warm server (no interpreter per run); each is
    an ordinary run folder, and the engine's records equal a direct in-process run's."""
    spec, base = load_sweep(_sweep_file(tmp_path, SMALL + "engine: inprocess\n"))
    out = tmp_path / "out"
    run_sweep(spec, base, out, log=lambda _t: None)
    rows = pd.read_csv(out / "results.csv")
    assert len(rows) == 4
    assert set(rows["status"]) == {"finished"}
    one = sorted(p for p in out.iterdir() if p.is_dir() and p.name.endswith("-s2"))[0]
    summary = json.loads((one / "summary.json").read_text())
    assert summary["engine"] == "inprocess"
    from fleet_agents.config import load_config
    from orchestrator.launch import run_fleet

    horizon = 3 if "horizon=3" in one.name else 5
    direct = run_fleet(
        load_config(
            base,
            [*spec.set, "run.engine=inprocess", "run.seed=2", f"controller.horizon={horizon}"],
        ),
        tmp_path / "direct",
        log=lambda _t: None,
    )
    for name in ("telemetry.csv", "channel.csv"):
        assert (one / name).read_bytes() == (direct.run_dir / name).read_bytes()
    agg, keys = load_aggregate(out)  # what fleet compare shows
    assert keys == ["controller.horizon"]
    assert {a["point"] for a in agg} == set(rows["point"])
    assert all(isinstance(a["mean"], float) for a in agg)
    assert main(["compare", str(out), str(one), str(direct.run_dir)]) == 0


@pytest.mark.zenoh
@pytest.mark.parametrize("engine", ["process", "inprocess"])
def test_runs_stop_and_keep_their_record_when_the_sweep_is_killed(
    tmp_path: Path, engine: str
) -> None:
    """SIGKILL of the sweep alone (no Ctrl-C, no clean-up of its own): every run notices
    its parent is gone, stops, writes its partial record, and leaves no process behind."""
    import os
    import signal
    import subprocess
    import sys
    import time

    from tests.procs import alive

    body = f"""name: orphans
set: ["run.samples=100000", "faults=[]"]
grid:
  controller.horizon: [3, 5]
seeds: 1
jobs: 2
engine: {engine}
"""
    out = tmp_path / "out"
    proc = subprocess.Popen(
        [sys.executable, "-m", "orchestrator.cli", "sweep", str(_sweep_file(tmp_path, body))]
        + ["--out", str(out)],
        cwd=ROOT,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    pids: list[int] = []

    def states() -> list[dict[str, Any]]:
        found = []
        for status in out.glob("*/status.json"):
            with contextlib.suppress(ValueError):
                found.append(json.loads(status.read_text()))
        return found

    try:
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline:
            now = states()
            if len(now) == 2 and all(s["state"] == "running" and s["sample"] >= 10 for s in now):
                pids = [s["orchestrator_pid"] for s in now]
                pids += [p for s in now for p in s.get("children", {}).values()]
                break
            time.sleep(0.05)  # polls the runs' status files
        assert len(pids) == (2 * 7 if engine == "process" else 2), "the runs did not start"
        os.kill(proc.pid, signal.SIGKILL)  # the sweep only: its runs are on their own
        proc.wait(timeout=10)
        deadline = time.monotonic() + 60
        while alive(pids) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert alive(pids) == []
        final = states()
        assert [s["state"] for s in final] == ["interrupted", "interrupted"]
        for summary in out.glob("*/summary.json"):
            assert json.loads(summary.read_text())["interrupted"] is True
        assert len(list(out.glob("*/telemetry.csv"))) == 2
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
        for p in pids:  # whatever a failure left, in its own session
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(p, signal.SIGKILL)
