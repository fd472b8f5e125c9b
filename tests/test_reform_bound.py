"""The joint-plan bound on a re-formation (``fleet bench reform``): the plan it finds is
checked here on its own, with the kinematics, the bounds and the record, not taken on
the solver's word. Skipped where the optional bench extra is missing."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from fleet_agents.config import load_config
from fleet_agents.control.kinematics import relative_displacement, vehicle_step
from fleet_agents.errors import ArgumentError
from orchestrator.cli import main
from orchestrator.inprocess import run_inprocess

pytest.importorskip("casadi", reason="the bench extra (casadi) is not installed")

from orchestrator.bench.reform_bound import reform_bound

PAPER = Path(__file__).resolve().parents[1] / "configs" / "paper.yaml"
START = 90  # V2 failed at 75, detected at 83: V4 and V5 are on their way to new slots


@pytest.fixture(scope="module")
def paper(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("reform") / "run"
    config = load_config(PAPER, ["run.engine=inprocess", "run.samples=110"])
    run_inprocess(config, out, log=lambda s: None, figures=False)
    return out


def _rows(folder: Path) -> dict[tuple[int, int], dict[str, str]]:
    import csv

    with (folder / "telemetry.csv").open(newline="") as f:
        return {(int(r["sample"]), int(r["vehicle"])): r for r in csv.DictReader(f)}


def _pose(r: dict[str, str]) -> np.ndarray:
    return np.array([float(r["x"]), float(r["y"]), float(r["theta"])])


def test_the_plan_found_puts_the_movers_in_their_slots_within_the_bounds(paper: Path) -> None:
    """Flown from the recorded states with the kinematics (2), the plan keeps the
    bounds (1a) and rates (1b), 1 m from each other and from everyone else in the
    plane, and is in both slots at ``bound``, which is not after the controller."""
    out = reform_bound(paper, START, [4, 5], starts=3)
    summary = json.loads((paper / "summary.json").read_text())
    assert out.recorded == summary["substitutions"][0]["k_reformed"]
    assert out.bound is not None
    assert out.recorded is not None
    assert START < out.bound <= out.recorded
    rows = _rows(paper)
    limits = load_config(paper / "config.yaml").controller.settings().limits
    poses = {v: [_pose(rows[(START, v)])] for v in (4, 5)}
    for v in (4, 5):
        u_prev = np.array([float(rows[(START - 1, v)][c]) for c in ("v", "s", "w")])
        plan = out.plan[v]
        assert plan.shape == (out.bound - START, 3)
        assert limits.violation(plan, u_prev) <= 1e-6
        for u in plan:
            poses[v].append(vehicle_step(poses[v][-1], u))
    for i in range(1, out.bound - START + 1):
        k = START + i
        a, b = poses[4][i], poses[5][i]
        assert math.hypot(*(a[:2] - b[:2])) >= 1.0 - 1e-6, k
        others = [o for (kk, o), r in rows.items() if kk == k and o not in (4, 5)]
        others = [o for o in others if int(rows[(k, o)]["slot"]) > 0]
        assert sorted(others) == [1, 3]  # V2 escaped at 83
        for o in others:
            for mine in (a, b):
                there = _pose(rows[(k, o)])
                assert math.hypot(*(mine[:2] - there[:2])) >= 1.0 - 1e-6, (k, o)
    end = out.bound
    leaders = {4: _pose(rows[(end, 1)]), 5: poses[4][-1]}
    assert out.leaders == (1, 4)
    for v in (4, 5):
        target = np.array([float(rows[(START, v)][c]) for c in ("target_x", "target_y")])
        d = relative_displacement(leaders[v], poses[v][-1])
        assert math.hypot(*(d[:2] - target)) < out.error_m, v


def test_the_record_is_flown_as_the_plan_assumes(paper: Path) -> None:
    """The row at sample k has the pose at k and the input applied from it: the pose at
    k+1 is the kinematics (2) of the two, for a vehicle without a fault."""
    rows = _rows(paper)
    for k in range(START, START + 10):
        for v in (1, 3, 4, 5):
            u = np.array([float(rows[(k, v)][c]) for c in ("v", "s", "w")])
            step = vehicle_step(_pose(rows[(k, v)]), u)
            assert np.allclose(step, _pose(rows[(k + 1, v)]), atol=1e-6), (k, v)


def test_a_stopped_vehicle_is_an_obstacle_on_the_path_it_coasted(
    tmp_path: Path,
) -> None:
    """V3 stopped for 2 samples from 91 (too short to be held faulty) has no rows then,
    while its glider coasts on its last input: that path is rebuilt with the kinematics
    (checked against where V3 reappears), is an obstacle, and the plan keeps clear of
    it."""
    out_dir = tmp_path / "run"
    faults = (
        "faults=[{vehicle: 2, at_sample: 75, kind: actuator, channel: w, mode: bias, "
        "value: 0.06, recoverable: false}, {vehicle: 3, at_sample: 91, kind: stop, "
        "duration: 2}]"
    )
    config = load_config(PAPER, ["run.engine=inprocess", "run.samples=110", faults])
    run_inprocess(config, out_dir, log=lambda s: None, figures=False)
    rows = _rows(out_dir)
    gap = [k for k in range(START, 100) if (k, 3) not in rows]
    assert gap, "V3 was expected to have no rows while stopped"
    out = reform_bound(out_dir, START, [4, 5], starts=3)
    assert out.bound is not None
    assert gap == [91, 92]
    last = gap[0] - 1
    q = _pose(rows[(last, 3)])
    u = np.array([float(rows[(last, 3)][c]) for c in ("v", "s", "w")])
    coasted = {}
    for k in range(last + 1, last + 1 + 30):
        q = vehicle_step(q, u)
        if (k, 3) in rows:
            assert np.allclose(q, _pose(rows[(k, 3)]), atol=1e-6)  # it did coast so
            break
        coasted[k] = q
    from orchestrator.bench.reform_bound import _Record

    rebuilt = _Record(out_dir)
    for k, q in coasted.items():
        there = rebuilt.pose(k, 3)
        assert there is not None
        assert np.allclose(there, q, atol=1e-12)
        assert 3 in rebuilt.in_plane[k]
    poses = {v: _pose(rows[(START, v)]) for v in (4, 5)}
    for i, k in enumerate(range(START + 1, out.bound + 1)):
        for v in (4, 5):
            poses[v] = vehicle_step(poses[v], out.plan[v][i])
            if k in coasted:
                assert math.hypot(*(poses[v][:2] - coasted[k][:2])) >= 1.0 - 1e-6, (k, v)


def test_a_looser_slot_is_reached_no_later(paper: Path) -> None:
    tight = reform_bound(paper, START, [4, 5], starts=3)
    loose = reform_bound(paper, START, [4, 5], starts=3, error_m=1.0)
    assert tight.bound is not None
    assert loose.bound is not None
    assert loose.bound <= tight.bound


def test_bad_requests_are_refused_with_what_was_expected(paper: Path) -> None:
    with pytest.raises(ArgumentError, match=r"vehicle 2: expected a slot at sample 90"):
        reform_bound(paper, START, [2])  # V2 escaped at 83
    with pytest.raises(ArgumentError, match=r"start: expected a sample in 1\.\.108, got 500"):
        reform_bound(paper, 500, [4])
    with pytest.raises(ArgumentError, match="vehicles: expected at least one"):
        reform_bound(paper, START, [])
    with pytest.raises(ArgumentError, match=r"vehicle 5: expected the slot it holds at "):
        reform_bound(paper, 80, [5], error_m=0.01)  # V5 changes slot at the detection, 83
    with pytest.raises(ArgumentError, match=r"separation_m: expected a distance >= 0 m"):
        reform_bound(paper, START, [4], separation_m=-1.0)
    with pytest.raises(ArgumentError, match=r"error_m: expected a distance > 0 m"):
        reform_bound(paper, START, [4], error_m=0.0)


def test_the_command_prints_both_figures(paper: Path, capsys: pytest.CaptureFixture[str]) -> None:
    report = paper.parent / "reform.json"
    code = main(
        [
            "bench",
            "reform",
            str(paper),
            "--from",
            str(START),
            "--vehicles",
            "4,5",
            "--starts",
            "3",
            "--json",
            str(report),
        ]
    )
    assert code == 0
    text = capsys.readouterr().out
    assert "controller (recorded)" in text
    assert "joint plan" in text
    saved = json.loads(report.read_text())
    assert saved["bound"] <= saved["recorded"]
    assert saved["vehicles"] == [4, 5]
