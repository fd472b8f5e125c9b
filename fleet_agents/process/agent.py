"""The agent process of one glider: a thin asyncio shell around the pure core.

It owns a :class:`~fleet_agents.vehicle.Vehicle` (the node that decides, the plant it
drives and the :class:`AcousticShim`, its modem: the only way it hears other vehicles)
and does nothing but I/O around it. Zenoh calls back on its own threads; everything
enters the event loop through one :class:`AsyncInbox`.

Clock modes (``run.clock`` in the config):

- ``lockstep``: the orchestrator publishes ``Tick(k, expected)``; the agent waits until
  it holds every acoustic envelope the tick names (the messages sent during sample
  k-1), or until ``tick_timeout_s`` (the shortfall is reported in
  its ack), then runs sample k and acks. Same config and seed, same records.
- ``realtime``: after ``Tick(0)`` the agent runs sample k at wall time
  ``t0 + k · sample_period_s / time_scale`` on its own timer, with whatever has arrived;
  a sample that ends after the next one should have started is a deadline miss.

Per sample: collect what the modem delivered, measure, control, move, publish the
ground truth (``truth/<id>``, bypassing the shim) and the channel decisions
(``record/channel``), broadcast the state through the shim.
"""

from __future__ import annotations

import asyncio
import gc
import json
import os
import signal
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

from fleet_agents.comm.bus import Bus, FleetKeys, Subscription
from fleet_agents.comm.shim import AcousticShim
from fleet_agents.comm.zenoh_bus import ZenohBus
from fleet_agents.config import RunConfig
from fleet_agents.process.inbox import AsyncInbox
from fleet_agents.vehicle import Vehicle
from fleet_agents.wire.codec import Codec, ProtocolError
from fleet_agents.wire.messages import Ack, ChannelRecords, Hello, Shutdown, Tick

__all__ = ["AgentProcess", "ClockedProcess", "run_agent", "serve"]

PROTOCOL = 1


class ClockedProcess(Protocol):
    """What the clock loops drive (an agent; a test's stand-in)."""

    config: RunConfig
    vehicle: int
    stopping: bool

    @property
    def last_sample(self) -> int: ...

    def subscriptions(self) -> list[str]: ...
    def listen(self, subscribe: Callable[[str], Subscription]) -> None: ...
    def hello(self) -> None: ...
    def handle(self, key: str, payload: bytes) -> Tick | None: ...
    def barrier_met(self, tick: Tick) -> bool: ...
    def missing(self, tick: Tick) -> int: ...
    def stale_tick(self) -> None: ...

    def sample(self, k: int, missing: int = 0, now: float | None = None) -> Ack: ...
    def ack(self, ack: Ack) -> None: ...


@dataclass
class _Barrier:
    tick: Tick
    deadline: float


