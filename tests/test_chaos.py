"""Chaos scenarios on real processes over Zenoh: the fleet survives faults.

These are the scenarios that need the process shell itself: real SIGKILL, SIGSTOP and
SIGCONT, bytes forged and replayed on the Zenoh network, the paper's run end to end.
The communication scenarios (link blackouts, partitions, burst loss) and their breadth
over vehicles and seeds run on the in-process engine (``test_inprocess_faults.py``),
which ``test_engines.py`` proves byte-identical to this one.

Every scenario checks invariants from the run record (never from logs alone):

- no survivor follows a vehicle it holds faulty, nor a dead vehicle for more than p + 2
  samples (p of silence, one to hear the claim, one to act on it);
- all survivors agree on one hierarchy at the end;
- the formation error of the survivors returns under a threshold after reconfiguration;
- no agent dies of an unhandled exception (only the ones the scenario kills die);
- telemetry has every live vehicle at every sample.
"""

from __future__ import annotations

import csv
import json
import os
import signal
from pathlib import Path

import pytest

from fleet_agents.comm.bus import FleetKeys
from fleet_agents.comm.zenoh_bus import ZenohBus
from fleet_agents.wire.codec import Codec
from fleet_agents.wire.messages import AcousticEnvelope
from orchestrator.chaos import (
    Scenario,
    check_invariants,
    read_telemetry,
    removed_of,
    run_scenario,
    signal_vehicle,
    standard_scenarios,
)

pytestmark = pytest.mark.chaos
ROOT = Path(__file__).parent.parent
P = 5


def test_the_standard_scenarios_are_eighteen_with_unique_names() -> None:
    names = [s.name for s in standard_scenarios()]
    assert len(names) == 18
    assert len(set(names)) == 18


def _run(
    tmp_path: Path,
    sets: list[str],
    actions: list,
    *,
    dead: set[int] = frozenset(),
    gaps: set[int] = frozenset(),
    error_m: float = 1.0,
) -> tuple[Path, dict, str]:
    scenario = Scenario(
        "test", sets=sets, actions=actions, dead=set(dead), gaps=set(gaps), error_m=error_m
    )
    summary, out = run_scenario(scenario, tmp_path / "run", cwd=ROOT)
    problems = check_invariants(tmp_path / "run", summary, scenario)
    assert problems == [], problems
    return tmp_path / "run", summary, out


_signal = signal_vehicle
_telemetry = read_telemetry
_removed = removed_of


def test_kill_a_follower(tmp_path: Path) -> None:
    _run_dir, s, _ = _run(tmp_path, [], [(20, _signal(5, signal.SIGKILL))], dead={5})
    (sub,) = s["substitutions"]
    assert sub["faulty"] == 5
    assert sub["substitute"] is None  # a leaf: nobody moves up
    assert sub["k_agreed"] is not None
    assert sub["k_reformed"] is not None


def test_kill_the_formation_leader(tmp_path: Path) -> None:
    run_dir, s, _ = _run(tmp_path, [], [(20, _signal(1, signal.SIGKILL))], dead={1})
    rows = _telemetry(run_dir)
    (sub,) = s["substitutions"]
    assert (sub["faulty"], sub["substitute"]) == (1, 2)  # rule (i) ties, rule (ii): V2
    assert {int(r["slot"]) for r in rows if r["vehicle"] == "2" and int(r["sample"]) > 40} == {1}
    assert sub["k_detected"] - sub["k_fault"] <= P + 2


def test_stop_a_vehicle_then_continue_it(tmp_path: Path) -> None:
    """SIGSTOP V3 for more than p samples (the config's stop fault: the orchestrator
    stops and continues the process at sample boundaries and names it in the ticks of
    its stop): substituted; after SIGCONT re-admitted, and the original shape is restored
    (within the 70 samples after the stop: the bench measured up to 43 samples from
    detection to the shape, at the speed bound)."""
    run_dir, s, _ = _run(
        tmp_path,
        ["run.samples=110", "faults=[{vehicle: 3, at_sample: 20, kind: stop, duration: 20}]"],
        [],
        gaps={3},
    )
    rows = _telemetry(run_dir)
    (sub,) = s["substitutions"]
    assert sub["faulty"] == 3
    assert sub["recovered"] is not None
    final = [r for r in rows if int(r["sample"]) == max(int(x["sample"]) for x in rows)]
    assert {int(r["vehicle"]): int(r["slot"]) for r in final} == {1: 1, 2: 2, 3: 3, 4: 4, 5: 5}


