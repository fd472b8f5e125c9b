"""Control and record messages are replay-safe: an intruder on the fleet's Zenoh network
that floods the run's keys with replays of captured messages, mutated copies and
garbage (2000 messages a second) changes nothing in a lockstep run's record and costs
a realtime run no deadline."""

from __future__ import annotations

import asyncio
import json
import signal
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from fleet_agents.comm.bus import Subscription
from fleet_agents.config import RunConfig, load_config
from fleet_agents.process.agent import _lockstep
from fleet_agents.process.inbox import AsyncInbox
from fleet_agents.wire.messages import Ack, Tick
from orchestrator.inprocess import run_inprocess
from tests.procs import children, spawn

ROOT = Path(__file__).resolve().parent.parent
PAPER = ROOT / "configs" / "paper.yaml"
FILES = ("telemetry.csv", "telemetry_v0.csv", "channel.csv")


def _quiet(_text: str) -> None:
    pass


def _status(run_dir: Path) -> dict[str, Any]:
    try:
        status: dict[str, Any] = json.loads((run_dir / "status.json").read_text())
    except (OSError, ValueError):
        return {}
    return status


def _flooded_run(run_dir: Path, sets: list[str]) -> tuple[dict[str, Any], dict[str, int]]:
    """``fleet run`` on the process engine with the flooder on its network from the
    moment the fleet runs; returns the run's summary and the flooder's counts."""
    args = [a for s in sets for a in ("--set", s)]
    with children() as procs:
        run = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "orchestrator.cli",
                "run",
                str(PAPER),
                "--out",
                str(run_dir),
                *args,
            ],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
            text=True,
            start_new_session=True,
        )
        procs.append(run)  # type: ignore[arg-type]
        deadline = time.monotonic() + 60
        status = _status(run_dir)
        while status.get("state") != "running" or "endpoint" not in status:
            assert run.poll() is None, run.stderr.read() if run.stderr else ""
            assert time.monotonic() < deadline, "the run did not start in 60 s"
            time.sleep(0.005)
            status = _status(run_dir)
        flooder = spawn(
            procs,
            "tests.peers.flooder",
            ["--endpoint", status["endpoint"], "--run", status["run_id"], "--rate", "2000"],
        )
        assert flooder.stdout is not None
        assert json.loads(flooder.stdout.readline()) == {"ready": True}
        assert run.wait(timeout=180) == 0, run.stderr.read() if run.stderr else ""
        flooder.send_signal(signal.SIGTERM)
        out, _ = flooder.communicate(timeout=30)
    counts: dict[str, int] = json.loads(out.strip().splitlines()[-1])
    summary: dict[str, Any] = json.loads((run_dir / "summary.json").read_text())
    return summary, counts


class _Agent:
    """A stand-in for the agent the lockstep loop drives: payloads name ticks."""

    def __init__(self, config: RunConfig, ticks: dict[bytes, Tick]) -> None:
        self.config, self.vehicle, self.stopping = config, 1, False
        self.ticks, self.held, self.ran = ticks, set[tuple[int, int]](), list[int]()
        self.stale = 0
        self._last = 4

    @property
    def last_sample(self) -> int:
        return self._last

    def subscriptions(self) -> list[str]:
        return []

    def listen(self, subscribe: Callable[[str], Subscription]) -> None:
        pass

    def hello(self) -> None:
        pass

    def handle(self, key: str, payload: bytes) -> Tick | None:
        return self.ticks.get(payload)

    def missing(self, tick: Tick) -> int:
        return sum(1 for e in tick.expected if e not in self.held)

    def barrier_met(self, tick: Tick) -> bool:
        return self.missing(tick) == 0

    def stale_tick(self) -> None:
        self.stale += 1

    def sample(self, k: int, missing: int = 0, now: float | None = None) -> Ack:
        self.ran.append(k)
        self._last = k
        return Ack(vehicle=1, sample=k, sent_seq=None, missing=missing)

    def ack(self, ack: Ack) -> None:
        pass


def test_a_replayed_old_tick_does_not_replace_the_tick_an_agent_waits_on() -> None:
    """Tick 5 waits on a message; a replay of tick 3 arrives: the agent must still run 5
    (once its message is there), not drop it for the stale one; a copy of tick 5 neither
    restarts its barrier nor runs it twice."""
    config = load_config(PAPER, ["run.tick_timeout_s=60"])
    ticks = {
        b"5": Tick(sample=5, time_s=5.0, expected=((2, 7),)),
        b"3": Tick(sample=3, time_s=3.0, expected=()),
    }
    agent = _Agent(config, ticks)

    async def drive() -> None:
        inbox = AsyncInbox(asyncio.get_running_loop())
        loop = asyncio.create_task(_lockstep(agent, inbox))  # type: ignore[arg-type]
        for payload in (b"5", b"3", b"5"):
            inbox.push("tick", payload)
            await asyncio.sleep(0.02)
        assert agent.ran == []  # tick 5 still waits for (2, 7)
        agent.held.add((2, 7))
        inbox.push("other", b"-")  # anything that wakes the loop
        await asyncio.sleep(0.05)
        agent.stopping = True
        inbox.push("other", b"-")
        await asyncio.wait_for(loop, 5)

    asyncio.run(drive())
    assert agent.ran == [5]
    assert agent.stale == 2  # the old tick and the copy of the pending one


@pytest.mark.zenoh
@pytest.mark.slow
def test_a_flood_of_replays_changes_nothing_in_a_lockstep_record(tmp_path: Path) -> None:
    sets = ["run.samples=150"]
    clean = tmp_path / "clean"
    run_inprocess(
        load_config(PAPER, [*sets, "run.engine=inprocess"]), clean, log=_quiet, figures=False
    )
    summary, counts = _flooded_run(tmp_path / "flooded", sets)
    # the flood was real: replays, mutations and garbage while the fleet ran
    assert counts.get("captured", 0) > 500
    assert min(counts.get(k, 0) for k in ("replay", "mutated", "garbage")) > 100
    for name in FILES:
        assert (tmp_path / "flooded" / name).read_bytes() == (clean / name).read_bytes(), name
    assert summary["recorder_duplicates"] > 0  # replays arrived, and were dropped
    assert summary["recorder_rejected"] > 0  # so did garbage and mutated copies
    assert summary["barrier_missing"] == 0


@pytest.mark.zenoh
@pytest.mark.slow
def test_a_flood_costs_a_realtime_run_no_deadline(tmp_path: Path) -> None:
    sets = ["run.samples=50", "run.clock=realtime", "run.time_scale=10", "faults=[]"]
    summary, counts = _flooded_run(tmp_path / "flooded", sets)
    assert min(counts.get(k, 0) for k in ("replay", "mutated", "garbage")) > 300
    assert summary["samples_completed"] == 50
    assert summary["telemetry_rows"] == 250
    assert summary["deadline_misses"] == 0
    assert summary["substitutions"] == []
