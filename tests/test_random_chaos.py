"""Randomized fault schedules: the generators, the checker, and the invariants over
hundreds of schedules on the in-process engine (Hypothesis shrinks a failure to a
minimal schedule, printed as a command and a config that replay it)."""

from __future__ import annotations

import os
import tempfile
from pathlib import Path

import pytest
import yaml
from hypothesis import HealthCheck, example, given, settings

from fleet_agents.config import load_config
from orchestrator.random_chaos import (
    PAPER,
    Fault,
    Schedule,
    check_schedule,
    random_schedule,
    run_schedule,
)
from tests.strategies import mute_at_a_heal, schedules

SCHEDULES = int(os.environ.get("FLEET_RANDOM_SCHEDULES", "200"))
"""How many random schedules the CI runs (the issue asks for at least 200)."""


@pytest.mark.parametrize("seed", range(1, 41))
def test_a_schedule_is_a_valid_config_and_a_function_of_its_seed(seed: int) -> None:
    s = random_schedule(seed)
    assert s == random_schedule(seed)
    assert 3 <= s.vehicles <= 12
    assert len(s.left) <= (s.vehicles - 1) // 2  # a majority survives
    config = load_config(PAPER, [*s.overrides, "run.engine=inprocess"])
    assert config.fleet.vehicles == s.vehicles
    assert config.run.samples == s.samples >= s.last_heal + s.tail
    assert "fleet run configs/paper.yaml --engine inprocess" in s.command()
    # the config file replays the same run
    replay = yaml.safe_load(s.config_yaml())
    assert replay["fleet"]["vehicles"] == s.vehicles
    assert len(replay["faults"]) + len(replay["chaos"]) == len(s.faults)


def test_schedules_differ_and_cover_every_fault_kind() -> None:
    seen = {f.kind for seed in range(1, 80) for f in random_schedule(seed).faults}
    assert seen == {
        "kill",
        "stop",
        "modem",
        "mute",
        "deaf",
        "actuator",
        "compass",
        "partition",
        "drop_link",
        "loss",
    }
    assert len({random_schedule(seed).faults for seed in range(1, 30)}) == 29


def test_who_a_schedule_touches() -> None:
    part = Fault("partition", 20, 10, groups=((1, 2), (3, 4, 5)))
    assert Schedule(1, 5, (part,)).touched() == {1, 2}
    no_majority = Fault("partition", 20, 10, groups=((1, 2), (3, 4), (5,)))
    assert Schedule(1, 5, (no_majority,)).touched() == {1, 2, 3, 4, 5}
    # after two vehicles left, 3 of the 3 left hold the majority
    gone = (Fault("kill", 10, vehicle=4), Fault("kill", 12, vehicle=5))
    late = Fault("partition", 20, 10, groups=((1, 2, 3), (4, 5)))
    assert Schedule(1, 7, (*gone, late)).touched() == {4, 5, 6, 7}
    link = Fault("drop_link", 20, 10, vehicle=2, other=5)
    assert Schedule(1, 5, (link,)).touched() == {2, 5}
    # half the fleet silent at once (a kill, and a stop while it lasts): everyone may
    # lose the majority and step down; one at a time, only the two
    kill, stop = Fault("kill", 8, vehicle=1), Fault("stop", 8, 4, vehicle=2)
    assert Schedule(1, 3, (kill, stop)).touched() == {1, 2, 3}
    later = Fault("stop", 8 + 4 + 10, 4, vehicle=2)  # past the kill's p samples too
    assert Schedule(1, 5, (kill, later)).touched() == {1, 2}
    assert Schedule(1, 4, (kill, Fault("modem", 30, 5, vehicle=3))).touched() == {1, 2, 3, 4}
    # a partition's majority group less a vehicle silent meanwhile holds no majority:
    # V1 hears nobody (random schedule 3782); silent after the heal's p samples, V3 is
    # its own fault only
    cut = Fault("partition", 35, 17, groups=((2,), (3, 1)))
    assert Schedule(1, 3, (cut, Fault("modem", 50, 6, vehicle=3))).touched() == {1, 2, 3}
    assert Schedule(1, 3, (cut, Fault("modem", 35 + 17 + 5, 6, vehicle=3))).touched() == {2, 3}


