"""What a run says about itself: every departure of a vehicle with its cause, the
formation error by phase, and the printed fault timeline."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pytest

from fleet_agents.config import load_config
from orchestrator.inprocess import run_inprocess
from orchestrator.record import error_split
from orchestrator.report import fault_timeline

ROOT = Path(__file__).resolve().parent.parent
PAPER = ROOT / "configs" / "paper.yaml"


def _summary(tmp_path: Path, *sets: str) -> dict[str, Any]:
    config = load_config(PAPER, [*sets, "run.engine=inprocess"])
    return run_inprocess(config, tmp_path / "run", log=lambda _t: None, figures=False).summary


def _brief(summary: dict[str, Any]) -> list[tuple[Any, ...]]:
    return [(s["faulty"], s["kind"], s["k_fault"]) for s in summary["substitutions"]]


def test_a_vehicle_that_leaves_twice_has_two_entries_each_with_its_own_cause(
    tmp_path: Path,
) -> None:
    summary = _summary(
        tmp_path,
        "faults=[{vehicle: 3, at_sample: 30, kind: modem, duration: 15, recoverable: true},"
        " {vehicle: 3, at_sample: 100, kind: kill}]",
    )
    first, second = summary["substitutions"]
    assert (first["kind"], first["k_fault"]) == ("modem dead", 30)
    assert first["recovered"] is not None
    assert (second["kind"], second["k_fault"]) == ("kill", 100)
    assert second["k_detected"] > first["recovered"]
    assert 0 <= second["detection_delay"] <= 7
    assert summary["reformed_sample"] == second["k_reformed"]
    text = "\n".join(fault_timeline(summary))
    assert text.count("V3: ") == 2


def test_a_fault_injected_after_a_detection_is_not_its_cause(tmp_path: Path) -> None:
    """V2 cut off by a partition (20-40 s) is held out at 24: nothing was injected by
    then. Its actuator fault at 75 is the cause of its second departure only."""
    summary = _summary(
        tmp_path, "chaos=[{kind: partition, groups: [[2], [1, 3, 4, 5]], start_s: 20, end_s: 40}]"
    )
    (v1, kind1, k1), (v2, kind2, k2) = _brief(summary)
    assert (v1, kind1, k1) == (2, None, None)
    assert (v2, kind2, k2) == (2, "actuator w bias", 75)
    assert summary["first_fault_sample"] == summary["substitutions"][0]["k_detected"]
    assert all(
        s["detection_delay"] is None or s["detection_delay"] >= 0 for s in summary["substitutions"]
    )


def test_a_fault_after_the_end_never_fired_and_no_fault_means_one_phase(tmp_path: Path) -> None:
    summary = _summary(tmp_path, "run.samples=60")  # the paper's fault is at 75
    assert summary["substitutions"] == []
    assert summary["first_fault_sample"] is None
    assert summary["formation_rms_before_fault"] == pytest.approx(summary["formation_rms_error"])
    assert summary["formation_rms_reforming"] is None
    assert summary["formation_rms_after_reform"] is None
    assert fault_timeline(summary) == []


def test_error_split_cuts_at_the_first_fault_and_the_last_re_formation() -> None:
    errors = {(k, 1): float(k) for k in range(10)}
    subs = [{"k_fault": None, "k_detected": 4, "k_reformed": 7}]
    split = error_split(errors, 2, subs, [(1, 5, "kill")])
    assert split["first_fault_sample"] == 4
    assert split["reformed_sample"] == 7
    assert split["formation_rms_before_fault"] == pytest.approx(((4 + 9) / 2) ** 0.5)
    assert split["formation_rms_reforming"] == pytest.approx(((16 + 25 + 36) / 3) ** 0.5)
    assert split["formation_rms_after_reform"] == pytest.approx(((49 + 64 + 81) / 3) ** 0.5)
    never = error_split(errors, 2, [{"k_fault": 3, "k_detected": 4, "k_reformed": None}], [])
    assert never["reformed_sample"] is None
    assert never["formation_rms_after_reform"] is None
    assert never["formation_rms_reforming"] == pytest.approx(
        (sum(k * k for k in range(3, 10)) / 7) ** 0.5
    )
