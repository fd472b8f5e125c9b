"""The two engines run the same vehicles: same config and seed, same bytes.

The process engine (a process per glider over Zenoh, lockstep clock) and the in-process
engine (the same nodes, modems, codec and channel over an in-memory hub) must write
byte-identical ``telemetry.csv``, ``telemetry_v0.csv`` and ``channel.csv``: on the paper
scenario (with its actuator fault), on the lossy channel (Gilbert-Elliott bursts, link
budget, CDMA), under a partition, a one-way link blackout and a kill, and with spatial
cells that keep most packets from most modems.
"""

from __future__ import annotations

import json
from pathlib import Path

import pandas as pd
import pytest

from fleet_agents.config import RunConfig, load_config
from fleet_agents.errors import ConfigError, RunError
from orchestrator.launch import run_fleet

ROOT = Path(__file__).resolve().parents[1]
DETERMINISTIC = ("telemetry.csv", "telemetry_v0.csv", "channel.csv")


def _config(name: str, *overrides: str) -> RunConfig:
    return load_config(ROOT / "configs" / name, list(overrides))


def _quiet(_text: str) -> None:
    pass


def _files(folder: Path) -> dict[str, bytes]:
    return {name: (folder / name).read_bytes() for name in DETERMINISTIC}


@pytest.mark.zenoh
@pytest.mark.slow
@pytest.mark.parametrize(
    ("name", "overrides"),
    [
        ("paper.yaml", ()),
        ("lossy.yaml", ("run.samples=60",)),
        ("comm_faults.yaml", ()),
        # spatial cells that filter: a wedge 10 m apart, modems that reach 27 m (a glider
        # hears its neighbours only; some cross cell borders): the agents wait for the
        # packets they are sure to hear and decide the same ones in both engines
        (
            "fleet10.yaml",
            (
                "fleet.vehicles=9",
                "fleet.shape.along=10.0",
                "fleet.shape.across=10.0",
                "channel.max_range_m=27.0",
                "run.samples=40",
            ),
        ),
        # a slow modem (a 32-byte frame takes 3.2 s): packets wait for it and go out at a
        # later sample, which the tick names (before, a packet that waited went out with
        # the time the modem freed, and a receiver decided it at one sample or the next as
        # the processes raced: channel.csv differed between the engines)
        ("paper.yaml", ("run.samples=40", "channel.bitrate_bps=80.0")),
        # a stopped agent finds the ticks of its stop queued when it resumes: it runs none
        (
            "paper.yaml",
            ("run.samples=40", "faults=[{vehicle: 3, at_sample: 10, kind: stop, duration: 5}]"),
        ),
    ],
)
def test_the_engines_write_byte_identical_records(
    tmp_path: Path, name: str, overrides: tuple[str, ...]
) -> None:
    procs = run_fleet(_config(name, *overrides), tmp_path / "process", log=_quiet)
    inproc = run_fleet(
        _config(name, *overrides, "run.engine=inprocess"), tmp_path / "inprocess", log=_quiet
    )
    a, b = _files(procs.run_dir), _files(inproc.run_dir)
    for file in DETERMINISTIC:
        assert a[file] == b[file], f"{name}: {file} differs between the engines"
    tel = pd.read_csv(procs.run_dir / "telemetry.csv")
    assert len(tel) > 0
    for summary in (procs.summary, inproc.summary):
        assert summary["sim_s"] > 0
    assert procs.summary["engine"] == "process"
    if any("max_range_m" in o for o in overrides):  # no barrier waited for a far packet
        assert procs.summary["barrier_missing"] == 0
        channel = pd.read_csv(procs.run_dir / "channel.csv")
        assert channel["distance_m"].max() < 30.0  # the far packets were not decided
    assert inproc.summary["engine"] == "inprocess"
    if any("kind: stop" in o for o in overrides):  # V3 missed 10-14, in both
        for outcome in (procs, inproc):
            rows = pd.read_csv(outcome.run_dir / "telemetry.csv")
            samples = set(rows[rows.vehicle == 3]["sample"])
            assert samples == set(range(40)) - set(range(10, 15))
    if name == "comm_faults.yaml":  # the kill really happened, in both, at sample 65
        for outcome in (procs, inproc):
            rows = pd.read_csv(outcome.run_dir / "telemetry.csv")
            assert rows[rows.vehicle == 5]["sample"].max() == 64
            assert outcome.crashed == []  # a scheduled kill is not a crash
            events = [json.loads(line) for line in (outcome.run_dir / "events.jsonl").open()]
            assert any(e["event"] == "fault_injected" and e.get("detail") == "kill" for e in events)
            faulty = {s["faulty"] for s in outcome.summary["substitutions"]}
            assert 5 in faulty


def test_an_inprocess_run_depends_on_its_seed(tmp_path: Path) -> None:
    a = run_fleet(
        _config("lossy.yaml", "run.samples=30", "run.engine=inprocess"), tmp_path / "a", log=_quiet
    )
    b = run_fleet(
        _config("lossy.yaml", "run.samples=30", "run.engine=inprocess", "run.seed=99"),
        tmp_path / "b",
        log=_quiet,
    )
    fa, fb = _files(a.run_dir), _files(b.run_dir)
    assert fa["telemetry.csv"] != fb["telemetry.csv"]
    assert fa["channel.csv"] != fb["channel.csv"]
    channel = pd.read_csv(a.run_dir / "channel.csv")
    assert (~channel["delivered"]).sum() > 0  # the channel really dropped packets


def test_the_inprocess_engine_runs_in_virtual_time_only() -> None:
    with pytest.raises(ConfigError, match="inprocess engine runs in virtual time"):
        _config("paper.yaml", "run.engine=inprocess", "run.clock=realtime")


def test_kill_and_stop_faults_need_sample_boundaries(tmp_path: Path) -> None:
    config = _config(
        "paper.yaml", "run.clock=realtime", "faults=[{vehicle: 3, at_sample: 5, kind: kill}]"
    )
    with pytest.raises(RunError, match="expected the lockstep clock or the inprocess engine"):
        run_fleet(config, tmp_path / "r", log=_quiet)
    assert not (tmp_path / "r").exists()  # nothing started, nothing written


def test_a_stop_fault_needs_a_duration() -> None:
    with pytest.raises(ConfigError, match="a stop fault needs"):
        _config("paper.yaml", "faults=[{vehicle: 3, at_sample: 5, kind: stop}]")