@pytest.mark.parametrize("seed", [2, 3])
def test_a_schedule_runs_and_the_checker_finds_planted_violations(
    tmp_path: Path, seed: int
) -> None:
    """Two schedules that pass; the checker finds violations planted in their record."""
    s = random_schedule(seed)
    out = run_schedule(s, tmp_path / "r")
    assert out.problems == []
    # a separation setting the run did not keep
    assert any("separation" in p for p in check_schedule(s, tmp_path / "r", out.summary, 5.0))
    # a vehicle that was not in the schedule's faults but that someone removes
    faked = Schedule(s.seed, s.vehicles, (), s.tail)
    assert check_schedule(faked, tmp_path / "r", out.summary) != []


def _keeps_every_invariant(schedule: Schedule, run_dir: Path | None = None) -> None:
    """Run ``schedule`` on the in-process engine (into ``run_dir``, or a folder removed
    after) and assert it keeps every invariant, with the command and config that replay
    it."""
    if run_dir is None:
        with tempfile.TemporaryDirectory(prefix="fleet-hyp-") as tmp:
            _keeps_every_invariant(schedule, Path(tmp) / "r")
        return
    out = run_schedule(schedule, run_dir)
    assert out.problems == [], (
        f"{out.problems}\nreplay: {schedule.command()}\nconfig:\n{schedule.config_yaml()}"
    )


@settings(
    max_examples=SCHEDULES,
    deadline=None,
    derandomize=True,  # the same schedules on every CI run; the bench explores others
    database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
@given(schedules(vehicles=(3, 7), faults=3, start=(8, 30), length=(2, 15), tail=40))
def test_random_fault_schedules_keep_every_invariant(schedule: Schedule) -> None:
    """Kills, stops, dead modems, actuator and compass faults, partitions, one-way links
    and loss bursts at random samples on fleets of 3-7; every invariant of
    :mod:`orchestrator.random_chaos` holds. A failure is shrunk by Hypothesis and
    reported with the command and the config that replay it."""
    _keeps_every_invariant(schedule)


def _cut(minority: tuple[int, ...], majority: tuple[int, ...], start: int, length: int) -> Fault:
    return Fault("partition", start, length, groups=(minority, majority))


@settings(
    max_examples=8,
    deadline=None,
    derandomize=True,
    database=None,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large],
)
@given(mute_at_a_heal())
# the four of those 300 that failed before the fix (0.224, 0.289, 0.420, 0.367 m): the
# 8 drawn here (and 16) missed them on the code before it, so every CI run runs them
@example(Schedule(10015, 3, (_cut((1,), (3, 2), 23, 19), Fault("mute", 41, 12, vehicle=2)), 40))
@example(Schedule(10067, 3, (_cut((1,), (3, 2), 24, 23), Fault("mute", 46, 10, vehicle=2)), 40))
@example(
    Schedule(10120, 7, (_cut((2, 3, 5), (7, 4, 1, 6), 24, 25), Fault("mute", 48, 5, vehicle=4)), 40)
)
@example(
    Schedule(10241, 7, (_cut((6, 1, 7), (3, 2, 4, 5), 30, 23), Fault("mute", 53, 7, vehicle=2)), 40)
)
def test_a_vehicle_gone_mute_as_a_partition_heals_is_left_the_plane_before_anyone_enters(
    schedule: Schedule,
) -> None:
    """The class of schedule 3782, other fleets, groups, timings and mute vehicles: the
    mute vehicle learns that nobody hears it, and the vehicles rejoining from the
    minority enter the plane only after it left. Measured on 300 such schedules: 4 came
    under 0.45 m before the fix (0.224 m at least), none since (1.000 m at least):
    those four are its explicit examples."""
    _keeps_every_invariant(schedule)


