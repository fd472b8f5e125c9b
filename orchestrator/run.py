"""Launch, supervise, clock and record a fleet: what ``fleet run`` does.

The orchestrator hosts an embedded Zenoh router on a free loopback port, writes the
resolved config into the run folder, and starts V0 and one agent process per vehicle
(each in its own session, output to ``logs/``). It waits for every process's Hello (no
fixed sleeps), then clocks the run:

- ``lockstep``: for each sample, ``Tick(k, expected)`` names the messages sent during
  k-1; the orchestrator waits for every responsive process's ack of k, at most
  ``tick_timeout_s``. A process that misses the deadline stops being waited for until it
  acks again. A process that dies is reported (exit code, log tail) and the run goes on
  without it.
- ``realtime``: ``Tick(0)`` starts every process's own timer; the orchestrator waits for
  the last sample's acks (or the run's duration plus a margin).

Whatever happens (the end, a failure, Ctrl-C), it asks every child to shut down,
terminates and then kills the ones still alive, and writes the record.
"""

from __future__ import annotations

import asyncio
import contextlib
import os
import secrets
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

import numpy as np
import psutil

from fleet_agents.comm.bus import FleetKeys
from fleet_agents.config import RunConfig
from fleet_agents.errors import RunError
from fleet_agents.wire.codec import Codec
from fleet_agents.wire.messages import Ack, Hello, Shutdown, Tick
from orchestrator.inprocess import run_inprocess
from orchestrator.process_faults import process_actions
from orchestrator.record import Recorder
from orchestrator.router import EmbeddedRouter
from orchestrator.runfolder import (
    Progress,
    RunOutcome,
    base_meta,
    draw_figures,
    finish_record,
    start_folder,
    write_status,
)

__all__ = ["RunError", "RunOutcome", "default_run_dir", "run_fleet"]


@dataclass
class _Child:
    name: str
    vehicle: int
    proc: subprocess.Popen[bytes]
    log: Path
    reported: bool = False

    def tail(self, lines: int = 15) -> str:
        try:
            text = self.log.read_text(encoding="utf-8", errors="replace")
        except OSError:
            return ""
        return "\n".join(text.strip().splitlines()[-lines:])


def default_run_dir(config: RunConfig, root: Path = Path("runs")) -> Path:
    stamp = datetime.now(UTC).strftime("%Y%m%d-%H%M%S")
    return root / f"{config.run.name}-{stamp}-{secrets.token_hex(2)}"


