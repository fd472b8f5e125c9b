"""The resource monitor: every child's CPU each time, memory for a bounded batch."""

from __future__ import annotations

import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import pytest

from orchestrator import resources
from orchestrator.resources import ResourceMonitor
from orchestrator.supervise import Child


@pytest.fixture
def children(tmp_path: Path) -> Iterator[list[Child]]:
    procs = [
        subprocess.Popen([sys.executable, "-c", "import time; time.sleep(60)"]) for _ in range(11)
    ]
    try:
        yield [
            Child(f"agent-{i + 1}", i + 1, p, tmp_path / f"agent-{i + 1}.log")
            for i, p in enumerate(procs)
        ]
    finally:
        for p in procs:
            p.kill()
            p.wait(timeout=10)


def _reads(monkeypatch: pytest.MonkeyPatch) -> list[int]:
    seen: list[int] = []
    real = resources.memory

    def counting(pid: int) -> dict[str, int]:
        seen.append(pid)
        return real(pid)

    monkeypatch.setattr(resources, "memory", counting)
    return seen


def test_periodic_samples_read_the_memory_of_a_bounded_batch_in_turn(
    children: list[Child], monkeypatch: pytest.MonkeyPatch
) -> None:
    seen = _reads(monkeypatch)
    mon = ResourceMonitor()
    batch = resources._MEMORY_BATCH
    assert batch < len(children)
    rounds = []
    for _ in range(3):
        seen.clear()
        mon._last = 0.0  # a second has passed
        mon.sample(children)
        rounds.append(list(seen))
    assert all(len(r) == batch for r in rounds)
    pids = [c.proc.pid for c in children]
    # in turn, wrapping round: 3 batches of 8 over 11 children cover each at least twice
    turns = [{pids[i % len(pids)] for i in range(j * batch, (j + 1) * batch)} for j in range(3)]
    assert [set(r) for r in rounds] == turns
    # every child's CPU is read every time
    assert set(mon._cpu) == {c.name for c in children}


def test_a_forced_sample_reads_every_child_and_the_summary_counts_them(
    children: list[Child], monkeypatch: pytest.MonkeyPatch
) -> None:
    seen = _reads(monkeypatch)
    mon = ResourceMonitor()
    mon.ready(children)
    assert sorted(seen) == sorted(c.proc.pid for c in children)
    out = mon.summary()
    assert out["agent_rss_max_mb"] > 0.0
    assert out["agent_pss_median_mb"] > 0.0
    # within a second of the last sample, nothing is read unless forced
    seen.clear()
    mon.sample(children)
    assert seen == []
    mon.sample(children, force=True)
    assert len(seen) == len(children)
