"""For ``pytest -n 2 --dist loadgroup`` (pytest-xdist; the default run is serial): tests
that start a fleet of real processes (marked ``zenoh``, ``chaos`` or ``processes``) all
go to one worker, one after another, so two process fleets never share the machine.
Not the default: a real-time test that counts deadline misses can miss one with an
in-process test on the other core (seen once in five full runs)."""

from __future__ import annotations

# first, before any test module imports numpy: the project's BLAS kernel (see
# fleet_agents.reproducible), so the suite's figures are the same on every machine
import fleet_agents  # noqa: F401

# isort: split

import pytest

PROCESS_MARKS = frozenset({"zenoh", "chaos", "processes"})


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    for item in items:
        if PROCESS_MARKS & {mark.name for mark in item.iter_markers()}:
            item.add_marker(pytest.mark.xdist_group("processes"))
