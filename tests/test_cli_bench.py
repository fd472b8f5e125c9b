"""``fleet bench mpc`` writes the report and the dump it promises."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from orchestrator.cli import main


def test_bench_mpc_writes_report_and_dump(tmp_path: Path) -> None:
    report, dump = tmp_path / "bench.json", tmp_path / "dump.json"
    code = main(
        [
            "bench",
            "mpc",
            "--instances",
            "6",
            "--repeats",
            "1",
            "--samples",
            "3",
            "--json",
            str(report),
            "--dump",
            str(dump),
        ]
    )
    assert code == 0
    data = json.loads(report.read_text())
    assert data["instances"] == 6 + (3 - 1) * 5  # sample 0 holds: no leader heard yet
    for key in ("median_ms", "p99_ms", "mean_iterations"):
        assert data["controller"][key] > 0
    for key in ("median_ms", "p99_ms"):
        assert data["reference"][key] > 0
    assert data["speedup_median"] > 1
    assert data["cost_gap_max_rel"] <= 0.01
    assert data["constraint_violation_max"] <= 1e-6
    sep = data["separation"]
    for label in ("without", "with", "with, no consistency rule"):
        assert sep[label]["median_ms"] > 0, label
    assert sep["without"]["constrained_steps"] == 0
    for label in ("with", "with, no consistency rule"):  # every instance crosses a path
        assert sep[label]["constrained_steps"] == sep["instances"], label
    dumped = json.loads(dump.read_text())
    assert len(dumped["instances"]) == data["instances"]
    first = dumped["instances"][0]
    assert len(first["controller_U"]) == dumped["settings"]["horizon"]
    assert {"d", "u_prev", "own_profile", "leader_profile", "leader_age", "d_bar"} <= first.keys()


def test_bench_wire_writes_the_report(tmp_path: Path) -> None:
    report = tmp_path / "wire.json"
    assert main(["bench", "wire", "--repeats", "5", "--json", str(report)]) == 0
    data = json.loads(report.read_text())
    assert data["state_broadcast_bytes"] == 32
    assert data["json_bytes"] > 200
    assert data["msgpack_f64_bytes"] > 200
    assert data["encode_us"] > 0
    assert data["decode_us"] > 0
    assert data["types"][0]["type"] == "StateBroadcast"
    q = data["quantization"]
    assert q["max_error"]["position_m"] <= 0.005 + 1e-9
    assert abs(q["formation_rms_quantized_m"] - q["formation_rms_exact_m"]) < 0.01


@pytest.mark.zenoh
def test_bench_engines_times_both_engines_on_identical_runs(tmp_path: Path) -> None:
    config = tmp_path / "short.yaml"
    paper = (Path(__file__).resolve().parents[1] / "configs" / "paper.yaml").read_text()
    config.write_text(paper.replace("samples: 150", "samples: 12"), encoding="utf-8")
    report = tmp_path / "engines.json"
    code = main(
        [
            "bench",
            "engines",
            "--config",
            str(config),
            "--no-sweep",
            "--repeats",
            "1",
            "--json",
            str(report),
        ]
    )
    assert code == 0
    data = json.loads(report.read_text())
    assert data["records_identical"] is True
    for engine in ("process", "inprocess"):
        assert data["paper"][engine]["sim_s"] > 0
        assert data["paper"][engine]["wall_s"] > data["paper"][engine]["sim_s"]
    assert data["sweep_s"] == {}


@pytest.mark.processes
def test_bench_chaos_random_runs_in_parallel_jobs_with_the_same_results(tmp_path: Path) -> None:
    """Two workers give the report one worker gives (seed order, same checks)."""
    reports = []
    for jobs in (1, 2):
        out = tmp_path / f"random-{jobs}.json"
        args = ["bench", "chaos", "--random", "2", "--first-seed", "47", "--jobs", str(jobs)]
        assert main([*args, "--json", str(out)]) == 0
        reports.append(json.loads(out.read_text()))
    one, two = reports
    assert (one["jobs"], two["jobs"]) == (1, 2)
    for key in ("schedules", "violations", "min_separation_m", "not_reformed", "failures"):
        assert one[key] == two[key], key
    assert one["schedules"] == 2


def test_bench_chaos_random_refuses_no_workers(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["bench", "chaos", "--random", "2", "--jobs", "0"]) == 2
    assert "--jobs: expected at least 1 worker, got 0" in capsys.readouterr().out


@pytest.mark.parametrize(
    ("extra", "message"),
    [
        (["--config", "no/such.yaml"], "no/such.yaml: config file not found"),
        (["--config", "seven.yaml"], "expected fleet.vehicles = 5, got 7"),
        (["--seeds", "0"], "--seeds: expected at least 1 seed per scenario, got 0"),
        (["--config", "seven.yaml", "--random", "2"], "expected --config without --random"),
    ],
)
def test_bench_chaos_refuses_bad_options_before_running_anything(
    tmp_path: Path,
    monkeypatch: pytest.MonkeyPatch,
    capsys: pytest.CaptureFixture[str],
    extra: list[str],
    message: str,
) -> None:
    import orchestrator.chaos

    def no_run(*args: object, **kwargs: object) -> None:
        raise AssertionError("a scenario ran")

    monkeypatch.setattr(orchestrator.chaos, "run_scenario", no_run)
    monkeypatch.chdir(tmp_path)  # and not the project's folder
    paper = orchestrator.chaos.PAPER.read_text()
    (tmp_path / "seven.yaml").write_text(paper.replace("vehicles: 5", "vehicles: 7"))
    assert main(["bench", "chaos", *extra]) == 2
    assert message in capsys.readouterr().out


def test_bench_chaos_finds_the_paper_config_from_any_folder(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The scenarios' runs get the project's paper config as an absolute path, run from
    a folder with no ``configs/`` in it."""
    import orchestrator.chaos

    given: list[str] = []

    def first_only(*args: object, config: str, **kwargs: object) -> None:
        given.append(config)
        raise KeyboardInterrupt  # one is enough

    monkeypatch.setattr(orchestrator.chaos, "run_scenario", first_only)
    monkeypatch.chdir(tmp_path)
    with pytest.raises(KeyboardInterrupt):
        orchestrator.chaos.run_chaos_benchmark(1, log=lambda _text: None)
    assert given == [str(orchestrator.chaos.PAPER)]
    assert Path(given[0]).is_absolute()
    assert Path(given[0]).is_file()


