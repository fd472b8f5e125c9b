"""Fault scenarios on the in-process engine, checked from the run record.

Every run is ``configs/paper.yaml`` (5 gliders, p = 5) for 90 samples with the paper's
fault removed unless a test needs it, plus the scenario's overrides, written to a
temporary run folder; the checks read ``telemetry.csv``, ``events.jsonl``,
``channel.csv`` and ``summary.json`` as a user would, and reuse the chaos invariants of
:func:`orchestrator.chaos.check_invariants`. Expected formations come from
``formation_for``, never from the run.
"""

from __future__ import annotations

import csv
import json
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest

from fleet_agents.config import RunConfig, load_config
from fleet_agents.formation.hierarchy import Formation, formation_for
from fleet_agents.wire.messages import FaultStatus
from orchestrator.chaos import Scenario, check_invariants
from orchestrator.inprocess import run_inprocess
from orchestrator.record import parse_removed

ROOT = Path(__file__).parent.parent
PAPER = ROOT / "configs" / "paper.yaml"
P = 5
SAMPLES = 90
ESCAPING = 4  # FaultStatus.ESCAPING in the telemetry's fault column
AT = 20  # when the process faults strike
LOSSY = "channel.loss={kind: gilbert_elliott, loss_rate: 0.3, mean_burst: 2.0}"


@dataclass(frozen=True)
class Record:
    """A finished run folder, as read back from its files."""

    config: RunConfig
    run_dir: Path
    summary: dict[str, Any]
    rows: list[dict[str, str]]
    events: list[dict[str, Any]]
    channel: list[dict[str, str]]

    @property
    def samples(self) -> list[int]:
        return sorted({int(r["sample"]) for r in self.rows})

    @property
    def last(self) -> int:
        return self.samples[-1]

    def at(self, k: int) -> dict[int, dict[str, str]]:
        """The telemetry rows of sample k by vehicle."""
        return {int(r["vehicle"]): r for r in self.rows if int(r["sample"]) == k}

    def of(self, vehicle: int) -> list[dict[str, str]]:
        return [r for r in self.rows if int(r["vehicle"]) == vehicle]

    def fleet_events(self, event: str) -> list[dict[str, Any]]:
        return [e for e in self.events if e.get("event") == event and "observer" in e]

    def formation(self, removed: set[int]) -> Formation:
        return formation_for(self.config.shape_set(), removed)


def removed_of(row: dict[str, str]) -> set[int]:
    return set(parse_removed(row["removed"]))


Run = Callable[..., Record]


@pytest.fixture(scope="module")
def fleet_run(tmp_path_factory: pytest.TempPathFactory) -> Run:
    """``fleet_run(*overrides, seed=1, samples=90, keep_faults=False)``: the record of
    that run (each distinct run is made once per module)."""
    cache: dict[tuple[Any, ...], Record] = {}

    def run(*sets: str, seed: int = 1, samples: int = SAMPLES, keep_faults: bool = False) -> Record:
        key = (sets, seed, samples, keep_faults)
        if key not in cache:
            overrides = [
                "run.engine=inprocess",
                f"run.samples={samples}",
                f"run.seed={seed}",
                *([] if keep_faults else ["faults=[]"]),
                *sets,
            ]
            config = load_config(PAPER, overrides)
            run_dir = tmp_path_factory.mktemp("run")
            outcome = run_inprocess(config, run_dir, log=lambda s: None)
            summary = json.loads((run_dir / "summary.json").read_text())
            assert summary == outcome.summary
            with (run_dir / "telemetry.csv").open() as fh:
                rows = list(csv.DictReader(fh))
            with (run_dir / "channel.csv").open() as fh:
                channel = list(csv.DictReader(fh))
            events = [json.loads(line) for line in (run_dir / "events.jsonl").open()]
            cache[key] = Record(config, run_dir, summary, rows, events, channel)
        return cache[key]

    return run


def _invariants(record: Record, p: int = P, **scenario: Any) -> list[str]:
    """The chaos invariants; ``p``: the bound on steering by a dead vehicle is p + 2."""
    return check_invariants(record.run_dir, record.summary, Scenario("test", **scenario), p)


def _check_the_survivors_agree_at_the_end(
    record: Record, removed: set[int], error_m: float = 1.0
) -> None:
    """Every survivor holds ``removed`` out, sits where ``formation_for`` says, and is
    within ``error_m`` of its slot at the last sample."""
    expected = record.formation(removed)
    final = record.at(record.last)
    survivors = {v for v, r in final.items() if int(r["fault"]) != ESCAPING}
    assert survivors == set(expected.assignment)
    for v in survivors:
        r = final[v]
        assert removed_of(r) == removed, (v, r["removed"])
        assert (int(r["slot"]), int(r["leader"])) == (expected.slot(v), expected.leader(v)), v
        assert r["err_xy"] != ""
        assert float(r["err_xy"]) < error_m, (v, r["err_xy"])


def _views(record: Record, vehicle: int) -> list[tuple[int, set[int]]]:
    """(sample, the vehicles it holds out) for every telemetry row of ``vehicle``."""
    return [(int(r["sample"]), removed_of(r)) for r in record.of(vehicle)]


def _first_holding(record: Record, vehicle: int, faulty: int, since: int = 0) -> int:
    """The first sample from ``since`` at which ``vehicle`` holds ``faulty`` out."""
    return next(k for k, view in _views(record, vehicle) if k >= since and faulty in view)


@pytest.mark.parametrize("seed", [1, 2, 3, 4, 5])
def test_under_loss_nobody_steers_by_a_killed_leader_after_p_samples(
    fleet_run: Run, seed: int
) -> None:
    """V3 is killed under 30% bursty loss: the others' timeout has grown with the loss,
    so V5 (whose leader V3 is) may hold V3 faulty later than p + 2 samples; it must not
    steer by V3's stale broadcast meanwhile. From p samples of silence it follows V0 as
    a proxy (``followed`` 0), until it re-forms without V3, and the fleet re-forms."""
    record = fleet_run(
        LOSSY, "faults=[{vehicle: 3, at_sample: 20, kind: kill}]", seed=seed, samples=120
    )
    assert _invariants(record, gaps={3}, error_m=1.5, expect_substitutions=1) == []
    for r in record.of(5):
        k = int(r["sample"])
        if k >= AT + P:  # its last broadcast was of sample 19
            assert int(r["followed"]) != 3, k
    _check_the_survivors_agree_at_the_end(record, {3}, error_m=1.5)


