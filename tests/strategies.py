"""Hypothesis strategies of the framework's inputs."""

from __future__ import annotations

import itertools

from hypothesis import strategies as st

from orchestrator.random_chaos import Fault, Schedule, fits


@st.composite
def schedules(
    draw: st.DrawFn,
    vehicles: tuple[int, int] = (3, 12),
    faults: int = 4,
    start: tuple[int, int] = (15, 80),
    length: tuple[int, int] = (2, 30),
    tail: int = 60,
) -> Schedule:
    """Hypothesis strategy of schedules (it shrinks to fewer vehicles and faults,
    earlier and shorter ones)."""
    n = draw(st.integers(*vehicles))
    vehicle = st.integers(1, n)
    starts = st.integers(*start)
    lengths = st.integers(*length)

    def partition(order: list[int], cuts: list[int]) -> tuple[tuple[int, ...], ...]:
        edges = [0, *sorted(set(cuts)), n]
        return tuple(tuple(order[a:b]) for a, b in itertools.pairwise(edges) if b > a)

    one = st.one_of(
        st.builds(Fault, st.just("kill"), starts, vehicle=vehicle),
        st.builds(
            Fault, st.sampled_from(["stop", "modem", "mute", "deaf"]), starts, lengths, vehicle
        ),
        st.builds(
            Fault,
            st.just("actuator"),
            starts,
            vehicle=vehicle,
            value=st.sampled_from([-0.08, -0.05, 0.05, 0.08]),
            recoverable=st.booleans(),
        ),
        st.builds(
            Fault,
            st.just("compass"),
            starts,
            vehicle=vehicle,
            value=st.sampled_from([-0.6, -0.3, 0.3, 0.6]),
            recoverable=st.booleans(),
        ),
        st.builds(
            Fault,
            st.just("partition"),
            starts,
            lengths,
            groups=st.builds(
                partition,
                st.permutations(list(range(1, n + 1))),
                st.lists(st.integers(1, n - 1), min_size=1, max_size=2),
            ),
        ),
        st.builds(Fault, st.just("drop_link"), starts, lengths, vehicle, other=vehicle),
        st.builds(Fault, st.just("loss"), starts, lengths, value=st.sampled_from([0.2, 0.4, 0.6])),
    )
    drawn = draw(st.lists(one, min_size=1, max_size=faults))
    seed = draw(st.integers(1, 1000))
    return Schedule(seed, n, tuple(fits(n, drawn)), tail)


@st.composite
def mute_at_a_heal(draw: st.DrawFn) -> Schedule:
    """The class of random schedule 3782: a partition cuts a minority off, and a vehicle
    of the majority goes mute around the heal (8 samples before it to 3 after), in
    fleets of 3-8, sometimes with a kill in the majority meanwhile."""
    n = draw(st.integers(3, 8))
    order = draw(st.permutations(list(range(1, n + 1))))
    cut = draw(st.integers(1, (n - 1) // 2))
    minority, majority = tuple(order[:cut]), tuple(order[cut:])
    start, length = draw(st.integers(15, 40)), draw(st.integers(6, 25))
    heal = start + length
    mute = draw(st.sampled_from(majority))
    faults = [
        Fault("partition", start, length, groups=(minority, majority)),
        Fault("mute", max(8, heal + draw(st.integers(-8, 3))), draw(st.integers(3, 12)), mute),
    ]
    others = [v for v in majority if v != mute]
    if n >= 5 and draw(st.booleans()):
        faults.append(
            Fault("kill", draw(st.integers(start, heal)), vehicle=draw(st.sampled_from(others)))
        )
    return Schedule(draw(st.integers(1, 1000)), n, tuple(faults), 40)
