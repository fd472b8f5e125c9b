"""The agent process of one glider: a thin asyncio shell around the pure core.

It owns a :class:`SimulatedGlider` (truth and sensors), a :class:`VehicleBrain` (the
D-MPC) and an :class:`AcousticShim` (its modem: the only way it hears other vehicles).
Zenoh calls back on its own threads; everything enters the event loop through one
:class:`AsyncInbox`.

Clock modes (``run.clock`` in the config):

- ``lockstep``: the orchestrator publishes ``Tick(k, expected)``; the agent waits until
  it holds every acoustic envelope the tick names (the messages sent during sample
  k-1) and V0's state of k-1, or until ``tick_timeout_s`` (the shortfall is reported in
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
from dataclasses import dataclass, field
from typing import Protocol

import numpy as np

from channel_models import Channel
from fleet_agents.comm.bus import AsyncInbox, Bus, FleetKeys, ZenohBus
from fleet_agents.comm.shim import AcousticShim, ShimRecord
from fleet_agents.config import FaultSpec, RunConfig
from fleet_agents.control.brain import (
    STREAM_SENSOR,
    STREAM_SENSOR_B,
    Broadcast,
    VehicleBrain,
    channel_seed,
    seed_stream,
)
from fleet_agents.control.kinematics import wrap_angle
from fleet_agents.formation.hierarchy import Formation, formation_for
from fleet_agents.health.fdi import FaultDetector, FdiSettings
from fleet_agents.health.membership import Membership
from fleet_agents.simulation import SimulatedGlider, initial_input, initial_poses
from fleet_agents.wire.codec import Codec, ProtocolError, unwrap_position, unwrap_sample
from fleet_agents.wire.messages import (
    Ack,
    ChannelRecords,
    FaultStatus,
    FleetEvent,
    Hello,
    Shutdown,
    StateBroadcast,
    Telemetry,
    Tick,
    V0State,
    VehicleFaultNotice,
)

__all__ = ["AgentProcess", "ClockedProcess", "run_agent", "serve"]

PROTOCOL = 1


class ClockedProcess(Protocol):
    """What the clock loops drive: the agent, and V0."""

    config: RunConfig
    vehicle: int
    stopping: bool
    last_sample: int
    deadline_misses: int
    skipped_to: int

    def subscriptions(self) -> list[str]: ...
    def hello(self) -> None: ...
    def handle(self, key: str, payload: bytes) -> Tick | None: ...
    def barrier_met(self, tick: Tick) -> bool: ...
    def missing(self, tick: Tick) -> int: ...

    def sample(self, k: int, missing: int = 0, now: float | None = None) -> Ack: ...
    def ack(self, ack: Ack) -> None: ...


@dataclass
class _Barrier:
    tick: Tick
    deadline: float
    received_at: float = field(default_factory=time.monotonic)


class AgentProcess:
    """One glider's process logic on a :class:`Bus` (Zenoh in production)."""

    def __init__(self, config: RunConfig, run_id: str, vehicle: int, key: bytes, bus: Bus) -> None:
        self.config = config
        self.vehicle = vehicle
        self.keys = FleetKeys(run_id)
        self.bus = bus
        cfg = config
        settings = cfg.controller.settings()
        self.settings = settings
        self.codec = Codec(key, settings.horizon, settings.limits)
        self.shape = cfg.fleet.shape_for()
        channel = Channel(cfg.channel.params(), channel_seed(cfg.run.seed))
        self._records: list[ShimRecord] = []
        self.shim = AcousticShim(
            bus,
            self.keys,
            self.codec,
            channel,
            vehicle,
            max_message_bytes=cfg.channel.max_message_bytes,
            queue_size=cfg.channel.queue_size,
            on_record=self._records.append,
        )
        for rule in cfg.chaos:
            self.shim.add_chaos(rule)
        reference = cfg.reference_inputs()
        poses = initial_poses(
            self.shape,
            np.asarray(cfg.fleet.v0_start),
            cfg.run.seed,
            np.asarray(cfg.fleet.initial_error_std),
        )
        self.glider = SimulatedGlider(
            poses[vehicle - 1],
            np.asarray(cfg.sensors.noise_std),
            seed_stream(cfg.run.seed, STREAM_SENSOR, vehicle),
        )
        self.brain = VehicleBrain(vehicle, settings, initial_input(reference, settings))
        self.heard: dict[int, Broadcast] = {}
        self._unread: dict[int, tuple[int, StateBroadcast, tuple[float, float]]] = {}
        self._heard_sample: dict[int, int] = {}
        self.v0_states: dict[int, Broadcast] = {}
        # fault tolerance: membership view, hierarchy, local FDI, injected faults
        self.shapes = cfg.shape_set()
        self.membership = Membership(
            vehicle,
            list(range(1, cfg.fleet.vehicles + 1)),
            settings.horizon,
            cfg.membership.suspect_after,
        )
        self.membership.start(0)
        self.faults = [f for f in cfg.faults if f.vehicle == vehicle]
        self.fdi = FaultDetector(
            np.asarray(cfg.sensors.noise_std), FdiSettings(**cfg.fdi.model_dump())
        )
        self._compass_b = seed_stream(cfg.run.seed, STREAM_SENSOR_B, vehicle)
        self._formations: dict[frozenset[int], Formation] = {}
        self.slot, self.leader = vehicle, self.shape.parent(vehicle)
        self.escaping = False
        self.skipped_to = -1
        self._last_actual = self.brain.applied.copy()
        self.v0_sample = -1
        self.deadline_misses = 0
        self.stopping = False
        self.last_sample = -1

    # -- message handling ---------------------------------------------------------------

    def subscriptions(self) -> list[str]:
        keys = self.keys
        return [*self.shim.subscriptions, keys.control("tick"), keys.control("shutdown"), keys.v0]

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
        if isinstance(msg, V0State):
            # kept by sample: sample k may only use V0's state of k-1 (V0 runs in parallel)
            self.v0_states[msg.sample] = Broadcast(
                0, msg.sample, np.array(msg.pose), np.array(msg.profile)
            )
            self.v0_sample = max(self.v0_sample, msg.sample)
        elif isinstance(msg, Tick):
            return msg
        elif isinstance(msg, Shutdown):
            self.stopping = True
        return None

    def barrier_met(self, tick: Tick) -> bool:
        for sender, seq in tick.expected:
            if sender == 0:
                if self.v0_sample < seq:
                    return False
            elif sender != self.vehicle and not self.shim.holds(sender, seq):
                return False
        return True

    def missing(self, tick: Tick) -> int:
        return sum(
            1
            for s, q in tick.expected
            if (s == 0 and self.v0_sample < q)
            or (s not in (0, self.vehicle) and not self.shim.holds(s, q))
        )

    # -- faults ---------------------------------------------------------------------

    def _active(self, kind: str, k: int) -> list[FaultSpec]:
        return [
            f
            for f in self.faults
            if f.kind == kind
            and f.at_sample <= k
            and (f.duration is None or k < f.at_sample + f.duration)
        ]

    def modem_ok(self, k: int) -> bool:
        return not self.escaping and not self._active("modem", k)

    def _recoverable(self, k: int) -> bool:
        faults = self._active("actuator", k) + self._active("compass", k)
        return all(f.recoverable for f in faults)

    def _actual_input(self, k: int, commanded: np.ndarray) -> np.ndarray:
        """What the actuators really do: an injected actuator fault, unless the redundant
        actuator took over (recoverable fault, reconfigured)."""
        u = commanded.copy()
        for f in self._active("actuator", k):
            if f.recoverable and self.fdi.status == FaultStatus.RECONFIGURED:
                continue
            j = "vsw".index(f.channel)
            u[j] = f.value if f.mode == "stuck" else u[j] + f.value
        return u

    def _event(self, k: int, event: str, subject: int, detail: str = "") -> None:
        self.bus.publish(
            self.keys.record("events"),
            self.codec.encode(
                FleetEvent(
                    vehicle=self.vehicle,
                    sample=k,
                    event=event,
                    subject=subject,
                    detail=detail[:200],
                )
            ),
        )

    def formation(self, removed: frozenset[int]) -> Formation:
        if removed not in self._formations:
            self._formations[removed] = formation_for(self.shapes, removed)
        return self._formations[removed]

    def broadcast_of(self, vehicle: int) -> Broadcast | None:
        """The newest state heard from ``vehicle`` (0: V0), or None."""
        unread = self._unread.pop(vehicle, None)
        if unread is not None:
            sample, msg, position = unread
            pose = np.array(
                [
                    unwrap_position(msg.pose[0], position[0]),
                    unwrap_position(msg.pose[1], position[1]),
                    msg.pose[2],
                ]
            )
            self.heard[vehicle] = Broadcast(vehicle, sample, pose, np.array(msg.profile))
        return self.heard.get(vehicle)

    # -- one sample ---------------------------------------------------------------------

    def sample(self, k: int, missing: int = 0, now: float | None = None) -> Ack:
        """Run sample ``k`` at simulated time ``now`` (default ``k · sample_period_s``,
        the lockstep time; realtime passes the time actually elapsed); returns its ack
        (to publish with :meth:`ack`)."""
        cfg = self.config
        now = k * cfg.run.sample_period_s if now is None else now
        if 0 <= self.last_sample < k - 1:
            # the process was stopped; the glider was not: it kept its last input
            for _ in range(k - 1 - self.last_sample):
                self.glider.apply(self._last_actual)
            if self.skipped_to != k:  # stopped, not merely late: it heard no one meanwhile
                self.membership.start(k)
            self._event(k, "resumed", self.vehicle, f"missed {k - 1 - self.last_sample} samples")
        position = (float(self.glider.pose[0]), float(self.glider.pose[1]))
        self.shim.modem_on = self.modem_ok(k)
        self.shim.flush(now, position)  # what waited for the modem goes out now
        delivered = self.shim.collect(now, position)
        for msg in delivered:
            if isinstance(msg, StateBroadcast):
                sample = unwrap_sample(msg.sample, k)
                newest = self._heard_sample.get(msg.sender)
                if newest is not None and sample <= newest:
                    continue
                # made into a Broadcast (arrays) only if this vehicle follows the sender
                self._unread[msg.sender] = (sample, msg, position)
                self._heard_sample[msg.sender] = sample
                self.membership.heard(msg.sender, sample, msg.incarnation, msg.status, msg.view, k)
            elif isinstance(msg, VehicleFaultNotice):
                self.membership.fault_notice(msg.sender, k)
        older = [s for s in self.v0_states if s < k]
        if older:
            newest = max(older)
            self.heard[0] = self.v0_states[newest]
            self.v0_states = {s: b for s, b in self.v0_states.items() if s >= newest}
        if not self.escaping:  # an escaped vehicle has left: it judges no one
            self.membership.judge(k)
        for ev in self.membership.drain_events():
            if ev.kind == "suspected":  # not a detection: counted, not published (a lossy
                self.shim.stats["suspicions"] += 1  # channel makes many)
                continue
            self._event(k, ev.kind, ev.vehicle, f"{ev.cause}; incarnation {ev.incarnation}")

        for fault in self.faults:
            if fault.at_sample == k:
                self._event(
                    k,
                    "fault_injected",
                    self.vehicle,
                    f"{fault.kind} {fault.channel if fault.kind == 'actuator' else ''} "
                    f"{fault.mode} {fault.value} recoverable={fault.recoverable}",
                )
        measured = self.glider.measure()
        true_heading = float(self.glider.pose[2])
        compass_b = float(
            wrap_angle(true_heading + self._compass_b.normal() * self.fdi.noise_std[2])
        )
        compass_a = float(measured[2]) + sum(f.value for f in self._active("compass", k))
        measured[2] = wrap_angle(self.fdi.heading(compass_a, compass_b))
        verdict = self.fdi.update(
            k, measured[:2], compass_a, compass_b, self.brain.applied, self._recoverable(k)
        )
        notice = False
        if verdict is not None:
            self._event(
                k,
                f"fdi_{verdict.status.name.lower()}",
                self.vehicle,
                f"{verdict.where} (score {verdict.score:.1f})",
            )
            if verdict.status == FaultStatus.ESCAPING:
                notice = self.modem_ok(k)
                self.escaping = True
                self.membership.gone = True

        removed = self.membership.faulty()
        if self.escaping:
            slot, leader, d_bar = 0, 0, np.zeros(3)
            lim = self.settings.limits
            # to the surface, out of the plane: slow down and straighten, within (1a)-(1b)
            prev = self.brain.applied
            goal = np.array([lim.v_min, 0.0, 0.0])
            u_cmd = np.clip(np.clip(goal, prev - lim.rate, prev + lim.rate), lim.lower, lim.upper)
            cost, status, iterations, solve_ms, profile = 0.0, "escaping", 0, 0.0, None
            self.brain.applied = u_cmd
        else:
            formation = self.formation(removed)
            slot = formation.slot(self.vehicle) or 0
            leader = formation.leader(self.vehicle) or 0
            target = formation.target(self.vehicle)
            d_bar = target if target is not None else np.zeros(3)
            if (slot, leader) != (self.slot, self.leader):
                self._event(
                    k,
                    "reformed",
                    self.vehicle,
                    f"slot {self.slot} -> {slot}, leader {self.leader} -> {leader}, "
                    f"removed {sorted(removed)}",
                )
            res = self.brain.step(k, measured, self.broadcast_of(leader), d_bar)
            u_cmd, profile = res.u, res.profile
            cost, status, iterations = res.cost, res.status.value, res.iterations
            solve_ms = res.solve_time_s * 1e3
        self.slot, self.leader = slot, leader
        true_pose = self.glider.pose.copy()
        actual = self._actual_input(k, u_cmd)
        self._last_actual = actual
        self.glider.apply(actual)
        self.bus.publish(
            self.keys.truth(self.vehicle),
            self.codec.encode(
                Telemetry(
                    vehicle=self.vehicle,
                    sample=k,
                    time_s=now,
                    true_pose=_wrapped(true_pose),
                    measured_pose=_wrapped(measured),
                    u=_pose(u_cmd),
                    cost=min(cost, 1e12),
                    solver_status=status,
                    iterations=iterations,
                    solve_ms=solve_ms,
                    leader=leader,
                    slot=slot,
                    target=_pose(d_bar),
                    fault=self.fdi.status,
                    removed=tuple(sorted(removed)),
                    epoch=self.membership.epoch(),
                    incarnation=self.membership.incarnation,
                )
            ),
        )
        # every decision goes to the recorder, in messages of at most 1024 rows; our own
        # trusted rows skip validation here (the recorder validates them on decoding)
        for start in range(0, len(self._records), 256):  # 256 rows stay far below 64 KiB
            rows = tuple(r.row() for r in self._records[start : start + 256])
            records = ChannelRecords.model_construct(receiver=self.vehicle, sample=k, rows=rows)
            self.bus.publish(self.keys.record("channel"), self.codec.encode(records))
        self._records.clear()
        seq = None
        if notice:
            seq = self.shim.send(
                VehicleFaultNotice(
                    sender=self.vehicle,
                    sample=k,
                    pose=_pose(measured),
                    fault=FaultStatus.ESCAPING,
                    incarnation=self.membership.incarnation,
                ),
                now,
                position,
            )
            self._event(k, "modem_off", self.vehicle, "unrecoverable fault: escaping")
        elif self.modem_ok(k) and profile is not None:
            view = self.membership.view(k)
            msg = StateBroadcast(
                sender=self.vehicle,
                sample=k,
                pose=_pose(measured),
                profile=tuple(_pose(r) for r in profile),
                status=self.fdi.status,
                incarnation=self.membership.incarnation,
                epoch=self.membership.epoch(),
                view=view,
            )
            while len(self.codec.encode(msg)) > cfg.channel.max_message_bytes and msg.view:
                msg = msg.model_copy(update={"view": msg.view[:-1]})  # drop the least useful
                self.shim.stats["view_entries_trimmed"] += 1
            seq = self.shim.send(msg, now, position)
        self.last_sample = k
        return Ack(vehicle=self.vehicle, sample=k, sent_seq=seq, missing=min(missing, 256))

    def ack(self, ack: Ack) -> None:
        self.bus.publish(self.keys.control(f"ack/{self.vehicle}"), self.codec.encode(ack))


