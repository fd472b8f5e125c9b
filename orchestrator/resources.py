"""What a run's processes cost: memory and CPU time per child, and the orchestrator's
own CPU, for ``summary.json`` and ``fleet bench fleet``.

Memory per agent is reported three ways (the maximum over the run, from
``/proc/PID/smaps_rollup``): RSS counts every page the agent maps, the pages it shares
with its siblings and the warm server included, in every agent; PSS divides each shared
page among the processes that map it (the sum over processes is what the fleet really
uses); USS counts only the agent's private pages (what killing it would free).

The monitor's own cost does not grow with the fleet: CPU times (``/proc/PID/stat``) are
read for every child each second, but ``smaps_rollup``, which makes the kernel walk the
process's page tables, for every child only when the fleet is up and at the end, and in
between for a few children each second, in turn. Read for all 100 agents every second,
it took half of the orchestrator's CPU (sampled with a profiler, 100 agents in real
time), on the cores the agents need.
"""

from __future__ import annotations

import os
import time
from collections.abc import Iterable
from typing import Any

import numpy as np
import psutil

from orchestrator.supervise import Child

__all__ = ["ResourceMonitor"]


def memory(pid: int) -> dict[str, int]:
    """RSS, PSS and USS of process ``pid`` in bytes (``/proc/PID/smaps_rollup``)."""
    fields: dict[str, int] = {}
    with open(f"/proc/{pid}/smaps_rollup", "rb") as fh:
        for line in fh:
            name, _, rest = line.partition(b":")
            if name in _ROLLUP:
                fields[_ROLLUP[name]] = int(rest.split()[0]) * 1024
    return {
        "rss": fields.get("rss", 0),
        "pss": fields.get("pss", 0),
        "uss": fields.get("private_clean", 0) + fields.get("private_dirty", 0),
    }


_ROLLUP = {
    b"Rss": "rss",
    b"Pss": "pss",
    b"Private_Clean": "private_clean",
    b"Private_Dirty": "private_dirty",
}


def _own_cpu() -> float:
    """CPU time of this process, every thread (the router's included) (s)."""
    times = os.times()
    return times.user + times.system


# children whose memory is read per periodic sample (all of them when forced)
_MEMORY_BATCH = 8


class ResourceMonitor:
    """Samples children at most once a second (or when forced): the CPU of every child,
    the memory of every child when forced, else of the next ``_MEMORY_BATCH`` in turn."""

    def __init__(self) -> None:
        self._rss: dict[str, int] = {}
        self._pss: dict[str, int] = {}
        self._uss: dict[str, int] = {}
        self._cpu: dict[str, float] = {}
        self._cpu_ready: dict[str, float] = {}
        self._last = 0.0
        self._procs: dict[str, psutil.Process] = {}
        self._ready: tuple[float, float] | None = None
        self._turn = 0  # where the next periodic memory batch starts

    def sample(self, children: Iterable[Child], force: bool = False) -> None:
        now = time.monotonic()
        if not force and now - self._last < 1.0:
            return
        self._last = now
        listed = list(children)
        if force or len(listed) <= _MEMORY_BATCH:
            measured = range(len(listed))
        else:
            start = self._turn % len(listed)
            measured = range(start, start + _MEMORY_BATCH)
            self._turn = start + _MEMORY_BATCH
        batch = {listed[i % len(listed)].name for i in measured}
        for child in listed:
            try:
                proc = self._procs.get(child.name)
                if proc is None:  # one handle per child: psutil caches what it can
                    proc = self._procs[child.name] = psutil.Process(child.proc.pid)
                cpu = proc.cpu_times()
                self._cpu[child.name] = cpu.user + cpu.system
                if child.name not in batch:
                    continue
                mem = memory(child.proc.pid)
            except (psutil.NoSuchProcess, psutil.AccessDenied, psutil.ZombieProcess, OSError):
                continue
            for store, key in ((self._rss, "rss"), (self._pss, "pss"), (self._uss, "uss")):
                store[child.name] = max(store.get(child.name, 0), mem[key])

    def ready(self, children: Iterable[Child]) -> None:
        """The fleet is up: start-up (imports) is not per-sample cost."""
        self.sample(children, force=True)
        self._cpu_ready = dict(self._cpu)
        self._ready = (time.monotonic(), _own_cpu())

    def summary(self) -> dict[str, Any]:
        """The resource figures of ``summary.json`` (the record adds the CPU per sample
        run, ``cpu_ms_per_agent_sample``, from ``agent_cpu_s``)."""
        agents = [n for n in self._rss if n.startswith("agent-")]
        agent_cpu = sum(self._cpu.get(n, 0.0) - self._cpu_ready.get(n, 0.0) for n in agents)
        mb = 1024 * 1024  # the *_mb figures are MiB
        memory = {}
        for kind, store in (("rss", self._rss), ("pss", self._pss), ("uss", self._uss)):
            values = [store.get(n, 0) for n in agents]
            memory[f"agent_{kind}_max_mb"] = max(values, default=0) / mb
            memory[f"agent_{kind}_median_mb"] = float(np.median(values)) / mb if agents else 0.0
        return {
            **memory,
            "agent_cpu_s": agent_cpu,
            "agent_startup_cpu_s": sum(self._cpu_ready.get(n, 0.0) for n in agents),
            # the orchestrator (router, recorder, supervision) from readiness to the end,
            # in percent of one core
            "orchestrator_cpu_pct": None
            if self._ready is None
            else 100.0
            * (_own_cpu() - self._ready[1])
            / max(time.monotonic() - self._ready[0], 1e-9),
        }
