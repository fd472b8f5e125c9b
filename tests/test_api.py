"""The Python API: ``orchestrator.run``, ``load_run``, ``run_sweep``, and the example
script in docs/ (what a notebook user runs)."""

from __future__ import annotations

import asyncio
import subprocess
import sys
from pathlib import Path

import pandas as pd
import pytest

import orchestrator
from fleet_agents.config import load_config
from fleet_agents.errors import ArgumentError, ConfigError, RecordError

ROOT = Path(__file__).resolve().parent.parent
PAPER = ROOT / "configs" / "paper.yaml"


@pytest.fixture(scope="module")
def short(tmp_path_factory: pytest.TempPathFactory) -> orchestrator.Run:
    out = tmp_path_factory.mktemp("api") / "paper"
    return orchestrator.run(PAPER, overrides=["run.samples=90"], engine="inprocess", out=out)


def test_run_returns_the_record_as_dataframes(short: orchestrator.Run) -> None:
    assert short.summary["samples_completed"] == 90
    assert short.config.run.engine == "inprocess"
    tel = short.telemetry
    assert isinstance(tel, pd.DataFrame)
    assert len(tel) == short.summary["telemetry_rows"] == 5 * 90
    assert set(tel["vehicle"]) == {1, 2, 3, 4, 5}
    assert len(short.v0) == 90
    assert (short.channel["receiver"] != short.channel["sender"]).all()
    assert "run_started" in set(short.events["event"])
    assert len(short.timing) == len(tel)
    [sub] = short.summary["substitutions"]
    assert (sub["faulty"], sub["substitute"], sub["k_fault"]) == (2, 4, 75)


def test_load_run_reads_back_the_same_record(short: orchestrator.Run) -> None:
    again = orchestrator.load_run(short.folder)
    assert again.summary == short.summary
    assert again.config == short.config
    pd.testing.assert_frame_equal(again.telemetry, short.telemetry)


@pytest.mark.zenoh
def test_run_works_inside_a_running_event_loop(tmp_path: Path) -> None:
    """As in Jupyter, where a loop is already running when a cell calls run(): the
    process engine (which runs its own loop) on real processes."""

    async def cell() -> orchestrator.Run:
        return orchestrator.run(
            load_config(PAPER),  # a RunConfig, with overrides on top
            overrides=["run.samples=8", "faults=[]"],
            engine="process",
            out=tmp_path / "in-loop",
        )

    result = asyncio.run(cell())
    assert result.summary["samples_completed"] == 8
    assert len(result.telemetry) == 40


def test_run_takes_a_dict_and_reports_bad_input(tmp_path: Path) -> None:
    data = load_config(PAPER).model_dump(mode="json")
    result = orchestrator.run(
        data, overrides=["run.samples=5", "faults=[]"], engine="inprocess", out=tmp_path / "d"
    )
    assert result.summary["samples_completed"] == 5
    with pytest.raises(ArgumentError, match="expected a path, a RunConfig or a dict, got int"):
        orchestrator.run(3)  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="unknown key"):
        orchestrator.run(data, overrides=["run.smples=5"], out=tmp_path / "e")


def test_load_run_says_what_is_missing(tmp_path: Path) -> None:
    with pytest.raises(RecordError, match="not a run folder"):
        orchestrator.load_run(tmp_path)
    (tmp_path / "config.json").write_text("{}")
    with pytest.raises(RecordError, match="fleet summarize"):
        orchestrator.load_run(tmp_path)


@pytest.mark.slow
@pytest.mark.processes
def test_the_notebook_example_runs(tmp_path: Path) -> None:
    """docs/examples/notebook.py: config -> DataFrame -> figure -> sweep."""
    proc = subprocess.run(
        [sys.executable, str(ROOT / "docs" / "examples" / "notebook.py"), str(tmp_path)],
        capture_output=True,
        text=True,
        timeout=300,
        cwd=ROOT,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    assert "V2 (actuator w bias) at 75" in proc.stdout
    assert (tmp_path / "formation_error_by_vehicle.png").is_file()
    results = pd.read_csv(tmp_path / "sweep" / "results.csv")
    assert len(results) == 4
    assert (results["status"] == "finished").all()
