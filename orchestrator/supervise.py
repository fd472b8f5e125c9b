"""The fleet's child processes: start them, watch them, signal them, stop them all.

Each agent is forked from a warm server that has imported everything an agent runs
(:mod:`orchestrator.warm`, :mod:`fleet_agents.process.preload`) and runs what
``python -m fleet_agents agent ...`` runs, in its own session (so a signal to its group
reaches nothing else), output to ``logs/<name>.log``. (An agent on another host is
started by hand with that command.) A child that
exits on its own is reported once (exit code and log tail) and the run goes on without
it; :meth:`Supervisor.stop` asks every child to shut down, then SIGTERMs and SIGKILLs the
process groups still alive, so nothing outlives a run.
"""

from __future__ import annotations

import contextlib
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from fleet_agents.__main__ import main as agent_main
from fleet_agents.process.agent import running
from orchestrator.record import Recorder
from orchestrator.warm import WarmChild, server_pid, stop_server, warm_context

__all__ = ["Child", "Supervisor", "agent_environment", "parent_alive", "watched_parent"]

AGENT_PRELOAD = ("fleet_agents.process.preload",)
"""What the warm server of local agents imports before it forks them."""

_IMPORT_TIME = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS", "MALLOC_ARENA_MAX")
"""Environment read when a library loads (in the server, not in the forked agent)."""


def watched_parent() -> int | None:
    """The process whose death must end this run (``FLEET_PARENT_PID``: a sweep sets it
    for its runs, a run for its agents), or None."""
    try:
        pid = int(os.environ.get("FLEET_PARENT_PID", "0"))
    except ValueError:
        return None
    return pid if pid > 0 and pid != os.getpid() else None


def parent_alive(pid: int) -> bool:
    """Whether process ``pid`` still runs (a zombie does not)."""
    return running(pid)


@dataclass
class Child:
    name: str
    vehicle: int
    proc: subprocess.Popen[bytes] | WarmChild
    log: Path
    reported: bool = False

    def tail(self, lines: int = 15) -> str:
        try:
            text = self.log.read_text(encoding="utf-8", errors="replace")
        except OSError:
            return ""
        return "\n".join(text.strip().splitlines()[-lines:])


def agent_environment(key: bytes) -> dict[str, str]:
    """The environment of a fleet process: the fleet key, the parent to watch, and
    single-threaded numerics (a hundred processes share two cores: no BLAS thread
    pools, few malloc arenas for Zenoh's runtime threads, each costing resident memory)."""
    env = dict(
        os.environ,
        FLEET_KEY=key.hex(),
        PYTHONUNBUFFERED="1",
        FLEET_PARENT_PID=str(os.getpid()),
    )
    env.setdefault("RUST_LOG", "error")
    for name in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
        env.setdefault(name, "1")
    env.setdefault("MALLOC_ARENA_MAX", "2")
    return env


@dataclass
class Supervisor:
    """The children of one run, with their logs under ``logs``."""

    logs: Path
    log: Callable[[str], None]
    children: list[Child] = field(default_factory=list)
    crashed: list[dict[str, Any]] = field(default_factory=list)

    def start(
        self, name: str, vehicle: int, args: list[str], env: Mapping[str, str], fork: bool = True
    ) -> None:
        """Start child ``name`` running ``python -m fleet_agents *args`` in its own session:
        forked from the warm server (``fork``; what that command runs, not a new
        interpreter), or that command itself."""
        self.logs.mkdir(parents=True, exist_ok=True)
        log = self.logs / f"{name}.log"
        proc: subprocess.Popen[bytes] | WarmChild
        if fork:
            ctx = warm_context(AGENT_PRELOAD, {k: env[k] for k in _IMPORT_TIME if k in env})
            title = " ".join(["fleet-agent", *args])  # ps shows what runs, not the server's
            proc = WarmChild(ctx, agent_main, (args,), str(log), env, name=name, title=title)
        else:
            with log.open("wb") as out:
                proc = subprocess.Popen(
                    [sys.executable, "-m", "fleet_agents", *args],
                    stdout=out,
                    stderr=subprocess.STDOUT,
                    stdin=subprocess.DEVNULL,
                    start_new_session=True,
                    env=dict(env),
                )
        self.children.append(Child(name, vehicle, proc, log))

    @property
    def forked(self) -> bool:
        """Whether a child was forked from the warm server."""
        return any(isinstance(c.proc, WarmChild) for c in self.children)

    def vehicles(self) -> set[int]:
        """Every vehicle started here."""
        return {c.vehicle for c in self.children}

    def child(self, vehicle: int) -> Child | None:
        return next((c for c in self.children if c.vehicle == vehicle), None)

    def pids(self) -> dict[str, int]:
        """Every child's pid by name, and the warm server's (``forkserver``)."""
        pids = {c.name: c.proc.pid for c in self.children}
        server = server_pid()
        if server is not None and self.forked:
            pids["forkserver"] = server
        return pids

    def gone(self) -> set[int]:
        """The vehicles whose process has exited."""
        return {c.vehicle for c in self.children if c.proc.poll() is not None}

    def check(self, recorder: Recorder) -> set[int]:
        """Report children that exited on their own (once each); returns who is gone."""
        gone = set()
        for child in self.children:
            code = child.proc.poll()
            if code is None:
                continue
            gone.add(child.vehicle)
            if not child.reported:
                child.reported = True
                info = {
                    "process": child.name,
                    "vehicle": child.vehicle,
                    "exit_code": code,
                    "log_tail": child.tail(),
                }
                self.crashed.append(info)
                recorder.event("process_exited", **info)
                self.log(
                    f"{child.name} exited with code {code}; the run goes on without it\n"
                    f"{info['log_tail']}"
                )
        return gone

    def signal(self, vehicle: int, sig: signal.Signals) -> bool:
        """Send ``sig`` to a live child (a SIGKILL is waited for and is not a crash);
        False if there is no such live child (remote, or already gone)."""
        child = self.child(vehicle)
        if child is None or child.proc.poll() is not None:
            return False
        if sig == signal.SIGKILL:
            child.reported = True  # an exit on purpose
        os.kill(child.proc.pid, sig)
        if sig == signal.SIGKILL:
            child.proc.wait(timeout=10)
        return True

    def expect_exits(self) -> None:
        """From here on, exits are the shutdown, not crashes."""
        for child in self.children:
            if child.proc.poll() is None:
                child.reported = True

    def stop(self, shutdown: Callable[[], None]) -> None:
        """Ask every child to stop, then SIGTERM, then SIGKILL the process groups."""
        with contextlib.suppress(Exception):  # the bus may already be gone
            shutdown()
        for sig, grace in ((None, 5.0), (signal.SIGTERM, 3.0), (signal.SIGKILL, 3.0)):
            for child in self.children:
                if sig is not None and child.proc.poll() is None:
                    with contextlib.suppress(ProcessLookupError):
                        os.killpg(child.proc.pid, sig)
            deadline = time.monotonic() + grace
            while time.monotonic() < deadline and any(c.proc.poll() is None for c in self.children):
                time.sleep(0.02)
        for child in self.children:
            child.proc.wait(timeout=5)
        if self.forked:
            stop_server()  # its children are gone: nothing of the run outlives it