def _pose(values: np.ndarray) -> tuple[float, float, float]:
    return (float(values[0]), float(values[1]), float(values[2]))


def _wrapped(pose: np.ndarray) -> tuple[float, float, float]:
    """A pose for a message: the heading wrapped to (-π, π] (the glider's accumulates)."""
    return (float(pose[0]), float(pose[1]), float(wrap_angle(float(pose[2]))))


async def _lockstep(agent: ClockedProcess, inbox: AsyncInbox) -> None:
    # half the orchestrator's wait: a shortfall ack must still reach it in time
    timeout = agent.config.run.tick_timeout_s / 2
    barrier: _Barrier | None = None
    while not agent.stopping:
        wait = 0.5 if barrier is None else max(0.0, barrier.deadline - time.monotonic())
        await inbox.wait(wait)
        for key, payload in inbox.drain():
            tick = agent.handle(key, payload)
            if tick is not None:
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
            agent.deadline_misses += len(skipped)
            for j in skipped:
                agent.ack(Ack(vehicle=agent.vehicle, sample=j, deadline_missed=True))
            agent.skipped_to = k = min(k + behind, run.samples - 1)
        start = t0 + k * period
        delay = start - time.monotonic()
        if delay > 0:
            await asyncio.sleep(delay)
        for key, payload in inbox.drain():
            agent.handle(key, payload)
        elapsed = max(0.0, (time.monotonic() - t0) * run.time_scale)
        ack = agent.sample(k, now=max(elapsed, k * run.sample_period_s))
        late = time.monotonic() > start + period
        agent.deadline_misses += late
        agent.ack(ack.model_copy(update={"deadline_missed": late}))
        k += 1
    while not agent.stopping:  # wait for the orchestrator's shutdown
        await inbox.wait(0.5)
        for key, payload in inbox.drain():
            agent.handle(key, payload)


async def _watch_parent(proc: ClockedProcess, parent: int) -> None:
    """Stop when the orchestrator that started this process is gone (no orphans)."""
    while not proc.stopping:
        if os.getppid() != parent:
            proc.stopping = True  # every clock loop wakes at least every 0.5 s
        await asyncio.sleep(0.5)


async def serve(make: Callable[[Bus], ClockedProcess], endpoint: str) -> int:
    """Main of an agent or V0 process: connect, subscribe, say hello, run the clock;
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
        if shim is not None:  # the modem's counters, for the log (nothing is dropped silently)
            print(
                json.dumps({"shim_stats": dict(shim.stats), "inbox_dropped": inbox.dropped}),
                flush=True,
            )
        inbox.close()
        bus.close()


async def run_agent(config: RunConfig, run_id: str, vehicle: int, endpoint: str, key: bytes) -> int:
    """The agent process's main (see :func:`serve`)."""
    return await serve(lambda bus: AgentProcess(config, run_id, vehicle, key, bus), endpoint)
