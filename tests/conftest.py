"""The suite runs on two pytest-xdist workers (``-n 2`` in pyproject.toml). Tests that
start a fleet of real processes (marked ``zenoh``, ``chaos`` or ``processes``) all go to
one worker, one after another: two process fleets never share the machine, and an
in-process test is all the other worker runs beside one."""

from __future__ import annotations

import pytest

PROCESS_MARKS = frozenset({"zenoh", "chaos", "processes"})


def pytest_collection_modifyitems(items: list[pytest.Item]) -> None:
    for item in items:
        if PROCESS_MARKS & {mark.name for mark in item.iter_markers()}:
            item.add_marker(pytest.mark.xdist_group("processes"))
