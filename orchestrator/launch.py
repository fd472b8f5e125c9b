"""Launch, supervise, clock and record a fleet: what ``fleet run`` does.

The orchestrator hosts an embedded Zenoh router on a free loopback port, writes the
resolved config into the run folder, and starts one agent process per vehicle (each
in its own session, output to ``logs/``; V0 is no process: every vehicle computes it).
It waits for every process's Hello (no fixed sleeps), then clocks the run:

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
import secrets
import signal
import threading
import time
from collections.abc import Callable
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from fleet_agents.comm.bus import FleetKeys
from fleet_agents.config import RunConfig
from fleet_agents.errors import RunError
from fleet_agents.process.agent import PROTOCOL
from fleet_agents.wire.codec import Codec
from fleet_agents.wire.messages import Ack, Hello, Shutdown, Tick
from orchestrator.environment import run_environment
from orchestrator.inprocess import run_inprocess
from orchestrator.journal import JOURNAL_NAME
from orchestrator.process_faults import process_actions
from orchestrator.record import Recorder
from orchestrator.resources import ResourceMonitor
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
from orchestrator.supervise import Supervisor, agent_environment, parent_alive, watched_parent

__all__ = ["RunError", "RunOutcome", "default_run_dir", "run_fleet"]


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
        self.supervisor = Supervisor(run_dir / "logs", log)
        self.resources = ResourceMonitor()
        self.interrupted = False
        self.completed = 0
        self.endpoint = ""
        self._stop_requested = False
        self.sim_s = 0.0
        self.frozen: set[int] = set()  # stopped vehicles (named in every tick)
        self.startup_s: float | None = None  # launch to the last Hello

    # -- processes --------------------------------------------------------------------

    def _spawn(self, endpoint: str, public_endpoint: str) -> None:
        env = agent_environment(self.key)
        cfg_path = str(self.run_dir / "config.json")
        for vehicle in sorted(self.remote):
            self.log(
                f"waiting for vehicle {vehicle} from another host: copy {cfg_path} there and "
                f"run\n  FLEET_KEY={self.key.hex()} python -m fleet_agents agent --config "
                f"config.json --run {self.run_id} --endpoint {public_endpoint} --vehicle {vehicle}"
            )
        for vehicle in range(1, self.config.fleet.vehicles + 1):
            if vehicle in self.remote:
                continue
            args = ["--config", cfg_path, "--run", self.run_id, "--endpoint", endpoint]
            self.supervisor.start(
                f"agent-{vehicle}",
                vehicle,
                ["agent", *args, "--vehicle", str(vehicle)],
                env,
                fork=self.config.run.agent_start == "fork",
            )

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
        def request_stop() -> None:
            self._stop_requested = True
            if task is not None:
                task.cancel()

        if task is not None and threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                loop.add_signal_handler(sig, request_stop)
        # a run started by a sweep stops (record kept) when the sweep is gone: no orphans
        parent = watched_parent()
        watchdog = None if parent is None else asyncio.create_task(_watch(parent, request_stop))
        queue: asyncio.Queue[Ack | Hello] = asyncio.Queue()

        def enqueue(msg: Ack | Hello) -> None:
            loop.call_soon_threadsafe(queue.put_nowait, msg)

        self.endpoint = router.endpoint
        bus = router.bus()
        recorder = Recorder(
            bus,
            self.keys,
            self.codec,
            on_ack=enqueue,
            on_hello=enqueue,
            journal=self.run_dir / JOURNAL_NAME,
        )
        recorder.event(
            "run_started",
            run_id=self.run_id,
            endpoint=router.endpoint,
            engine="process",
            n_vehicles=cfg.fleet.vehicles,
            samples=cfg.run.samples,
            clock=cfg.run.clock,
            environment=run_environment(),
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
            self.startup_s = time.monotonic() - t0
            recorder.event("fleet_ready", wall_s=round(self.startup_s, 3))
            self.resources.ready(self.supervisor.children)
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
            self.supervisor.expect_exits()
            self.supervisor.check(recorder)
            self.resources.sample(self.supervisor.children, force=True)
            self.supervisor.stop(shutdown)
            bus.close()  # nothing arrives from here on
            recorder.flush()
            summary = finish_record(recorder, self.run_dir, cfg, self._meta(time.monotonic() - t0))
            if watchdog is not None:
                watchdog.cancel()
            router.close()
            self._status("interrupted" if self.interrupted else "done")
            recorder.close_journal(remove=True)
        draw_figures(self.run_dir, summary, self.log)
        if self.interrupted:
            raise KeyboardInterrupt
        return RunOutcome(self.run_dir, summary, self.supervisor.crashed)

    def _status(self, state: str, sample: int | None = None) -> None:
        """``status.json``; ``sample``: where the fleet is (default: samples completed by
        every vehicle; realtime passes the leading vehicle's, which a stopped one cannot
        hold back)."""
        write_status(
            self.run_dir,
            self.config,
            state,
            self.completed if sample is None else sample,
            self.completed,
            run_id=self.run_id,
            endpoint=self.endpoint,
            children=self.supervisor.pids(),
        )

    def _meta(self, wall_s: float) -> dict[str, Any]:
        cfg = self.config
        return {
            **base_meta(cfg, self.run_id, self.completed, wall_s),
            "sim_s": self.sim_s,
            "startup_s": self.startup_s,
            "interrupted": self.interrupted,
            "crashed": [
                {k: v for k, v in c.items() if k != "log_tail"} for c in self.supervisor.crashed
            ],
            **self.resources.summary(),
        }

    async def _await_ready(self, queue: asyncio.Queue[Ack | Hello], recorder: Recorder) -> None:
        want = self.supervisor.vehicles() | set(self.remote)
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
                    if msg.protocol != PROTOCOL:
                        raise RunError(
                            f"vehicle {msg.vehicle} (pid {msg.pid}) speaks protocol "
                            f"{msg.protocol}: expected {PROTOCOL}, the orchestrator's"
                        )
                    seen.add(msg.vehicle)
            except TimeoutError:
                pass
            gone = self.supervisor.check(recorder)
            if gone & (want - seen):
                child = next(c for c in self.supervisor.children if c.vehicle in gone)
                raise RunError(
                    f"{child.name} exited during startup (code "
                    f"{child.proc.returncode}):\n{child.tail()}"
                )

    async def _lockstep(
        self, queue: asyncio.Queue[Ack | Hello], recorder: Recorder, bus: Any
    ) -> None:
        cfg = self.config
        every = self.supervisor.vehicles() | set(self.remote)
        responsive = set(every)
        expected: tuple[tuple[int, int], ...] = ()
        cells: tuple[tuple[int, int], ...] = ()
        start = time.monotonic()
        for k in range(cfg.run.samples):
            responsive = self._process_faults(k, responsive, recorder)
            gone = self.supervisor.check(recorder)
            responsive -= gone
            if not responsive:
                raise RunError("every agent is gone: the run cannot go on")
            tick = Tick(
                sample=k,
                time_s=k * cfg.run.sample_period_s,
                expected=expected,
                cells=cells,
                frozen=tuple(sorted(self.frozen)),
            )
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
                    responsive -= self.supervisor.check(recorder)
                    continue
                if isinstance(msg, Ack):
                    if msg.sample == k:
                        acks[msg.vehicle] = msg
                    if (
                        msg.vehicle in every - responsive
                        and msg.vehicle not in self.supervisor.gone()
                    ):
                        responsive.add(msg.vehicle)  # it is back
                        recorder.event("responsive_again", sample=k, vehicle=msg.vehicle)
            sent = sorted(
                (v, a.sent_seq, a.sent_cell) for v, a in acks.items() if a.sent_seq is not None
            )
            expected = tuple((v, seq) for v, seq, _ in sent)
            # with spatial cells, where each was sent from: an agent waits for those only
            # that it is sure to hear (all or none: a cell for each, or no cells)
            located = tuple(cell for *_, cell in sent if cell is not None)
            cells = located if len(located) == len(sent) else ()
            await _records_in(recorder, k, acks, cfg.run.tick_timeout_s)
            self.completed = k + 1
            self.sim_s = time.monotonic() - start
            self.resources.sample(self.supervisor.children)
            recorder.flush()
            self._status("running")
            if self.progress:
                self.progress(k + 1, cfg.run.samples)

    def _process_faults(self, k: int, responsive: set[int], recorder: Recorder) -> set[int]:
        """Carry out the config's kill and stop faults due before tick ``k`` (lockstep:
        at a sample boundary, after every ack of k - 1); returns who to wait for."""
        signals = {"kill": signal.SIGKILL, "stop": signal.SIGSTOP, "cont": signal.SIGCONT}
        out = set(responsive)
        for act in process_actions(self.config.faults, k):
            if not self.supervisor.signal(act.vehicle, signals[act.action]):
                continue  # remote, or already gone
            if act.action == "cont":
                out.add(act.vehicle)
                self.frozen.discard(act.vehicle)
            else:
                out.discard(act.vehicle)
                if act.action == "stop":
                    self.frozen.add(act.vehicle)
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

    async def _realtime(
        self, queue: asyncio.Queue[Ack | Hello], recorder: Recorder, bus: Any
    ) -> None:
        cfg = self.config
        run = cfg.run
        bus.publish(self.keys.control("tick"), self.codec.encode(Tick(sample=0, time_s=0.0)))
        start = time.monotonic()
        status_at = 0
        duration = run.samples * run.sample_period_s / run.time_scale
        deadline = time.monotonic() + duration + max(10.0, 0.2 * duration)
        last = run.samples - 1
        done: set[int] = set()
        progress: dict[int, int] = {}
        every = self.supervisor.vehicles() | set(self.remote)
        gone, polled = self.supervisor.gone(), time.monotonic()
        while not (every - gone) <= done:
            if time.monotonic() - polled > 0.25:  # a hundred acks a second: poll 4 times
                gone, polled = self.supervisor.gone(), time.monotonic()
            left = deadline - time.monotonic()
            if left <= 0:
                recorder.event("realtime_timeout", waiting_for=sorted(every - done))
                break
            try:
                msg = await self._next(queue, min(left, 0.25))
            except TimeoutError:
                self.supervisor.check(recorder)
                continue
            if isinstance(msg, Ack):
                progress[msg.vehicle] = max(progress.get(msg.vehicle, -1), msg.sample)
                if msg.sample >= last:
                    done.add(msg.vehicle)
                self.completed = min(progress.values()) + 1 if progress else 0
                lead = max(progress.values()) + 1 if progress else 0
                if lead > status_at:  # the journal and status.json after every sample
                    status_at = lead
                    recorder.flush()
                    self._status("running", sample=lead)
                self.sim_s = time.monotonic() - start
                self.resources.sample(self.supervisor.children)
                if self.progress:
                    self.progress(self.completed, run.samples)


async def _records_in(recorder: Recorder, k: int, acks: dict[int, Ack], timeout: float) -> None:
    """Wait (at most ``timeout``) until every record message each ack of sample ``k``
    counts has arrived. An agent publishes them before its ack, but messages on
    different keys can arrive out of order (measured: about 1 SIGKILL of the
    orchestrator in 20 found a sample's acks journaled without some of its rows), and
    the journal flush and ``status.json`` that follow must not call a sample complete
    without its rows. A shortfall at the timeout is an ``records_late`` event."""
    deadline = time.monotonic() + timeout

    def short() -> list[int]:
        return [v for v, a in acks.items() if recorder.records_of(k, v) < a.records]

    while (late := short()) and time.monotonic() < deadline:
        await asyncio.sleep(0.001)
    if late:
        recorder.event("records_late", sample=k, vehicles=late)


async def _watch(parent: int, stop: Callable[[], None]) -> None:
    while parent_alive(parent):
        await asyncio.sleep(0.5)
    stop()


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
