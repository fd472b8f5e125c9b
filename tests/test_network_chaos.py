"""Random network misbehaviour without any vehicle fault, on the in-process engine.

The random fault schedules (``test_random_chaos.py``) draw faults of vehicles and links
that drop packets. These draw what a network does to packets it delivers: delay them
(every link, or one), reorder them, duplicate them, corrupt them, and lose some on one
link, each over a random window, 1-4 at once, in fleets of 3-7. Delays stay below the
FAULTY timeout. Nothing is faulty, so the record must show no substitution, nobody out
of the plane, one agreed view, and the formation within 1.5 m at the end (the chaos
invariants of :func:`orchestrator.chaos.check_invariants`).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from fleet_agents.config import load_config
from orchestrator.chaos import Scenario, check_invariants
from orchestrator.inprocess import run_inprocess

PAPER = Path(__file__).parent.parent / "configs" / "paper.yaml"
SAMPLES = 100


def network_chaos(seed: int) -> tuple[int, list[str]]:
    """(fleet size, chaos rules as config entries) of schedule ``seed``."""
    rng = np.random.default_rng(10_000 + seed)
    n = int(rng.integers(3, 8))
    rules = []
    for _ in range(int(rng.integers(1, 5))):
        start = int(rng.integers(5, 60))
        end = start + int(rng.integers(5, 35))
        window = f"start_s: {start}, end_s: {end}"
        a, b = (int(x) for x in rng.choice(np.arange(1, n + 1), 2, replace=False))
        kind = str(rng.choice(["delay", "delay_link", "reorder", "duplicate", "corrupt", "loss"]))
        if kind == "delay":
            rules.append(
                f"{{kind: override_delay, {window}, delay_s: {rng.uniform(0.2, 1.5):.2f}}}"
            )
        elif kind == "delay_link":
            d = rng.uniform(0.2, 2.5)
            rules.append(
                f"{{kind: override_delay, {window}, delay_s: {d:.2f}, src: {a}, dst: {b}}}"
            )
        elif kind == "reorder":
            rules.append(f"{{kind: reorder, {window}, max_delay_s: {rng.uniform(0.3, 1.5):.2f}}}")
        elif kind == "duplicate":
            rules.append(f"{{kind: duplicate, {window}, probability: {rng.uniform(0.1, 0.9):.2f}}}")
        elif kind == "corrupt":
            p = rng.uniform(0.05, 0.3)
            rules.append(f"{{kind: corrupt, {window}, probability: {p:.2f}, mode: any}}")
        else:
            loss = rng.uniform(0.1, 0.4)
            rules.append(f"{{kind: override_loss, {window}, loss: {loss:.2f}, src: {a}, dst: {b}}}")
    return n, rules


# 69: reordering by up to 1.36 s with 11-12% corruption; one vehicle stepped down once
# while the channel's lateness was the freshest broadcast's of the last sample
@pytest.mark.parametrize("seed", [*range(1, 13), 69])
def test_a_network_that_delays_reorders_duplicates_and_corrupts_faults_nobody(
    seed: int, tmp_path: Path
) -> None:
    n, rules = network_chaos(seed)
    sets = [
        "run.engine=inprocess",
        f"fleet.vehicles={n}",
        f"run.samples={SAMPLES}",
        f"run.seed={seed}",
        "faults=[]",
        "chaos=[" + ", ".join(rules) + "]",
    ]
    config = load_config(PAPER, sets)
    outcome = run_inprocess(config, tmp_path / "run", log=lambda s: None, figures=False)
    replay = "fleet run configs/paper.yaml " + " ".join(f"--set '{s}'" for s in sets)
    scenario = Scenario("network", expect_substitutions=0, error_m=1.5)
    problems = check_invariants(tmp_path / "run", outcome.summary, scenario)
    events = [json.loads(line) for line in (tmp_path / "run" / "events.jsonl").open()]
    stepped_down = [e for e in events if e.get("event") == "comm_fault"]
    assert (problems, stepped_down[:3]) == ([], []), replay
    assert outcome.summary["min_separation"] >= 1.0, replay