class AgentProcess:
    """One glider's process on a :class:`Bus` (Zenoh in production): I/O only.

    It routes what arrives (envelopes and chaos to the modem, ticks), runs
    each sample through its :class:`Vehicle` (node, plant and modem: the same code the
    in-process engine runs) and publishes what the sample produced.
    """

    def __init__(self, config: RunConfig, run_id: str, vehicle: int, key: bytes, bus: Bus) -> None:
        self.config = config
        self.vehicle = vehicle
        self.keys = FleetKeys(run_id)
        self.bus = bus
        settings = config.controller.settings()
        self.codec = Codec(key, settings.horizon, settings.limits)
        self.shim = AcousticShim.for_vehicle(bus, self.keys, self.codec, config, vehicle)
        self.station = Vehicle(config, vehicle, self.codec, self.shim)
        self.stopping = False

    @property
    def last_sample(self) -> int:
        return self.station.last_sample

    # -- message handling ---------------------------------------------------------------

    def subscriptions(self) -> list[str]:
        keys = self.keys
        return [*self.shim.subscriptions, keys.control("tick"), keys.control("shutdown")]

    def listen(self, subscribe: Callable[[str], Subscription]) -> None:
        """The modem's spatial cells, subscribed through ``subscribe`` (moved by the
        modem as the glider moves)."""
        self.shim.listen(subscribe, self.station.plant.position)

    def hello(self) -> None:
        self.bus.publish(
            self.keys.control("hello"),
            self.codec.encode(
                Hello(role="agent", vehicle=self.vehicle, pid=os.getpid(), protocol=PROTOCOL)
            ),
        )

    def handle(self, key: str, payload: bytes) -> Tick | None:
        """Route one payload; returns a tick when one arrives."""
        if key == self.keys.chaos or key.startswith(self.keys.acoustic_all[:-1]):
            self.shim.on_payload(key, payload)
            return None
        try:
            msg = self.codec.decode(payload)
        except ProtocolError:
            self.shim.stats["control_rejected"] += 1
            return None
        if isinstance(msg, Tick):
            return msg
        elif isinstance(msg, Shutdown):
            self.stopping = True
        return None

    def barrier_met(self, tick: Tick) -> bool:
        return self.missing(tick) == 0

    def stale_tick(self) -> None:
        """Count a tick dropped as stale (a replay, or a copy of the pending one)."""
        self.shim.stats["control_stale"] += 1

    def missing(self, tick: Tick) -> int:
        """The messages ``tick`` names that this modem is sure to hear and has not yet."""
        shim = self.shim
        cells = tick.cells or [None] * len(tick.expected)
        return sum(
            1
            for (s, q), cell in zip(tick.expected, cells, strict=True)
            if s != self.vehicle and shim.awaits(cell) and not shim.holds(s, q)
        )

    # -- one sample ---------------------------------------------------------------------

    def sample(self, k: int, missing: int = 0, now: float | None = None) -> Ack:
        """Run sample ``k`` at simulated time ``now`` (default ``k · sample_period_s``,
        the lockstep time; realtime passes the time actually elapsed); publishes its
        telemetry, events and channel decisions and returns its ack (see :meth:`ack`)."""
        out = self.station.sample(k, now)
        publish, encode, keys = self.bus.publish, self.codec.encode, self.keys
        publish(keys.truth(self.vehicle), encode(out.telemetry))
        for event in out.events:
            publish(keys.record("events"), encode(event))
        # every decision goes to the recorder, in messages of at most 256 rows (far below
        # 64 KiB); our own trusted rows skip validation here (the recorder validates them)
        records = out.records
        batches = 0
        for start in range(0, len(records), 256):
            rows = tuple(r.row() for r in records[start : start + 256])
            batch = ChannelRecords.model_construct(
                receiver=self.vehicle, sample=k, rows=rows, part=start // 256
            )
            publish(keys.record("channel"), encode(batch))
            batches += 1
        return Ack(
            vehicle=self.vehicle,
            sample=k,
            sent_seq=out.sent_seq,
            sent_cell=out.sent_cell,
            missing=min(missing, 256),
            records=min(1 + len(out.events) + batches, 65535),
        )

    def ack(self, ack: Ack) -> None:
        self.bus.publish(self.keys.control(f"ack/{self.vehicle}"), self.codec.encode(ack))


async def _lockstep(agent: ClockedProcess, inbox: AsyncInbox) -> None:
    # half the orchestrator's wait: a shortfall ack must still reach it in time
    timeout = agent.config.run.tick_timeout_s / 2
    barrier: _Barrier | None = None
    while not agent.stopping:
        wait = 0.5 if barrier is None else max(0.0, barrier.deadline - time.monotonic())
        await inbox.wait(wait)
        for key, payload in inbox.drain():
            tick = agent.handle(key, payload)
            if tick is None:
                continue
            # only a tick of a sample ahead of everything seen: a replayed old tick (or a
            # copy of the pending one) neither runs a sample again nor moves the barrier;
            # and none that names this vehicle stopped (queued while it was: it coasts)
            if (
                tick.sample <= agent.last_sample
                or (barrier is not None and tick.sample <= barrier.tick.sample)
                or agent.vehicle in tick.frozen
            ):
                agent.stale_tick()
                continue
            barrier = _Barrier(tick, time.monotonic() + timeout)
        if barrier is not None and (
            agent.barrier_met(barrier.tick) or time.monotonic() >= barrier.deadline
        ):
            if barrier.tick.sample > agent.last_sample:  # never run a sample twice
                agent.ack(agent.sample(barrier.tick.sample, missing=agent.missing(barrier.tick)))
            barrier = None