class _Fleet:
    def __init__(
        self,
        config: RunConfig,
        run_dir: Path,
        progress: Progress | None,
        log: Callable[[str], None],
        port: int | None = None,
        listen: str = "127.0.0.1",
        remote: frozenset[int] = frozenset(),
    ) -> None:
        self.config = config
        self.port = port
        self.listen = listen
        self.remote = remote
        self.run_dir = run_dir
        self.progress = progress
        self.log = log
        self.run_id = f"{config.run.name}-{secrets.token_hex(3)}"
        self.keys = FleetKeys(self.run_id)
        self.key = secrets.token_bytes(32)
        settings = config.controller.settings()
        self.codec = Codec(self.key, settings.horizon, settings.limits)
        self.children: list[_Child] = []
        self.crashed: list[dict[str, Any]] = []
        self.interrupted = False
        self.completed = 0
        self.endpoint = ""
        self._rss: dict[str, int] = {}
        self._cpu: dict[str, float] = {}
        self._cpu_ready: dict[str, float] = {}
        self._last_resources = 0.0
        self._procs: dict[str, psutil.Process] = {}
        self._self_ready: tuple[float, float] | None = None
        self._stop_requested = False
        self.sim_s = 0.0

    # -- processes --------------------------------------------------------------------

    def _spawn(self, endpoint: str, public_endpoint: str) -> None:
        logs = self.run_dir / "logs"
        logs.mkdir(parents=True, exist_ok=True)
        env = dict(
            os.environ,
            FLEET_KEY=self.key.hex(),
            PYTHONUNBUFFERED="1",
            FLEET_PARENT_PID=str(os.getpid()),
        )
        env.setdefault("RUST_LOG", "error")
        # a hundred single-threaded processes share two cores: no BLAS thread pools, and
        # few malloc arenas for Zenoh's runtime threads (each one costs resident memory)
        for name in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
            env.setdefault(name, "1")
        env.setdefault("MALLOC_ARENA_MAX", "2")
        cfg_path = str(self.run_dir / "config.json")
        roles = [("v0", 0)] + [("agent", v) for v in range(1, self.config.fleet.vehicles + 1)]
        for vehicle in sorted(self.remote):
            self.log(
                f"waiting for vehicle {vehicle} from another host: copy {cfg_path} there and "
                f"run\n  FLEET_KEY={self.key.hex()} python -m fleet_agents agent --config "
                f"config.json --run {self.run_id} --endpoint {public_endpoint} --vehicle {vehicle}"
            )
        for role, vehicle in roles:
            if vehicle in self.remote:
                continue
            name = "v0" if role == "v0" else f"agent-{vehicle}"
            log = logs / f"{name}.log"
            with log.open("wb") as out:
                proc = subprocess.Popen(
                    [
                        sys.executable,
                        "-m",
                        "fleet_agents",
                        role,
                        "--config",
                        cfg_path,
                        "--run",
                        self.run_id,
                        "--endpoint",
                        endpoint,
                        "--vehicle",
                        str(vehicle),
                    ],
                    stdout=out,
                    stderr=subprocess.STDOUT,
                    stdin=subprocess.DEVNULL,
                    start_new_session=True,
                    env=env,
                )
            self.children.append(_Child(name, vehicle, proc, log))

    def _check_children(self, recorder: Recorder) -> set[int]:
        """Report children that exited; returns the vehicles that are gone."""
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

    def _stop_children(self, shutdown: Callable[[], None]) -> None:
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

    # -- the run ----------------------------------------------------------------------

    async def run(self) -> RunOutcome:
        cfg = self.config
        router = EmbeddedRouter(host=self.listen, port=self.port).start()  # before any file
        start_folder(cfg, self.run_dir)
        self._status("starting")
        t0 = time.monotonic()
        loop = asyncio.get_running_loop()
        task = asyncio.current_task()
        # Ctrl-C and SIGTERM stop the run (children stopped, record kept); signal
        # handlers exist only in the main thread (a library caller may run us elsewhere)
        if task is not None and threading.current_thread() is threading.main_thread():

            def request_stop() -> None:
                self._stop_requested = True
                task.cancel()

            for sig in (signal.SIGINT, signal.SIGTERM):
                loop.add_signal_handler(sig, request_stop)
        queue: asyncio.Queue[Ack | Hello] = asyncio.Queue()

        def enqueue(msg: Ack | Hello) -> None:
            loop.call_soon_threadsafe(queue.put_nowait, msg)

        self.endpoint = router.endpoint
        bus = router.bus()
        recorder = Recorder(bus, self.keys, self.codec, on_ack=enqueue, on_hello=enqueue)
        recorder.event(
            "run_started",
            run_id=self.run_id,
            endpoint=router.endpoint,
            vehicles=cfg.fleet.vehicles,
            samples=cfg.run.samples,
            clock=cfg.run.clock,
        )

        def shutdown() -> None:
            reason = "interrupted" if self.interrupted else "run complete"
            bus.publish(self.keys.control("shutdown"), self.codec.encode(Shutdown(reason=reason)))

        for rule in cfg.chaos:
            recorder.event("chaos_scheduled", rule=rule.model_dump(mode="json"))
        for fault in cfg.faults:
            recorder.event("fault_scheduled", fault=fault.model_dump(mode="json"))
        try:
            self._spawn(router.endpoint, router.public_endpoint)
            await self._await_ready(queue, recorder)
            recorder.event("fleet_ready", wall_s=round(time.monotonic() - t0, 3))
            self._resources(force=True)
            self._cpu_ready = dict(self._cpu)  # start-up (imports) is not per-sample cost
            self._self_ready = (time.monotonic(), _own_cpu())
            self._status("running")
            if cfg.run.clock == "lockstep":
                await self._lockstep(queue, recorder, bus)
            else:
                await self._realtime(queue, recorder, bus)
            recorder.event("run_finished", samples=self.completed)
        except (asyncio.CancelledError, KeyboardInterrupt):
            self.interrupted = True
            recorder.event("run_interrupted", samples=self.completed)
            self.log("interrupted: stopping every process and writing the partial record")
        finally:
            for child in self.children:  # exits from here on are the shutdown, not crashes
                if child.proc.poll() is None:
                    child.reported = True
            self._check_children(recorder)
            self._resources(force=True)
            self._stop_children(shutdown)
            summary = finish_record(recorder, self.run_dir, cfg, self._meta(time.monotonic() - t0))
            bus.close()
            router.close()
            self._status("interrupted" if self.interrupted else "done")
        draw_figures(self.run_dir, summary, self.log)
        if self.interrupted:
            raise KeyboardInterrupt
        return RunOutcome(self.run_dir, summary, self.crashed)

    def _resources(self, force: bool = False) -> None:
        """Sample the children's memory (max RSS) and CPU time, at most once a second."""
        now = time.monotonic()
        if not force and now - self._last_resources < 1.0:
            return
        self._last_resources = now
        for child in self.children:
            try:
                proc = self._procs.get(child.name)
                if proc is None:  # one handle per child: psutil caches what it can
                    proc = self._procs[child.name] = psutil.Process(child.proc.pid)
                self._rss[child.name] = max(self._rss.get(child.name, 0), proc.memory_info().rss)
                cpu = proc.cpu_times()
                self._cpu[child.name] = cpu.user + cpu.system
            except (psutil.NoSuchProcess, psutil.AccessDenied, psutil.ZombieProcess):
                continue

    def _resource_summary(self) -> dict[str, Any]:
        agents = [n for n in self._rss if n.startswith("agent-")]
        agent_cpu = sum(self._cpu.get(n, 0.0) - self._cpu_ready.get(n, 0.0) for n in agents)
        agent_samples = self.completed * len(agents)
        mb = 1024 * 1024  # the *_mb figures are MiB
        return {
            "agent_rss_max_mb": max((self._rss[n] for n in agents), default=0) / mb,
            "agent_rss_median_mb": float(np.median([self._rss[n] for n in agents])) / mb
            if agents
            else 0.0,
            "v0_rss_max_mb": self._rss.get("v0", 0) / mb,
            "agent_cpu_s": agent_cpu,
            "agent_startup_cpu_s": sum(self._cpu_ready.get(n, 0.0) for n in agents),
            "cpu_ms_per_agent_sample": 1e3 * agent_cpu / agent_samples if agent_samples else None,
            # the orchestrator (router, recorder, supervision) from readiness to the end,
            # in percent of one core
            "orchestrator_cpu_pct": None
            if self._self_ready is None
            else 100.0
            * (_own_cpu() - self._self_ready[1])
            / max(time.monotonic() - self._self_ready[0], 1e-9),
        }

    def _status(self, state: str) -> None:
        write_status(
            self.run_dir,
            self.config,
            state,
            self.completed,
            run_id=self.run_id,
            endpoint=self.endpoint,
            children={c.name: c.proc.pid for c in self.children},
        )

    def _meta(self, wall_s: float) -> dict[str, Any]:
        cfg = self.config
        return {
            **base_meta(cfg, self.run_id, self.completed, wall_s),
            "sim_s": self.sim_s,
            "interrupted": self.interrupted,
            "crashed": [{k: v for k, v in c.items() if k != "log_tail"} for c in self.crashed],
            **self._resource_summary(),
        }

    async def _await_ready(self, queue: asyncio.Queue[Ack | Hello], recorder: Recorder) -> None:
        want = {c.vehicle for c in self.children} | set(self.remote)
        seen: set[int] = set()
        deadline = time.monotonic() + self.config.run.startup_timeout_s
        while seen < want:
            left = deadline - time.monotonic()
            if left <= 0:
                raise RunError(
                    f"startup timed out: no Hello from {sorted(want - seen)} within "
                    f"{self.config.run.startup_timeout_s} s"
                )
            try:
                msg = await self._next(queue, min(left, 0.5))
                if isinstance(msg, Hello):
                    seen.add(msg.vehicle)
            except TimeoutError:
                pass
            gone = self._check_children(recorder)
            if gone & (want - seen):
                child = next(c for c in self.children if c.vehicle in gone)
                raise RunError(
                    f"{child.name} exited during startup (code "
                    f"{child.proc.returncode}):\n{child.tail()}"
                )

    async def _lockstep(
        self, queue: asyncio.Queue[Ack | Hello], recorder: Recorder, bus: Any
    ) -> None:
        cfg = self.config
        every = {c.vehicle for c in self.children} | set(self.remote)
        responsive = set(every)
        expected: tuple[tuple[int, int], ...] = ()
        start = time.monotonic()
        for k in range(cfg.run.samples):
            responsive = self._process_faults(k, responsive, recorder)
            gone = self._check_children(recorder)
            responsive -= gone
            if not (responsive - {0}):
                raise RunError("every agent is gone: the run cannot go on")
            tick = Tick(sample=k, time_s=k * cfg.run.sample_period_s, expected=expected)
            bus.publish(self.keys.control("tick"), self.codec.encode(tick))
            acks: dict[int, Ack] = {}
            deadline = time.monotonic() + cfg.run.tick_timeout_s
            while not responsive <= set(acks):
                left = deadline - time.monotonic()
                if left <= 0:
                    late = sorted(responsive - set(acks))
                    recorder.event("ack_timeout", sample=k, vehicles=late)
                    responsive -= set(late)
                    break
                try:
                    msg = await self._next(queue, min(left, 0.25))
                except TimeoutError:
                    responsive -= self._check_children(recorder)
                    continue
                if isinstance(msg, Ack):
                    if msg.sample == k:
                        acks[msg.vehicle] = msg
                    if msg.vehicle in every - responsive and msg.vehicle not in self._gone():
                        responsive.add(msg.vehicle)  # it is back
                        recorder.event("responsive_again", sample=k, vehicle=msg.vehicle)
            expected = tuple(
                sorted((v, a.sent_seq) for v, a in acks.items() if a.sent_seq is not None)
            )
            self.completed = k + 1
            self.sim_s = time.monotonic() - start
            self._resources()
            if k % 10 == 9:
                self._status("running")
            if self.progress:
                self.progress(k + 1, cfg.run.samples)

    def _process_faults(self, k: int, responsive: set[int], recorder: Recorder) -> set[int]:
        """Carry out the config's kill and stop faults due before tick ``k`` (lockstep:
        at a sample boundary, after every ack of k - 1); returns who to wait for."""
        signals = {"kill": signal.SIGKILL, "stop": signal.SIGSTOP, "cont": signal.SIGCONT}
        out = set(responsive)
        for act in process_actions(self.config.faults, k):
            child = next((c for c in self.children if c.vehicle == act.vehicle), None)
            if child is None or child.proc.poll() is not None:
                continue  # remote, or already gone
            if act.action == "kill":
                child.reported = True  # an exit on purpose, not a crash
            os.kill(child.proc.pid, signals[act.action])
            if act.action == "kill":
                child.proc.wait(timeout=10)
            if act.action == "cont":
                out.add(act.vehicle)
            else:
                out.discard(act.vehicle)
            event = act.event(k)
            if event is not None:
                recorder.add(event)
        return out

    async def _next(self, queue: asyncio.Queue[Ack | Hello], timeout: float) -> Ack | Hello:
        """The next message (TimeoutError after ``timeout`` s); CancelledError once a
        stop was requested. The flag makes a stop stick: Python 3.11's ``wait_for``
        swallows a cancellation that arrives just as the item does, and the run would
        go on (the likely cause of a Ctrl-C test that hung, rarely, under load)."""
        if self._stop_requested:
            raise asyncio.CancelledError
        msg = await asyncio.wait_for(queue.get(), timeout=timeout)
        if self._stop_requested:
            raise asyncio.CancelledError
        return msg

    def _gone(self) -> set[int]:
        return {c.vehicle for c in self.children if c.proc.poll() is not None}

    async def _realtime(
        self, queue: asyncio.Queue[Ack | Hello], recorder: Recorder, bus: Any
    ) -> None:
        cfg = self.config
        run = cfg.run
        bus.publish(self.keys.control("tick"), self.codec.encode(Tick(sample=0, time_s=0.0)))
        start = time.monotonic()
        duration = run.samples * run.sample_period_s / run.time_scale
        deadline = time.monotonic() + duration + max(10.0, 0.2 * duration)
        last = run.samples - 1
        done: set[int] = set()
        progress: dict[int, int] = {}
        every = {c.vehicle for c in self.children} | set(self.remote)
        gone, polled = self._gone(), time.monotonic()
        while not (every - gone) <= done:
            if time.monotonic() - polled > 0.25:  # a hundred acks a second: poll 4 times
                gone, polled = self._gone(), time.monotonic()
            left = deadline - time.monotonic()
            if left <= 0:
                recorder.event("realtime_timeout", waiting_for=sorted(every - done))
                break
            try:
                msg = await self._next(queue, min(left, 0.25))
            except TimeoutError:
                self._check_children(recorder)
                continue
            if isinstance(msg, Ack):
                progress[msg.vehicle] = max(progress.get(msg.vehicle, -1), msg.sample)
                if msg.sample >= last:
                    done.add(msg.vehicle)
                self.completed = min(progress.values()) + 1 if progress else 0
                self.sim_s = time.monotonic() - start
                self._resources()
                if self.progress:
                    self.progress(self.completed, run.samples)