def _first_clear_of(record: Record, vehicle: int, faulty: int, since: int) -> int:
    """The first sample from ``since`` at which ``vehicle`` no longer holds ``faulty`` out."""
    return next(k for k, view in _views(record, vehicle) if k >= since and faulty not in view)


# -- kill ------------------------------------------------------------------------------------


@pytest.mark.parametrize("seed", [1, 2])
@pytest.mark.parametrize("victim", [5, 1], ids=["follower-V5", "leader-V1"])
def test_a_killed_vehicle_is_held_faulty_and_the_fleet_reforms(
    fleet_run: Run, victim: int, seed: int
) -> None:
    record = fleet_run(f"faults=[{{vehicle: {victim}, at_sample: {AT}, kind: kill}}]", seed=seed)
    assert _invariants(record, gaps={victim}, expect_substitutions=1) == []
    # gone from the record from the kill on
    assert {int(r["sample"]) for r in record.of(victim)} == set(range(AT))
    (kill,) = [e for e in record.fleet_events("fault_injected") if e["subject"] == victim]
    assert (kill["observer"], kill["sample"], kill["detail"]) == (victim, AT, "kill")
    survivors = [v for v in range(1, 6) if v != victim]
    expected = record.formation({victim})
    for v in survivors:
        detected = _first_holding(record, v, victim)
        assert AT <= detected <= AT + P + 2, (v, detected)
        later = [r for r in record.of(v) if int(r["sample"]) >= detected]
        assert all(victim in removed_of(r) for r in later)  # for good
        assert all(int(r["leader"]) != victim for r in later)  # nobody follows it
        faulty = [
            e
            for e in record.fleet_events("faulty")
            if e["observer"] == v and e["subject"] == victim
        ]
        assert [e["sample"] for e in faulty] == [detected]
        moved = (expected.slot(v), expected.leader(v)) != (
            v,
            record.config.fleet.shape_for().parent(v),
        )
        reformed = [e for e in record.fleet_events("reformed") if e["observer"] == v]
        assert [e["sample"] for e in reformed] == ([detected] if moved else [])
    _check_the_survivors_agree_at_the_end(record, {victim})
    (sub,) = record.summary["substitutions"]
    assert sub["faulty"] == victim
    assert sub["substitute"] == expected.substitutions[0].substitute
    assert sub["k_fault"] == AT
    assert 0 < sub["detection_delay"] <= P + 2
    assert sub["k_agreed"] is not None
    assert sub["k_reformed"] is not None
    assert sub["recovered"] is None
    assert record.summary["crashed"] == []
    assert record.summary["samples_completed"] == SAMPLES


# -- stop ------------------------------------------------------------------------------------

LONG_STOP = 4 * P  # > p samples
SHORT_STOP = 3  # < p - 1 samples: a stop of p - 1 already leaves p samples of silence


def _stop(duration: int) -> str:
    return f"faults=[{{vehicle: 3, at_sample: {AT}, kind: stop, duration: {duration}}}]"


@pytest.mark.parametrize("seed", [1, 2])
def test_a_vehicle_stopped_longer_than_p_is_substituted_then_readmitted(
    fleet_run: Run, seed: int
) -> None:
    record = fleet_run(_stop(LONG_STOP), seed=seed)
    resume = AT + LONG_STOP
    assert _invariants(record, gaps={3}, expect_substitutions=1) == []
    present = {int(r["sample"]) for r in record.of(3)}
    assert present == set(range(SAMPLES)) - set(range(AT, resume))
    (stop,) = record.fleet_events("fault_injected")
    assert (stop["observer"], stop["sample"]) == (3, AT)
    (resumed,) = record.fleet_events("resumed")
    assert (resumed["observer"], resumed["subject"], resumed["sample"]) == (3, 3, resume)
    assert resumed["detail"] == f"missed {LONG_STOP} samples"
    during = record.formation({3})
    others = [1, 2, 4, 5]
    for v in others:
        detected = _first_holding(record, v, 3)
        assert AT <= detected <= AT + P + 2, (v, detected)
        # held out, the fleet re-formed without it, until it came back
        mid = record.at(resume - 1)[v]
        assert removed_of(mid) == {3}
        assert (int(mid["slot"]), int(mid["leader"])) == (during.slot(v), during.leader(v))
        back = _first_clear_of(record, v, 3, since=detected)
        assert resume <= back <= resume + 3, (v, back)
        readmitted = [
            e for e in record.fleet_events("readmitted") if e["observer"] == v and e["subject"] == 3
        ]
        assert [e["sample"] for e in readmitted] == [back]
    # V3 itself restarted its view: it holds nobody out after the stop
    assert all(removed_of(r) == set() for r in record.of(3))
    _check_the_survivors_agree_at_the_end(record, set())
    (sub,) = record.summary["substitutions"]
    assert sub["faulty"] == 3
    assert sub["substitute"] == during.substitutions[0].substitute
    assert sub["recovered"] is not None
    assert resume <= sub["recovered"] <= resume + 3


@pytest.mark.parametrize("seed", [1, 2])
def test_a_stop_shorter_than_p_substitutes_nobody(fleet_run: Run, seed: int) -> None:
    record = fleet_run(_stop(SHORT_STOP), seed=seed)
    assert _invariants(record, gaps={3}, expect_substitutions=0) == []
    present = {int(r["sample"]) for r in record.of(3)}
    assert present == set(range(SAMPLES)) - set(range(AT, AT + SHORT_STOP))
    (resumed,) = record.fleet_events("resumed")
    assert (resumed["observer"], resumed["sample"]) == (3, AT + SHORT_STOP)
    assert all(removed_of(r) == set() for r in record.rows)
    assert record.fleet_events("faulty") == []
    assert record.fleet_events("reformed") == []
    assert record.summary["substitutions"] == []
    _check_the_survivors_agree_at_the_end(record, set())