def test_the_scenarios_run_on_the_process_engine_whatever_the_config(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The actions signal agent processes: a config with ``run.engine: inprocess`` is
    run as processes, not failed with a missing process table."""
    import orchestrator.chaos

    config = tmp_path / "inprocess.yaml"
    config.write_text(orchestrator.chaos.PAPER.read_text() + "\n")
    seen: list[list[str]] = []

    def popen(args: list[str], **kwargs: object) -> None:
        seen.append(args)
        raise KeyboardInterrupt  # no run: the command line is what is checked

    monkeypatch.setattr(orchestrator.chaos.subprocess, "Popen", popen)
    (scenario, *_) = orchestrator.chaos.standard_scenarios()
    with pytest.raises(KeyboardInterrupt):
        orchestrator.chaos.run_scenario(scenario, tmp_path / "r", config=config)
    (args,) = seen
    sets = [args[i + 1] for i, a in enumerate(args) if a == "--set"]
    assert "run.engine=process" in sets
    assert sets.index("run.engine=process") < len(sets) - len(scenario.sets)  # before its own


def test_the_density_bench_counts_what_each_modem_decides(tmp_path: Path) -> None:
    """In process, on the spread-out fleet: with cells a modem decides the packets of its
    neighbours, without them every other vehicle's."""
    from orchestrator.bench.fleet import _inprocess_row

    spread = Path(__file__).resolve().parents[1] / "configs" / "spread.yaml"
    on = _inprocess_row(spread, 40, 6, tmp_path / "on", cells=True)
    off = _inprocess_row(spread, 40, 6, tmp_path / "off", cells=False)
    # all 39 others' packets (none decided at sample 0; a delivery is recorded on arrival,
    # and the last sample's far ones arrive after the run)
    assert 0.75 * 39 < off["decided_per_agent_sample"] <= 39
    assert 5 < on["decided_per_agent_sample"] < 0.6 * off["decided_per_agent_sample"]
    assert on["ms_per_agent_sample"] > 0


def test_bench_fleet_prints_the_fixed_density_tables(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    import orchestrator.bench.fleet as bench

    def row(n: int, cells: bool, cpu: float) -> dict[str, object]:
        return {
            "vehicles": n,
            "cells": cells,
            "agent_samples": 10 * n,
            "agent_samples_expected": 10 * n,
            "deadline_misses": 0,
            "deadline_miss_pct": 0.0,
            "decided_per_agent_sample": 17.0,
            "cpu_ms_per_agent_sample": cpu,
            "orchestrator_cpu_pct": 10.0,
            "solver_ms_median": 1.0,
            "wall_s": 12.0,
        }

    report = {
        "sizes": [],
        "memory": [],
        "memory_samples": 20,
        "density": {
            "config": "configs/spread.yaml",
            "realtime": [row(50, True, 8.0), row(250, True, 10.0), row(250, False, 30.0)],
            "inprocess": [
                {
                    "vehicles": 50,
                    "cells": True,
                    "decided_per_agent_sample": 17.0,
                    "ms_per_agent_sample": 4.0,
                },
            ],
        },
        "paper_lockstep_wall_s": 5.0,
        "paper_samples": 150,
        "paper_vehicles": 5,
    }
    monkeypatch.setattr(bench, "run_fleet_benchmark", lambda *a, **k: report)
    assert main(["bench", "fleet", "--sizes", "", "--memory-sizes", ""]) == 0
    out = capsys.readouterr().out
    assert "Fixed density (configs/spread.yaml)" in out
    assert "The same fleets in process" in out
    assert "250 against 50 vehicles: 1.25x (target <= 1.5x)" in out