def test_corrupted_forged_replayed_packets_are_rejected_and_counted(tmp_path: Path) -> None:
    chaos = (
        "chaos=[{kind: corrupt, start_s: 10, end_s: 60, probability: 0.2, mode: any},"
        " {kind: duplicate, start_s: 10, end_s: 60, probability: 0.5}]"
    )
    forged_sent = {"small": 0, "oversized": 0}

    def inject(status: dict) -> None:
        keys = FleetKeys(status["run_id"])
        bus = ZenohBus([status["endpoint"]])
        stranger = Codec(b"not-this-fleets-key-000", horizon=5)
        key = keys.acoustic_from(0, 0, 4)
        try:
            for i in range(200):
                env = AcousticEnvelope(
                    sender=4,
                    seq=10_000 + i,
                    time_s=30.0 + i * 0.01,
                    position=(0.0, 0.0),
                    frame=b"\x21" + bytes(31),
                )
                # on the key of cell (0, 0), which every modem of the paper fleet (within
                # 2 km of the origin) listens to
                bus.publish(key, stranger.encode(env))  # forged tag
                bus.publish(key, os.urandom(64))  # garbage
                bus.publish(key, b"\xe1" + bytes(70_000))  # oversized
                forged_sent["small"] += 2
                forged_sent["oversized"] += 1
        finally:
            bus.close()

    run_dir, s, _ = _run(tmp_path, [chaos], [(25, inject)], error_m=1.5)
    assert s["substitutions"] == []
    outcomes: dict[str, int] = {}
    with (run_dir / "channel.csv").open() as fh:
        for row in csv.DictReader(fh):
            outcomes[row["outcome"]] = outcomes.get(row["outcome"], 0) + 1
    assert outcomes.get("replay", 0) > 50  # duplicates rejected as replays
    assert sum(v for k, v in outcomes.items() if k.startswith("rejected:")) > 50  # corrupted
    # forged envelopes never reach the channel: each agent counted them
    for log in sorted((run_dir / "logs").glob("agent-*.log")):
        stats_line = [ln for ln in log.read_text().splitlines() if ln.startswith('{"shim_stats"')]
        assert stats_line, log
        stats = json.loads(stats_line[-1])["shim_stats"]
        small = sum(
            v
            for k, v in stats.items()
            if k.startswith("envelope_rejected:") and k != "envelope_rejected:oversized"
        )
        if log.name != "agent-4.log":
            # every forged or garbage packet reached the agent and was rejected and counted
            assert small == forged_sent["small"], (log.name, stats)
            # 70 kB payloads: Zenoh's router forwards only part of a burst of them (seen:
            # 54-200 of 200); every one that arrives is rejected and counted
            assert 1 <= stats.get("envelope_rejected:oversized", 0) <= forged_sent["oversized"]


def test_two_faults_in_a_row_the_leader_then_its_substitute(tmp_path: Path) -> None:
    run_dir, s, _ = _run(
        tmp_path,
        ["run.samples=130"],
        [(20, _signal(1, signal.SIGKILL)), (40, _signal(2, signal.SIGKILL))],
        dead={1, 2},
    )
    rows = _telemetry(run_dir)
    subs = {x["faulty"]: x for x in s["substitutions"]}
    assert subs[1]["substitute"] == 2
    assert set(subs) == {1, 2}
    final = [r for r in rows if int(r["sample"]) == max(int(x["sample"]) for x in rows)]
    assert sorted(int(r["slot"]) for r in final) == [1, 2, 3]


def test_the_paper_scenario_v2_fails_at_75_and_v4_takes_its_slot(tmp_path: Path) -> None:
    """configs/paper.yaml as it is: an unrecoverable actuator fault on V2 at sample 75."""
    from fleet_agents.config import load_config
    from orchestrator.launch import run_fleet

    config = load_config(ROOT / "configs" / "paper.yaml")
    outcome = run_fleet(config, tmp_path / "run", log=lambda _t: None)
    s = outcome.summary
    (sub,) = s["substitutions"]
    assert (sub["faulty"], sub["substitute"], sub["k_fault"]) == (2, 4, 75)
    assert sub["k_detected"] - sub["k_fault"] <= FdiSettings_window() + 5 + 2
    assert sub["k_reformed"] is not None
    rows = _telemetry(tmp_path / "run")
    v2 = [r for r in rows if r["vehicle"] == "2"]
    assert any(r["fault"] == "1" for r in v2)  # FDI: actuator fault isolated
    assert v2[-1]["fault"] == "4"  # then it escaped
    v4_slots = {int(r["slot"]) for r in rows if r["vehicle"] == "4" and int(r["sample"]) > 100}
    assert v4_slots == {2}
    events = (tmp_path / "run" / "events.jsonl").read_text()
    assert "fdi_actuator_fault" in events
    assert '"event": "gone"' in events
    assert '"event": "reformed"' in events
    assert s["constraint_violations"] == 0


def FdiSettings_window() -> int:
    from fleet_agents.health.fdi import FdiSettings

    return FdiSettings().window


def test_realtime_stop_and_resume_claims_nothing_from_the_gap(tmp_path: Path) -> None:
    """Real time (10 samples a second): V3 SIGSTOPped for about 2 s, then continued. It
    catches up to the wall-clock sample, restarts its view and, listening a full window,
    claims nobody faulty; nobody else ever holds more than the stopped vehicle out."""
    sets = ["run.clock=realtime", "run.time_scale=10", "run.samples=100"]
    run_dir, _s, _ = _run(
        tmp_path,
        sets,
        [(20, _signal(3, signal.SIGSTOP)), (40, _signal(3, signal.SIGCONT))],
        gaps={3},
        error_m=1.5,
    )
    rows = _telemetry(run_dir)
    mine = sorted((int(r["sample"]), r) for r in rows if r["vehicle"] == "3")
    gap = next(i for i in range(1, len(mine)) if mine[i][0] - mine[i - 1][0] > 1)
    resumed = mine[gap][0]
    assert resumed - mine[gap - 1][0] > P  # it really was stopped for more than p
    for k, r in mine[gap : gap + P]:
        assert _removed(r) == set(), (k, r["removed"])  # no verdict from its own gap
    for r in rows:
        if r["vehicle"] != "3":
            assert _removed(r) <= {3}, (r["sample"], r["vehicle"], r["removed"])