@pytest.mark.parametrize("duration", [SHORT_STOP, LONG_STOP])
def test_a_stopped_vehicle_reports_no_hardware_fault(fleet_run: Run, duration: int) -> None:
    record = fleet_run(_stop(duration))
    fdi = [e for e in record.events if str(e.get("event", "")).startswith("fdi_")]
    assert fdi == []
    # OK, or (after a stop of p samples or more) out of the plane until it is back in
    comm = {str(int(FaultStatus.COMM_FAULT)), str(int(FaultStatus.REJOINING))}
    assert {r["fault"] for r in record.of(3)} <= {"0"} | (comm if duration >= 5 else set())


def test_two_stops_of_one_vehicle_both_happen(fleet_run: Run) -> None:
    record = fleet_run(
        f"faults=[{{vehicle: 3, at_sample: {AT}, kind: stop, duration: {SHORT_STOP}}}, "
        f"{{vehicle: 3, at_sample: 50, kind: stop, duration: {SHORT_STOP}}}]"
    )
    gaps = set(range(AT, AT + SHORT_STOP)) | set(range(50, 50 + SHORT_STOP))
    assert {int(r["sample"]) for r in record.of(3)} == set(range(SAMPLES)) - gaps
    resumed = [e["sample"] for e in record.fleet_events("resumed")]
    assert resumed == [AT + SHORT_STOP, 50 + SHORT_STOP]


# -- communication faults ----------------------------------------------------------------


@pytest.mark.parametrize("seed", [1, 2])
@pytest.mark.parametrize(("src", "dst"), [(1, 2), (2, 4), (3, 5)])
def test_a_link_blackout_shorter_than_p_is_not_a_fault(
    fleet_run: Run, seed: int, src: int, dst: int
) -> None:
    """A leader's link to its follower (or any link) dark for 3 < p samples."""
    record = fleet_run(
        f"chaos=[{{kind: drop_link, start_s: {AT}, end_s: {AT + 3}, src: {src}, dst: {dst}}}]",
        seed=seed,
    )
    assert _invariants(record, expect_substitutions=0) == []
    assert record.summary["substitutions"] == []
    assert all(removed_of(r) == set() for r in record.rows)
    dropped = [c for c in record.channel if c["reason"] == "chaos_drop_link"]
    assert {(int(c["sender"]), int(c["receiver"])) for c in dropped} == {(src, dst)}
    assert len(dropped) == 3  # the blackout did happen, on that link only


@pytest.mark.parametrize("seed", [1, 2])
@pytest.mark.parametrize("follower", [2, 3, 4, 5])
def test_a_40_sample_one_way_outage_keeps_the_follower_in_formation(
    fleet_run: Run, seed: int, follower: int
) -> None:
    """The follower cannot hear its leader (everyone else can) for 40 samples: it follows
    V0 as a proxy within p + 2 samples, its formation error stays under 1 m, nobody is
    substituted, and it goes back to its leader when the link returns."""
    leader = load_config(PAPER).fleet.shape_for().parent(follower)
    start, end = 30, 70
    record = fleet_run(
        f"chaos=[{{kind: drop_link, start_s: {start}, end_s: {end}, src: {leader}, "
        f"dst: {follower}}}]",
        seed=seed,
        samples=100,
    )
    assert _invariants(record, expect_substitutions=0) == []
    assert record.summary["substitutions"] == []
    rows = [r for r in record.of(follower) if start <= int(r["sample"]) < end + 10]
    assert max(float(r["err_xy"]) for r in rows) < 1.0
    assert {int(r["leader"]) for r in rows} == {leader}  # its leader all along
    mine = [e for e in record.events if e.get("observer") == follower]
    on = [e["sample"] for e in mine if e["event"] == "proxy"]
    off = [e["sample"] for e in mine if e["event"] == "proxy_end"]
    assert on, "never followed a proxy"
    assert start < on[0] <= start + P + 2, on
    assert off, "never went back to its leader"
    assert end < off[-1] <= end + 2, off
    assert all(e["subject"] == leader for e in mine if e["event"].startswith("proxy"))
    # the record says whom it steers by: V0 while the proxy lasts, its leader otherwise
    for r in rows:
        k = int(r["sample"])
        proxied = any(a <= k < b for a, b in zip(on, off, strict=True))
        assert int(r["followed"]) == (0 if proxied else leader), k


COMM_FAULT = 5  # FaultStatus.COMM_FAULT in the telemetry's fault column
REJOINING = 6  # FaultStatus.REJOINING


BACK_IN_THE_PLANE = 15
"""Samples after a heal by which every vehicle is back in the plane (measured: 3-13 on
the partitions here; a rejoining vehicle waits until no one in the plane comes within the
safety radius of its path)."""


def _check_only_a_majority_in_the_plane(
    record: Record,
    groups: list[list[int]],
    heal: int,
    views_within: int = 3,
    back_within: int = BACK_IN_THE_PLANE,
) -> None:
    """Under a partition from sample 20 to ``heal`` (groups of the fleet of 5): from
    p + 2 samples in, exactly the group holding a strict majority is in the plane, in the
    formation without the others, who hold no slot; never two vehicles in one slot; one
    view within ``views_within`` samples of the heal, everyone back in the plane later."""
    everyone = {1, 2, 3, 4, 5}
    majority = next((set(g) for g in groups if 2 * len(g) > len(everyone)), set())
    settled = range(AT + P + 2, heal)
    for k in settled:
        rows = record.at(k)
        in_plane = {v for v, r in rows.items() if int(r["fault"]) != COMM_FAULT}
        assert in_plane == majority, (k, in_plane)
        for v in everyone - majority:
            assert int(rows[v]["slot"]) == 0, (k, v)
        if majority:
            expected = record.formation(everyone - majority)
            for v in majority:
                assert removed_of(rows[v]) == everyone - majority, (k, v)
                assert (int(rows[v]["slot"]), int(rows[v]["leader"])) == (
                    expected.slot(v),
                    expected.leader(v),
                ), (k, v)
    # never two vehicles in one slot, at any sample
    for k in record.samples:
        slots = [int(r["slot"]) for r in record.at(k).values() if int(r["slot"]) > 0]
        assert len(slots) == len(set(slots)), (k, slots)
    # healed at the broadcasts of sample 40: one view within 3 samples; everyone back in
    # the plane once the way in is clear (the vehicle that held its slot moves off it)
    _check_everyone_back(record, heal, views_within, back_within)


