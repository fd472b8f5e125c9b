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