def _own_cpu() -> float:
    """CPU time of this process, every thread (the router's included) (s)."""
    times = os.times()
    return times.user + times.system


def run_fleet(
    config: RunConfig,
    run_dir: Path,
    progress: Progress | None = None,
    log: Callable[[str], None] = print,
    port: int | None = None,
    listen: str = "127.0.0.1",
    remote: frozenset[int] = frozenset(),
) -> RunOutcome:
    """Run a whole fleet (blocking) on the engine its config names (``run.engine``);
    raises :class:`RunError` if it cannot start, and ``KeyboardInterrupt`` after writing
    the partial record when interrupted."""
    if run_dir.exists() and any(run_dir.iterdir()):
        raise RunError(f"{run_dir}: the run folder exists and is not empty; choose another --out")
    if config.run.engine == "inprocess":
        if remote:
            raise RunError(
                "--remote: the inprocess engine runs every vehicle here, got remote ones"
            )
        return run_inprocess(config, run_dir, progress, log)
    timed = sorted({f.kind for f in config.faults if f.kind in ("kill", "stop")})
    if timed and config.run.clock != "lockstep":
        raise RunError(
            f"faults: {', '.join(timed)} faults act at sample boundaries: expected the "
            f"lockstep clock or the inprocess engine, got clock {config.run.clock}"
        )
    bad = sorted(v for v in remote if not 1 <= v <= config.fleet.vehicles)
    if bad:
        raise RunError(f"--remote: expected vehicle ids in 1..{config.fleet.vehicles}, got {bad}")
    return asyncio.run(_Fleet(config, run_dir, progress, log, port, listen, remote).run())