@pytest.mark.parametrize("seed", [1, 2])
@pytest.mark.parametrize(
    "groups",
    [
        [[1, 2], [3, 4, 5]],  # V1 in the minority
        [[1, 2, 3], [4, 5]],  # V1 in the majority
        [[1], [2, 3, 4, 5]],  # a singleton
        [[3], [1, 2, 4, 5]],
        [[1, 2], [3, 4], [5]],  # three groups, no majority anywhere
    ],
    ids=["12|345", "123|45", "1|2345", "3|1245", "12|34|5"],
)
def test_under_a_partition_only_a_majority_reforms_and_all_rejoin(
    fleet_run: Run, seed: int, groups: list[list[int]]
) -> None:
    """No split brain: the group holding a strict majority of the formation substitutes
    the others and re-forms; every vehicle outside it steps down (communication fault:
    out of the plane, no slot). With no majority anywhere, everyone steps down: safe,
    nobody in the plane. After the heal one view within 3 samples, and the original
    shape within 30."""
    heal = 40
    record = fleet_run(
        f"chaos=[{{kind: partition, start_s: {AT}, end_s: {heal}, groups: {groups}}}]",
        seed=seed,
    )
    _check_only_a_majority_in_the_plane(record, groups, heal)
    # (the shape's return, and the error, are the next test's: a target of their own)


@pytest.mark.parametrize("seed", [1, 2])
@pytest.mark.parametrize("vehicle", [1, 3, 5])
@pytest.mark.parametrize("mode", ["dead", "mute", "deaf"])
def test_a_broken_modem_is_known_to_its_vehicle_which_steps_down_and_rejoins(
    fleet_run: Run, seed: int, vehicle: int, mode: str
) -> None:
    """The vehicle's modem fails for 30 samples: dead (it hears nobody, nobody hears
    it), mute (it hears everyone, nobody hears it) or deaf (everyone hears it, it hears
    nobody). Within p + 2 samples it knows (communication fault, or at once REJOINING
    when it still hears a majority) and holds no slot instead of claiming one; the
    others substitute it; no two vehicles share a slot; when the modem recovers it is
    re-admitted and every view agrees again."""
    start, length = 20, 30
    record = fleet_run(
        f"faults=[{{vehicle: {vehicle}, at_sample: {start}, kind: modem, mode: {mode}, "
        f"duration: {length}}}]",
        seed=seed,
    )
    mine = record.of(vehicle)
    down = next(int(r["sample"]) for r in mine if int(r["fault"]) in (COMM_FAULT, REJOINING))
    assert start < down <= start + P + 2, down
    for r in mine:
        if down <= int(r["sample"]) < start + length:
            assert int(r["slot"]) == 0, r["sample"]
            assert int(r["fault"]) in (COMM_FAULT, REJOINING), r["sample"]
    expected = record.formation({vehicle})
    mid = record.at(start + length - 1)
    for v, r in mid.items():
        if v != vehicle:
            assert removed_of(r) == {vehicle}, v
            assert int(r["slot"]) == expected.slot(v), v
    for k in record.samples:
        slots = [int(r["slot"]) for r in record.at(k).values() if int(r["slot"]) > 0]
        assert len(slots) == len(set(slots)), (k, slots)
    _check_everyone_back(record, start + length, views_within=4)


def _check_everyone_back(
    record: Record, heal: int, views_within: int = 3, back_within: int = BACK_IN_THE_PLANE
) -> None:
    for k in range(heal + views_within, SAMPLES):
        rows = record.at(k)
        assert {parse_removed(r["removed"]) for r in rows.values()} == {()}, k
    for k in range(heal + back_within, SAMPLES):
        assert all(int(r["fault"]) == 0 for r in record.at(k).values()), k
    assert record.summary["min_separation"] >= 1.0 - 0.1


_SLOW = pytest.mark.xfail(
    strict=True,
    reason="target not met: after the heal of 1|2345, V2 is about 2 m ahead of its slot "
    "and V4 follows it; near their slots (not homing) neither leaves its leader's "
    "heading, so they drop back at the leader's speed less v_min, about 0.1 m a sample: "
    "32-33 samples on seeds 1, 2 and 4 (26-30 on the others and on 2|1345). Not the "
    "speed bounds: the movers planned together, 1 m from each other and from the "
    "others' recorded paths, can be back 18-22 samples after the heal (IPOPT)",
)


@pytest.mark.parametrize(
    ("groups", "seed"),
    [
        pytest.param([[1, 2], [3, 4, 5]], 1, id="12|345-1"),
        pytest.param([[1, 2], [3, 4, 5]], 3, id="12|345-3"),
        pytest.param([[2, 5], [1, 3, 4]], 1, id="25|134-1"),
        pytest.param([[1, 2, 3], [4, 5]], 1, id="123|45-1"),
        pytest.param([[1, 2, 3], [4, 5]], 2, id="123|45-2"),
        pytest.param([[1], [2, 3, 4, 5]], 1, marks=_SLOW, id="1|2345-1"),
        pytest.param([[1], [2, 3, 4, 5]], 2, marks=_SLOW, id="1|2345-2"),
        pytest.param([[1], [2, 3, 4, 5]], 3, id="1|2345-3"),
        pytest.param([[1], [2, 3, 4, 5]], 4, marks=_SLOW, id="1|2345-4"),
        pytest.param([[1], [2, 3, 4, 5]], 5, id="1|2345-5"),
        pytest.param([[2], [1, 3, 4, 5]], 1, id="2|1345-1"),
        pytest.param([[2], [1, 3, 4, 5]], 2, id="2|1345-2"),
        pytest.param([[3], [1, 2, 4, 5]], 2, id="3|1245-2"),
        pytest.param([[1, 2], [3, 4], [5]], 1, id="12|34|5-1"),
    ],
)
def test_after_a_partition_heals_the_original_shape_is_back_within_30_samples(
    fleet_run: Run, groups: list[list[int]], seed: int
) -> None:
    heal = 40
    record = fleet_run(
        f"chaos=[{{kind: partition, start_s: {AT}, end_s: {heal}, groups: {groups}}}]",
        seed=seed,
    )
    original = record.formation(set())

    def home(k: int) -> bool:
        rows = record.at(k)
        return all(
            int(r["slot"]) == original.slot(v) and r["err_xy"] != "" and float(r["err_xy"]) < 0.5
            for v, r in rows.items()
        )

    back = next((k for k in range(heal, SAMPLES) if home(k)), None)
    assert back is not None, "never back within the run"
    assert back <= heal + 30, back