FOUND = [
    # a 60% loss burst made V2 hold live vehicles faulty and shrink its own electorate;
    # in the partition its 2-of-5 side then kept slot 1 beside the majority's V1
    Schedule(
        461,
        6,
        (
            Fault("partition", 22, 14, groups=((5, 2), (4, 6, 3, 1))),
            Fault("kill", 8, vehicle=3),
            Fault("loss", 12, 6, value=0.6),
        ),
        40,
    ),
    # the epochs of {1, 2} and {3} collided (a CRC byte): V2 "agreed" with V3, which it
    # held out, on an electorate of {1, 2}; with V1 dead both stayed out of the plane
    Schedule(1, 3, (Fault("kill", 8, vehicle=1), Fault("stop", 8, 4, vehicle=2)), 40),
    # after a 3-way partition healed, V11, homing from 20 m at its speed bound, passed its
    # new leader V9 at 0.90 m: its plan moved 0.4-0.8 m a sample, more than the margin
    # between predicted paths (the homing margin since)
    Schedule(
        173, 11, (Fault("partition", 47, 13, groups=((8, 1), (3, 11, 9, 2, 10, 7, 6, 5), (4,))),)
    ),
    # V2's modem went deaf, it stepped down, and V1 and V3 agreed on the formation {1, 3};
    # then V1 died: {1, 3} had no majority without V1 and only a majority of it could
    # change it, so both stayed out of the plane (the formation agreed on keeps three)
    Schedule(1226, 3, (Fault("kill", 56, vehicle=1), Fault("deaf", 48, 13, vehicle=2))),
    # V2 came back from a deaf spell (REJOINING, incarnation 2) just before a 3-way split
    # with no majority; after the heal V1 and V5 held V2 out while V4 and V6 had
    # re-admitted it, and V2 never refuted: all had stepped down, and one that stepped
    # down spreads no verdicts. Neither view had a majority of the electorate, so
    # everyone stayed out of the plane (one that stepped down re-admits a rejoining
    # vehicle it hears)
    Schedule(
        1451,
        7,
        (
            Fault("kill", 61, vehicle=3, recoverable=False),
            Fault("deaf", 24, 25, vehicle=2),
            Fault("partition", 50, 14, groups=((1,), (7, 5), (4, 2, 6, 3))),
            Fault("stop", 60, 29, vehicle=7),
        ),
    ),
    # V7's primary compass failed (recoverable) at 31 and V7 went over to its backup
    # compass at 33; an unrecoverable fault of the primary at 40 no longer reached its
    # heading, and V7 rightly flew on. The check took the second fault for a departure
    # (the check's mistake: it now reads the backup's engagement from the record)
    Schedule(
        2011,
        10,
        (
            Fault("compass", 31, vehicle=7, value=-0.63),
            Fault("compass", 40, vehicle=7, value=0.32, recoverable=False),
            Fault("stop", 45, 8, vehicle=3),
        ),
    ),
]
"""Schedules the randomized runs found failing, kept as regression cases."""


@pytest.mark.parametrize(
    "schedule",
    FOUND,
    ids=[
        "electorate",
        "epoch-collision",
        "homing-pass",
        "two-voters",
        "split-views",
        "compass-on-backup",
    ],
)
def test_the_schedules_found_failing_keep_every_invariant(
    tmp_path: Path, schedule: Schedule
) -> None:
    _keeps_every_invariant(schedule, tmp_path / "r")


# a fleet of 5: V1 stopped 8-11, V2 killed at 9, V3 killed at 13. V3, V4 and V5 agreed
# on a formation without V1 (silent) at 12, so their electorate was {2, 3, 4, 5}; V1
# came back at 14, but the electorate changes only with a majority of it, and then V2
# and V3 were dead: V4 and V5 are 2 of 4 and stepped down for good (17-18), and V1 with
# them, and stayed REJOINING, as no majority of its own electorate (all five) followed
# its hierarchy. Three of five live vehicles stayed out of the plane (safe; the fleet
# was lost). Found by 200 schedules drawn in pairs instead of one by one. Passes since
# a group may also act with a strict majority of the fleet and half of its electorate
# (Membership.majority): V1, V4 and V5 are three of five, and two of the four
STRANDED = Schedule(
    1,
    5,
    (Fault("kill", 9, vehicle=2), Fault("kill", 13, vehicle=3), Fault("stop", 8, 4, vehicle=1)),
    40,
)


def test_an_electorate_that_lost_its_majority_to_two_deaths_takes_back_a_live_vehicle(
    tmp_path: Path,
) -> None:
    _keeps_every_invariant(STRANDED, tmp_path / "r")


# a fleet of 12: after V5 resumed from a 21-sample stop and the fleet re-formed, V8 and
# V12, each planning against the other's broadcast of the sample before and replanning
# by more than that margin covers, came to 0.762 m; with the consistency rule, 1.15 m
SHORTFALL = Schedule(
    2327,
    12,
    (
        Fault("stop", 77, 21, vehicle=5),
        Fault("actuator", 42, vehicle=4, value=0.037),
        Fault("modem", 42, 23, vehicle=2),
    ),
)