async def _realtime(agent: ClockedProcess, inbox: AsyncInbox) -> None:
    """Sample k at ``t0 + k · period``: sleep until then, take everything that arrived."""
    run = agent.config.run
    period = run.sample_period_s / run.time_scale
    t0: float | None = None
    while t0 is None and not agent.stopping:
        await inbox.wait(0.5)
        for key, payload in inbox.drain():
            tick = agent.handle(key, payload)
            if tick is not None and t0 is None:
                t0 = time.monotonic() - tick.time_s / run.time_scale
    k = 0
    while t0 is not None and not agent.stopping and k < run.samples:
        behind = int((time.monotonic() - t0) // period) - k
        if behind > 0:  # too late for these samples: skip them, each a deadline miss
            skipped = range(k, min(k + behind, run.samples - 1))
            for j in skipped:
                agent.ack(Ack(vehicle=agent.vehicle, sample=j, deadline_missed=True))
            k = min(k + behind, run.samples - 1)  # caught up to the wall clock
        start = t0 + k * period
        delay = start - time.monotonic()
        if delay > 0:
            await asyncio.sleep(delay)
        for key, payload in inbox.drain():
            agent.handle(key, payload)
        elapsed = max(0.0, (time.monotonic() - t0) * run.time_scale)
        ack = agent.sample(k, now=max(elapsed, k * run.sample_period_s))
        late = time.monotonic() > start + period
        agent.ack(ack.model_copy(update={"deadline_missed": late}))
        k += 1
    while not agent.stopping:  # wait for the orchestrator's shutdown
        await inbox.wait(0.5)
        for key, payload in inbox.drain():
            agent.handle(key, payload)


def running(pid: int) -> bool:
    """Whether process ``pid`` runs (a zombie, dead but not yet reaped, does not)."""
    try:
        with open(f"/proc/{pid}/stat", "rb") as fh:
            return fh.read().rpartition(b")")[2].split()[0] != b"Z"
    except FileNotFoundError:
        return False
    except OSError:  # no /proc: ask the kernel
        try:
            os.kill(pid, 0)
        except ProcessLookupError:
            return False
        except PermissionError:  # it exists, and is not ours to signal
            return True
        return True


async def _watch_parent(proc: ClockedProcess, parent: int) -> None:
    """Stop when the orchestrator that started this process (pid ``parent``) is gone
    (no orphans): when that pid is gone, or when this process's own parent changes (an
    agent started by a plain fork is reparented when its parent dies)."""
    born_of = os.getppid()
    while not proc.stopping:
        if os.getppid() != born_of or not running(parent):
            proc.stopping = True  # every clock loop wakes at least every 0.5 s
        await asyncio.sleep(0.5)


async def serve(make: Callable[[Bus], ClockedProcess], endpoint: str) -> int:
    """Main of an agent process: connect, subscribe, say hello, run the clock;
    returns 0 after the orchestrator's shutdown (or SIGTERM / SIGINT, or the death of
    the orchestrator that started it: ``FLEET_PARENT_PID``)."""
    loop = asyncio.get_running_loop()
    inbox = AsyncInbox(loop, maxsize=65536)
    bus = ZenohBus([endpoint])
    proc: ClockedProcess | None = None
    watchdog: asyncio.Task[None] | None = None
    try:
        proc = make(bus)
        # a real-time loop: what start-up built (modules, models, the controller) lives
        # for the whole run, so the collector stops scanning it at every full collection
        gc.collect()  # (start-up garbage first: frozen cycles would never be freed)
        gc.freeze()
        for expr in proc.subscriptions():
            bus.subscribe(expr, inbox.push)
        proc.listen(lambda expr: bus.subscribe(expr, inbox.push))
        for sig in (signal.SIGTERM, signal.SIGINT):
            loop.add_signal_handler(sig, lambda: setattr(proc, "stopping", True))
        proc.hello()
        parent = int(os.environ.get("FLEET_PARENT_PID", "0"))
        if parent:
            watchdog = asyncio.create_task(_watch_parent(proc, parent))
        if proc.config.run.clock == "lockstep":
            await _lockstep(proc, inbox)
        else:
            await _realtime(proc, inbox)
        return 0
    finally:
        if watchdog is not None:
            watchdog.cancel()
        shim = getattr(proc, "shim", None)
        station = getattr(proc, "station", None)
        if shim is not None:  # the counters, for the log (nothing is dropped silently)
            counters = {
                "shim_stats": dict(shim.stats),
                "inbox_received": inbox.received,
                "inbox_dropped": inbox.dropped,
            }
            if station is not None:  # suspicions, view entries trimmed to fit a frame
                counters["node_stats"] = dict(station.node.stats)
            print(json.dumps(counters), flush=True)
        inbox.close()
        bus.close()


async def run_agent(config: RunConfig, run_id: str, vehicle: int, endpoint: str, key: bytes) -> int:
    """The agent process's main (see :func:`serve`)."""
    return await serve(lambda bus: AgentProcess(config, run_id, vehicle, key, bus), endpoint)