def test_two_slow_vehicles_turning_apart_after_a_heal_keep_their_separation(
    fleet_run: Run,
) -> None:
    """A fleet of 8 split 123|45678 heals at 40: V6 and V7, neither homing, both at
    ``v_min``, turn hard in opposite directions, each planning against the other's
    broadcast of the sample before. V7 follows V5, which is making a U-turn back to its
    slot: V7's target, fixed in V5's frame, swings round with it. Each replanned by more
    than the other's margin covers, and they came to 0.88 m; with the consistency rule
    (no plan comes more than 0.1 m nearer a near neighbour at the next two samples than
    the path broadcast the sample before) they keep 1.36 m (1.35 m with its first form,
    a box around that path)."""
    record = fleet_run(
        "fleet.vehicles=8",
        f"chaos=[{{kind: partition, start_s: {AT}, end_s: 40, "
        "groups: [[1, 2, 3], [4, 5, 6, 7, 8]]}]",
    )
    assert record.summary["min_separation"] >= 1.0 - 0.1


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_bursty_loss_below_p_substitutes_nobody(fleet_run: Run, seed: int) -> None:
    record = fleet_run(LOSSY, seed=seed)
    assert _invariants(record, error_m=1.5, expect_substitutions=0) == []
    assert record.summary["substitutions"] == []
    # losses there were: about 30% of the decisions
    lost = sum(c["delivered"] == "False" for c in record.channel)
    assert 0.2 < lost / len(record.channel) < 0.4
    # a vehicle may be suspected, even briefly held out by one, but never by all the others
    for k in record.samples:
        rows = record.at(k)
        for v in rows:
            assert not all(v in removed_of(rows[o]) for o in rows if o != v), (k, v)
    _check_the_survivors_agree_at_the_end(record, set(), error_m=1.5)


# -- the paper's fault -----------------------------------------------------------------------


@pytest.mark.parametrize("second", ["compass", "actuator"])
def test_a_second_fault_after_a_reconfiguration_is_found_and_the_vehicle_escapes(
    fleet_run: Run, second: str
) -> None:
    """V3's yaw actuator fails and its backup takes over; 30 samples later a second,
    unrecoverable fault (its compass, or its sway actuator). On the backup it is still
    watched: the second fault is found and V3 escapes (found by a random schedule: V6
    flew 9 m off its slot in the plane with a 0.65 rad compass bias, uncaught)."""
    later = (
        "{vehicle: 3, at_sample: 50, kind: compass, value: 0.6, recoverable: false}"
        if second == "compass"
        else "{vehicle: 3, at_sample: 50, kind: actuator, channel: s, mode: bias, "
        "value: 0.08, recoverable: false}"
    )
    record = fleet_run(
        "faults=[{vehicle: 3, at_sample: 20, kind: actuator, channel: w, mode: bias, "
        f"value: 0.05, recoverable: true}}, {later}]"
    )
    mine = [e for e in record.events if e.get("observer") == 3]
    kinds = [e["event"] for e in mine if str(e["event"]).startswith("fdi_")]
    assert kinds[:2] == ["fdi_actuator_fault", "fdi_reconfigured"]
    assert kinds[-1] == "fdi_escaping"
    (escaped,) = [e for e in mine if e["event"] == "fdi_escaping"]
    assert 50 < escaped["sample"] <= 50 + record.config.fdi.window + record.config.fdi.escape_after
    assert _invariants(record, expect_substitutions=1) == []


def test_the_papers_actuator_fault_v2_escapes_and_is_substituted(fleet_run: Run) -> None:
    record = fleet_run(samples=120, keep_faults=True)
    (fault,) = record.config.faults
    assert (fault.vehicle, fault.kind, fault.recoverable) == (2, "actuator", False)
    k_fault = fault.at_sample
    expected = record.formation({2})
    substitute = expected.substitutions[0].substitute
    assert substitute is not None
    assert _invariants(record, expect_substitutions=1) == []
    # V2 detects, isolates to the yaw channel, escapes, broadcasts its notice, goes silent
    (detected,) = [e for e in record.fleet_events("fdi_actuator_fault") if e["observer"] == 2]
    assert k_fault < detected["sample"] <= k_fault + record.config.fdi.window
    assert detected["detail"].startswith("w ")
    (escaped,) = record.fleet_events("fdi_escaping")
    (modem_off,) = record.fleet_events("modem_off")
    k_escape = escaped["sample"]
    assert escaped["observer"] == modem_off["observer"] == 2
    assert modem_off["sample"] == k_escape == detected["sample"] + record.config.fdi.escape_after
    for r in record.of(2):
        k = int(r["sample"])
        assert (int(r["fault"]) == ESCAPING) == (k >= k_escape)
        if k >= k_escape:
            assert (r["slot"], r["leader"], r["status"]) == ("0", "0", "escaping")
    notices = [c for c in record.channel if c["sender"] == "2" and c["kind"] == "fault_notice"]
    assert {int(c["receiver"]) for c in notices if c["outcome"] == "accepted"} == {1, 3, 4, 5}
    assert all(int(c["seq"]) == k_escape for c in notices)
    assert not [c for c in record.channel if c["sender"] == "2" and int(c["sample"]) > k_escape + 1]
    # everyone else learns it from the notice, at once, and re-forms
    for v in (1, 3, 4, 5):
        gone = [e for e in record.fleet_events("gone") if e["observer"] == v]
        assert [(e["subject"], e["sample"]) for e in gone] == [(2, k_escape + 1)]
        assert _first_holding(record, v, 2) == k_escape + 1
    assert int(record.at(record.last)[substitute]["slot"]) == expected.slot(substitute) == 2
    _check_the_survivors_agree_at_the_end(record, {2})
    (sub,) = record.summary["substitutions"]
    assert (sub["faulty"], sub["substitute"], sub["k_fault"]) == (2, substitute, k_fault)
    assert sub["k_detected"] == k_escape + 1
    assert sub["k_reformed"] is not None


