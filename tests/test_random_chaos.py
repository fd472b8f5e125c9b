"""The random fault-schedule generator: deterministic, valid, replayable, checked."""

from __future__ import annotations

from pathlib import Path

import pytest

from fleet_agents.config import load_config
from orchestrator.inprocess import run_inprocess
from orchestrator.random_chaos import PAPER, check_schedule, random_schedule


@pytest.mark.parametrize("seed", range(1, 41))
def test_a_schedule_is_a_valid_config_and_a_function_of_its_seed(seed: int) -> None:
    s = random_schedule(seed)
    assert s == random_schedule(seed)
    assert 3 <= s.vehicles <= 12
    assert len(s.killed) <= (s.vehicles - 1) // 2  # a majority survives
    config = load_config(PAPER, [*s.overrides, "run.engine=inprocess"])
    assert config.fleet.vehicles == s.vehicles
    assert "fleet run configs/paper.yaml --engine inprocess" in s.command()


def test_schedules_differ_and_cover_every_fault_kind() -> None:
    seen = " ".join(o for seed in range(1, 80) for o in random_schedule(seed).overrides)
    for kind in ("kind: kill", "kind: stop", "kind: modem", "kind: partition", "drop_link"):
        assert kind in seen, kind
    assert "override_loss" in seen
    assert len({tuple(random_schedule(seed).overrides) for seed in range(1, 30)}) == 29


@pytest.mark.parametrize("seed", [3, 5])
def test_a_schedule_runs_and_its_record_is_checked(tmp_path: Path, seed: int) -> None:
    """Two schedules that pass today (kept as regression cases); the checker finds a
    planted violation in the same record."""
    s = random_schedule(seed)
    config = load_config(PAPER, [*s.overrides, "run.engine=inprocess"])
    outcome = run_inprocess(config, tmp_path / "r", log=lambda _t: None)
    assert check_schedule(s, tmp_path / "r", outcome.summary) == []
    assert check_schedule(s, tmp_path / "r", outcome.summary, error_m=1e-6) != []