def test_two_vehicles_replanning_against_each_other_keep_their_separation(
    tmp_path: Path,
) -> None:
    _keeps_every_invariant(SHORTFALL, tmp_path / "r")


# a fleet of 9: V2 at v_min and V8 at v_max, neither homing, both about 1 m from their
# slots, came to 0.762 m at sample 85 when the consistency rule held each plan in a box
# around its broadcast path (1.029 m without the rule): the box kept both from giving
# way. The rule only forbids coming nearer a neighbour than the broadcast path: 1.105 m
AT_THE_BOUNDS = Schedule(
    2459,
    9,
    (
        Fault("stop", 32, 19, vehicle=2),
        Fault("loss", 59, 7, value=0.45),
        Fault("deaf", 22, 28, vehicle=4),
        Fault("stop", 57, 4, vehicle=1),
    ),
)


def test_two_vehicles_at_their_bounds_keep_their_separation(tmp_path: Path) -> None:
    _keeps_every_invariant(AT_THE_BOUNDS, tmp_path / "r")


# a fleet of 8: V3, homing in a U-turn at v_min and w_max, and V6, not homing, turning
# away at w_max and speeding up, came head on from 1.85 m to 0.843 m in 4 samples
# (samples 151-155). It passed without the consistency rule (1.031 m) and with its box
# form (1.059 m), where the trajectories differ from long before: the vehicles at their
# bounds, a class each change of trajectories moves. It passes since the separation
# kept grows with the age of a neighbour's broadcast (1.022 m)
HEAD_ON = Schedule(
    1029,
    8,
    (
        Fault("stop", 68, 27, vehicle=1),
        Fault("drop_link", 26, 24, vehicle=3, other=4),
        Fault("deaf", 20, 17, vehicle=1),
        Fault("modem", 58, 25, vehicle=7),
    ),
)


def test_a_homing_u_turn_and_a_vehicle_turning_away_keep_their_separation(
    tmp_path: Path,
) -> None:
    _keeps_every_invariant(HEAD_ON, tmp_path / "r")


# found in seeds 2901-3867: a fleet of 3 split 2|13 heals at 52 while V3's transmitter
# is dead (mute, 50-55). V1, hearing nobody of its electorate, steps down; V2, rejoining,
# has not heard V3 since sample 35 and entered slot 2 at 55 on top of it (0.148 m): its
# way in was clear of V3 dead-reckoned 20 samples on its last input, not of V3, and V3
# never learned it was mute, as the two that held it silent had stepped down and spread
# no doubt. Now one that stepped down still says whom it does not hear, and a rejoining
# vehicle enters only once its doubt has been out long enough for a mute one to learn
# it: V3 leaves the plane at 56, V2 enters at 57
MUTE_IN_THE_WAY = Schedule(
    3782,
    3,
    (
        Fault("partition", 35, 17, groups=((2,), (3, 1))),
        Fault("mute", 50, 6, vehicle=3),
    ),
)
# and more of the class of vehicles at their input bounds: a fleet of 5, V3 back from
# a 29-sample stop and V5 both at v_max, 0.872 m at sample 101; a fleet of 11, V11
# homing from 14.5 m at v_min beside V9, 0.840 m at sample 97 (both also on the code
# before the consistency rule, and without it); a fleet of 9, V9 homing from 8.4 m at
# v_min beside V7 at v_max, 0.857 m at sample 136 (1.031 m with the rule's box form)
BOTH_AT_V_MAX = Schedule(
    3796,
    5,
    (
        Fault("modem", 52, 22, vehicle=4),
        Fault("stop", 60, 29, vehicle=3),
        Fault("compass", 49, vehicle=2, value=-0.45, recoverable=False),
        Fault("actuator", 35, vehicle=3, value=0.032),
    ),
)
AFTER_A_KILL = Schedule(
    4327,
    9,
    (
        Fault("kill", 63, vehicle=1, value=0.051, recoverable=False),
        Fault("stop", 63, 25, vehicle=9),
    ),
)
HOMING_AT_V_MIN = Schedule(
    3575,
    11,
    (
        Fault("partition", 50, 10, groups=((8,), (3, 6, 7, 4, 2, 1, 5, 10), (9, 11))),
        Fault("kill", 54, vehicle=4, value=0.071, recoverable=False),
        Fault("deaf", 69, 8, vehicle=11),
        Fault("partition", 58, 19, groups=((5,), (2, 10, 11), (3, 9, 7, 6, 8, 1, 4))),
    ),
)