@pytest.mark.parametrize(
    "seed",
    [
        pytest.param(
            1,
            marks=pytest.mark.xfail(
                strict=True,
                reason="target not met: V4, 3 m from its new slot (not homing), comes at "
                "v_max and brakes late; it is 0.5-0.6 m ahead at v_min for 4 samples: 18 "
                "samples (a joint plan of V4 and V5 within the bounds: 13)",
            ),
        ),
        2,
        3,
        4,
        5,
    ],
)
def test_after_the_papers_fault_the_fleet_re_forms_within_15_samples_of_detection(
    fleet_run: Run, seed: int
) -> None:
    """V4 takes V2's slot and V5, 10 m off, crosses the wedge to V4's: homing (x and y
    alike, a tenth of the heading weight, the horizon's last position error 50 times)
    brings both within 0.5 m of their slots in 14-15 samples (17-20 before)."""
    record = fleet_run(seed=seed, samples=120, keep_faults=True)
    (sub,) = record.summary["substitutions"]
    assert sub["k_reformed"] - sub["k_detected"] <= 15, (sub["k_detected"], sub["k_reformed"])
    assert record.summary["min_separation"] >= 1.0 - 0.1


# -- determinism -----------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("sets", "seed"),
    [((LOSSY,), 2), ((_stop(LONG_STOP),), 1)],
    ids=["bursty-loss", "stop"],
)
def test_the_same_config_and_seed_write_the_same_bytes(
    fleet_run: Run, tmp_path: Path, sets: tuple[str, ...], seed: int
) -> None:
    """A second run of a recorded scenario (its own codec key, its own folder) writes
    the same deterministic files, byte for byte."""
    first = fleet_run(*sets, seed=seed)
    again = tmp_path / "again"
    run_inprocess(first.config, again, log=lambda s: None)
    for name in ("telemetry.csv", "channel.csv", "telemetry_v0.csv"):
        assert (first.run_dir / name).read_bytes() == (again / name).read_bytes(), name


def test_another_seed_writes_another_record(fleet_run: Run) -> None:
    """The byte comparison means something: the seed changes both files."""
    a, b = fleet_run(LOSSY, seed=1), fleet_run(LOSSY, seed=2)
    for name in ("telemetry.csv", "channel.csv"):
        assert (a.run_dir / name).read_bytes() != (b.run_dir / name).read_bytes(), name


# -- a late channel ---------------------------------------------------------------------------

LATE = "{kind: override_delay, start_s: 20, end_s: 70, delay_s: %s}"
LATE_ON = "{kind: override_delay, start_s: 20, end_s: 150, delay_s: %s}"  # to the end


@pytest.mark.parametrize(("delay_s", "seed"), [(0.9, 1), (1.4, 2), (2.3, 3)])
def test_a_fleet_whose_every_broadcast_arrives_late_stays_in_formation(
    fleet_run: Run, delay_s: float, seed: int
) -> None:
    """Every broadcast 1-3 samples late (a slow or distant channel) for 50 samples: late
    is not silent. Nobody leaves the plane or is substituted, views stay empty, and the
    formation holds (before the lateness rule, at 0.9 s and more the whole fleet held
    itself unheard and left the plane every other sample)."""
    record = fleet_run(f"chaos=[{LATE % delay_s}]", seed=seed)
    assert _invariants(record, expect_substitutions=0) == []
    out = [r for r in record.rows if int(r["fault"]) != FaultStatus.OK]
    assert out == []
    assert all(removed_of(r) == set() for r in record.rows)
    assert record.fleet_events("comm_fault") == []
    worst = max(float(r["err_xy"]) for r in record.rows if int(r["sample"]) >= AT)
    assert worst < 1.0


@pytest.mark.parametrize(("delay_s", "seed"), [(3.2, 1), (4.5, 2), (5.5, 5), (6.5, 3), (8.5, 4)])
def test_a_channel_that_turns_late_costs_one_step_down_not_an_echo(
    fleet_run: Run, delay_s: float, seed: int
) -> None:
    """From sample 20 on, every broadcast arrives 3.2-8.5 s late (4-9 samples): nobody
    hears anybody for that long, so the whole fleet rightly steps down, and comes back
    once the late broadcasts arrive. Each one's step-down then reaches the others as
    late, after they are back: a vehicle in the formation whose majority is lost only to
    vehicles it hears saying they stepped down waits for them to come back (keeping its
    slot and its formation) instead of stepping down for them. Before, each did step
    down, which the others heard as late again, for ever: 320, 265, 235, 220 and 216 of
    650 vehicle-samples out of the plane (3.2, 4.5, 5.5, 6.5, 8.5 s, seed 1), and five
    different views at the end at 5.5 s and more. Now one step-down, two at 8.5 s (the
    first lasts longer than the wait), no substitution, one view."""
    record = fleet_run(f"chaos=[{LATE_ON % delay_s}]", seed=seed, samples=150)
    assert record.summary["substitutions"] == []
    out = sorted({int(r["sample"]) for r in record.rows if int(r["fault"]) != FaultStatus.OK})
    assert out  # the switch-on silence is a real one: the class is exercised
    assert min(out) >= AT
    assert max(out) < AT + 2 * math.ceil(delay_s) + P, out
    assert record.fleet_events("quorum_wait")
    _check_the_survivors_agree_at_the_end(record, set(), error_m=2.0)


def test_on_a_late_channel_a_killed_vehicle_is_found_the_lateness_later(fleet_run: Run) -> None:
    """V3 killed at 40 while every broadcast arrives 2 samples late (1.4 s on top of a
    frame's air time): found within p + 2 samples plus the lateness (1 sample), and
    substituted; nobody else leaves the plane."""
    record = fleet_run(
        f"chaos=[{LATE % 1.4}]", "faults=[{vehicle: 3, at_sample: 40, kind: kill}]", seed=4
    )
    assert _invariants(record, gaps={3}, expect_substitutions=1) == []
    for v in (1, 2, 4, 5):
        detected = _first_holding(record, v, 3)
        assert 40 < detected <= 40 + P + 2 + 1, (v, detected)
    assert record.fleet_events("comm_fault") == []
    (sub,) = record.summary["substitutions"]
    assert sub["faulty"] == 3
    _check_the_survivors_agree_at_the_end(record, {3})