# a fleet of 6: V6, re-forming at v_max and turning hard, is stopped for 3 samples with a
# yaw actuator fault from the same sample; it coasts on its last input plus the fault,
# off the path it broadcast, and 2 samples after it resumes it is 0.751 m from V4, at
# v_min (seed 7049 of 5726-7197, the first run of those seeds; the same on the code
# before the lateness rule)
COASTING_INTO_A_NEIGHBOUR = Schedule(
    7049,
    6,
    (
        Fault("deaf", 32, 29, vehicle=1),
        Fault("mute", 30, 19, vehicle=5),
        Fault("actuator", 39, vehicle=6, value=-0.07, recoverable=True),
        Fault("stop", 39, 3, vehicle=6),
    ),
)
ENTERING_BESIDE_A_HOMING_ONE = Schedule(
    7643,
    12,
    (Fault("deaf", 77, 20, vehicle=4), Fault("kill", 70, vehicle=3, value=-0.039)),
)
ENTERING_AT_V_MIN = Schedule(
    7664,
    6,
    (
        Fault("loss", 65, 25, value=0.57),
        Fault("modem", 30, 25, vehicle=2),
        Fault("partition", 75, 18, groups=((3,), (6, 2, 4, 5, 1))),
        Fault("stop", 53, 16, vehicle=6),
    ),
)


@pytest.mark.xfail(
    strict=True,
    reason="not fixed: a vehicle stopped at v_max coasts off its broadcast path into a "
    "neighbour at v_min (0.751 m; 0.740 m with the separation grown with a broadcast's age)",
)
def test_a_vehicle_that_coasted_off_its_path_keeps_its_separation(tmp_path: Path) -> None:
    _keeps_every_invariant(COASTING_INTO_A_NEIGHBOUR, tmp_path / "r")


def test_a_rejoining_vehicle_does_not_enter_on_a_mute_one(tmp_path: Path) -> None:
    _keeps_every_invariant(MUTE_IN_THE_WAY, tmp_path / "r")


def test_a_vehicle_homing_at_v_min_keeps_its_separation(tmp_path: Path) -> None:
    """3575 (0.840 m) passes since one that stepped down spreads its doubt: the runs
    part after the second partition (1.164 m then, on the AVX-512 kernels; 1.393 m with
    the pinned kernel and the homing weights of a crossing). Kept as a case of its class,
    which each change of trajectories moves."""
    _keeps_every_invariant(HOMING_AT_V_MIN, tmp_path / "r")


@pytest.mark.xfail(
    strict=True,
    reason="not fixed: vehicles at their input bounds (7643: V4 enters the plane as V12, "
    "homing 12 m off at v_max and -w_max, turns into it, 0.844 m; 7664: V6 enters at "
    "v_min and w_max beside V4 at v_max and s_max, 0.803 m)",
)
@pytest.mark.parametrize(
    "schedule",
    [ENTERING_BESIDE_A_HOMING_ONE, ENTERING_AT_V_MIN],
    ids=["7643-entering-beside-homing", "7664-entering"],
)
def test_vehicles_at_their_input_bounds_keep_their_separation(
    tmp_path: Path, schedule: Schedule
) -> None:
    _keeps_every_invariant(schedule, tmp_path / "r")


def test_two_vehicles_at_v_max_keep_their_separation(tmp_path: Path) -> None:
    """3796 (two vehicles at v_max, 0.872 m) passes since homing has the weights of a
    crossing (a tenth of the heading weight, the horizon's end 50 times): 1.321 m. Kept
    as a case of the bounds class, which each change of trajectories moves."""
    _keeps_every_invariant(BOTH_AT_V_MAX, tmp_path / "r")


def test_a_vehicle_homing_after_a_kill_keeps_its_separation(tmp_path: Path) -> None:
    """4327 (V9 homing from 8.4 m at v_min beside V7 at v_max): 0.857 m with the AVX-512
    BLAS kernels, 1.182 m with the AVX2 ones that the project pins (once put down to the
    separation growing with a broadcast's age; the code before that rule gives the same
    two figures); 1.137 m since the homing weights."""
    _keeps_every_invariant(AFTER_A_KILL, tmp_path / "r")