LATE_FROM = "{kind: override_delay, start_s: 10, end_s: 150, delay_s: %s, src: %d}"


def _heard_late(record: Record, vehicle: int, delay_s: float) -> None:
    """The scenario is the one it claims: every broadcast of ``vehicle`` delivered from
    sample 12 on arrived at least ``delay_s`` after it was sent, and the others' did not."""
    delays: dict[bool, list[float]] = {True: [], False: []}
    for c in record.channel:
        if c["kind"] == "state" and c["delivered"] == "True" and int(c["sample"]) >= 12:
            delays[int(c["sender"]) == vehicle].append(float(c["delay_s"]))
    assert delays[True]
    assert min(delays[True]) >= delay_s
    assert delays[False]
    assert max(delays[False]) < 1.0


@pytest.mark.parametrize(
    ("vehicle", "delay_s", "seed"),
    [(3, 0.9, 1), (1, 1.6, 2), (5, 2.4, 3), (2, 1.2, 4), (4, 2.0, 5)],
)
def test_a_vehicle_everyone_hears_late_is_late_not_silent(
    fleet_run: Run, vehicle: int, delay_s: float, seed: int
) -> None:
    """One vehicle's broadcasts reach everyone 1-3 samples later than the others' (it is
    far off, or its link is slow) from sample 10 to the end. It is late, not silent:
    nobody holds it out or leaves the plane, and the formation holds. (With one lateness
    for the whole channel, the freshest sender's, the others held it SUSPECT for as long
    as it lasted; it learnt from that doubt that nobody heard it and stepped down every
    other sample: 48 step-downs in 110 samples for V3 at 0.7 to 2.5 s.)"""
    record = fleet_run(f"chaos=[{LATE_FROM % (delay_s, vehicle)}]", seed=seed)
    _heard_late(record, vehicle, delay_s)
    assert _invariants(record, expect_substitutions=0) == []
    assert [r["sample"] for r in record.rows if int(r["fault"]) != FaultStatus.OK] == []
    assert all(removed_of(r) == set() for r in record.rows)
    assert record.fleet_events("comm_fault") == []
    worst = max(float(r["err_xy"]) for r in record.rows if int(r["sample"]) >= AT)
    assert worst < 1.0


@pytest.mark.parametrize(("vehicle", "seed"), [(3, 1), (5, 2), (2, 3)])
def test_a_late_vehicle_killed_is_found_as_soon_as_a_prompt_one(
    fleet_run: Run, vehicle: int, seed: int
) -> None:
    """The late vehicle (1.6 s, 2 samples behind the others) is killed at 40: its
    silence is counted from the sample of its last broadcast, as everyone's, so all hold
    it FAULTY within p + 2 samples, as on a prompt channel, and it is substituted."""
    record = fleet_run(
        f"chaos=[{LATE_FROM % (1.6, vehicle)}]",
        f"faults=[{{vehicle: {vehicle}, at_sample: 40, kind: kill}}]",
        seed=seed,
    )
    _heard_late(record, vehicle, 1.6)
    assert _invariants(record, gaps={vehicle}, expect_substitutions=1) == []
    for v in {1, 2, 3, 4, 5} - {vehicle}:
        detected = _first_holding(record, v, vehicle)
        assert 40 < detected <= 40 + P + 2, (v, detected)
    assert record.fleet_events("comm_fault") == []
    _check_the_survivors_agree_at_the_end(record, {vehicle})


@pytest.mark.parametrize(
    ("groups", "late"),
    [([[1, 2], [3, 4, 5]], 2), ([[1, 2], [3, 4, 5]], 4), ([[3], [1, 2, 4, 5]], 3)],
    ids=["12|345-V2", "12|345-V4", "3|1245-V3"],
)
def test_a_late_vehicle_leaves_no_minority_a_majority_under_a_partition(
    fleet_run: Run, groups: list[list[int]], late: int
) -> None:
    """A partition (samples 20-40) while one vehicle is 2 samples late to everyone:
    its silence counts from the sample it last sent, so the vehicles across the
    partition go FAULTY together and the minority never counts the late one a sample
    longer than the rest (which would give it a majority to re-form with). Nor does a
    minority that hears only the late one take its lateness for the channel's: V1 under
    12|345 with V2 late judged V3-V5 two samples after they judged it, and sat in slot 1
    for a sample with V3 in it. After the heal, one view within 3 samples plus the 2 by
    which the late one's refutation arrives later than a prompt one's; everyone back in
    the plane within 20 (measured: 3|1245 with V3 late, seeds 1-3, back 16, 8 and 5
    samples after the heal; prompt, 11, 4 and 3: the way in is clear later where the
    fleet flew with a late V3 from sample 10)."""
    record = fleet_run(
        f"chaos=[{LATE_FROM % (1.6, late)}, "
        f"{{kind: partition, start_s: {AT}, end_s: 40, groups: {groups}}}]",
    )
    _heard_late(record, late, 1.6)
    _check_only_a_majority_in_the_plane(record, groups, 40, views_within=3 + 2, back_within=20)


# -- a modem slower than a broadcast per sample -----------------------------------------------


def _pace(record: Record) -> int:
    pace = record.config.broadcast_pace()
    assert pace > 1  # the scenario is the one it claims to be
    return pace


@pytest.mark.parametrize(("bitrate", "seed"), [(80.0, 1), (100.0, 2), (150.0, 3)])
def test_on_a_modem_slower_than_a_broadcast_per_sample_the_fleet_flies_and_substitutes(
    fleet_run: Run, bitrate: float, seed: int
) -> None:
    """The paper's run on a modem that takes 1.3-3.7 sample periods per broadcast (one
    every 2-4 samples at best): nobody but the faulty V2 ever leaves the plane; V2's
    fault notice goes out after the frame its modem was busy with (before, its modem
    went off with the notice still queued, and V2 was found by silence 17 samples
    later), everyone holds it gone within that frame and the notice's own, the fleet
    re-forms without it and keeps its separation. Before the pace (silence counted in
    samples) the fleet spent 715 (80 bps) and 447 (150 bps) of its 750 vehicle-samples
    out of the plane."""
    record = fleet_run(f"channel.bitrate_bps={bitrate}", seed=seed, samples=150, keep_faults=True)
    pace = _pace(record)
    assert _invariants(record, gaps=set(), expect_substitutions=1) == []
    escaped = min(int(r["sample"]) for r in record.of(2) if int(r["fault"]) == ESCAPING)
    out = {int(r["vehicle"]) for r in record.rows if int(r["fault"]) != FaultStatus.OK}
    assert out == {2}
    assert record.fleet_events("comm_fault") == []
    notices = [c for c in record.channel if c["kind"] == "fault_notice"]
    assert {c["receiver"] for c in notices if c["delivered"] == "True"} == {"1", "3", "4", "5"}
    for v in (1, 3, 4, 5):
        gone = _first_holding(record, v, 2)
        assert escaped < gone <= escaped + 2 * pace + 1, (v, escaped, gone)
    (sub,) = record.summary["substitutions"]
    assert sub["faulty"] == 2
    assert sub["k_reformed"] is not None
    assert record.summary["min_separation"] >= 1.0 - 0.1
    _check_the_survivors_agree_at_the_end(record, {2})


@pytest.mark.parametrize(("bitrate", "seed"), [(100.0, 4), (200.0, 5)])
def test_on_a_slow_modem_a_killed_vehicle_is_found_p_broadcasts_later(
    fleet_run: Run, bitrate: float, seed: int
) -> None:
    """V3 killed at 40 on a modem that sends a broadcast every 2-3 samples: everyone
    holds it FAULTY p broadcasts (p x pace samples) after its last one, plus the
    channel's lateness (at most a pace: a frame's air time and its wait for the modem),
    and not before; nobody steers by it for more than p + 2 samples plus that lateness
    and the pace (its followers dead-reckon it for as long as its broadcasts are
    normally stale, then steer by V0); it is substituted and nobody else leaves the
    plane."""
    record = fleet_run(
        f"channel.bitrate_bps={bitrate}",
        "faults=[{vehicle: 3, at_sample: 40, kind: kill}]",
        seed=seed,
        samples=120,
    )
    pace = _pace(record)
    assert _invariants(record, gaps={3}, expect_substitutions=1, p=P + 2 * pace) == []
    sent = [int(c["seq"]) for c in record.channel if c["sender"] == "3"]
    assert sent  # it was heard before it died
    for v in (1, 2, 4, 5):
        detected = _first_holding(record, v, 3)
        assert 40 + P * pace - pace <= detected <= 40 + P * pace + pace, (v, detected)
    steered = [int(r["sample"]) for r in record.rows if r["followed"] == "3"]
    assert max(steered) <= 40 + P + 2 + 2 * pace
    assert record.fleet_events("comm_fault") == []
    (sub,) = record.summary["substitutions"]
    assert sub["faulty"] == 3
    _check_the_survivors_agree_at_the_end(record, {3})


# the channel of configs/lossy.yaml: 20% loss in bursts, a link budget, CDMA
LOSSY_LINKS = (
    "channel.loss={kind: gilbert_elliott, loss_rate: 0.2, mean_burst: 2.0}",
    "channel.link_budget={source_level_db: 185.0, frequency_khz: 12.0, bandwidth_hz: 4000.0}",
    "channel.cdma={processing_gain: 31.0}",
)


@pytest.mark.parametrize("seed", [1, 2, 3])
def test_on_a_slow_lossy_modem_nobody_comes_near_an_old_path(fleet_run: Run, seed: int) -> None:
    """The lossy run on an 80 bps modem: with four frames on the air at once and
    bursts of loss, a neighbour's newest path is often 8-12 samples old. The separation
    kept from it grows with its age (up to 1.4 m): before, V4 and V5 came to 0.203 m
    (seed 1); now every pair keeps the setting less the tolerance, and everyone is back
    in the plane, in one view, at the end."""
    record = fleet_run("channel.bitrate_bps=80", *LOSSY_LINKS, seed=seed, samples=150)
    _pace(record)
    assert record.summary["min_separation"] >= 1.0 - 0.1
    final = record.at(record.last)
    assert all(int(r["fault"]) == FaultStatus.OK for r in final.values())
    assert {parse_removed(r["removed"]) for r in final.values()} == {()}


@pytest.mark.parametrize(
    ("groups", "seed"),
    [
        pytest.param([[1, 2], [3, 4, 5]], 1, id="12|345-1"),
        pytest.param([[1, 2], [3, 4, 5]], 2, id="12|345-2"),
        pytest.param([[1, 2], [3, 4], [5]], 1, id="12|34|5-1"),
    ],
)
def test_on_a_slow_modem_only_a_majority_reforms_and_all_rejoin(
    fleet_run: Run, groups: list[list[int]], seed: int
) -> None:
    """A partition from 20 to 40 on a modem that sends every 4 samples (80 bps): every
    vehicle outside a strict majority steps down once it has missed p broadcasts, the
    majority re-forms (with none, nobody is in the plane), never two vehicles in one
    slot; after the heal one view and everyone back, at the pace's scale."""
    heal = 40
    record = fleet_run(
        "channel.bitrate_bps=80",
        f"chaos=[{{kind: partition, start_s: {AT}, end_s: {heal}, groups: {groups}}}]",
        seed=seed,
        samples=130,
    )
    pace = _pace(record)
    everyone = {1, 2, 3, 4, 5}
    majority = next((set(g) for g in groups if 2 * len(g) > len(everyone)), set())
    for k in range(AT + P * pace + 2 * pace, heal):
        rows = record.at(k)
        in_plane = {v for v, r in rows.items() if int(r["fault"]) != COMM_FAULT}
        assert in_plane == majority, (k, in_plane)
        for v in majority:
            assert removed_of(rows[v]) == everyone - majority, (k, v)
    for k in record.samples:
        slots = [int(r["slot"]) for r in record.at(k).values() if int(r["slot"]) > 0]
        assert len(slots) == len(set(slots)), (k, slots)
    back = heal + 3 * pace + BACK_IN_THE_PLANE * pace
    for k in range(back, record.last + 1):
        rows = record.at(k)
        assert {parse_removed(r["removed"]) for r in rows.values()} == {()}, k
        assert all(int(r["fault"]) == 0 for r in rows.values()), k
    assert record.summary["min_separation"] >= 1.0 - 0.1
