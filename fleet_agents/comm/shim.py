"""The acoustic modem of one vehicle: the only way it talks to, or hears, another one.

Sender side (:meth:`AcousticShim.send`): a message is encoded, refused with
:class:`ShimError` if it is over the frame budget, and queued for the modem. The modem
transmits one packet at a time, ``bits / bitrate`` seconds each; while it is busy a new
state broadcast *replaces* a queued stale one (counted as ``superseded``), and the queue
is bounded (the oldest entry goes, counted as ``queue_dropped``). A packet leaves as an
:class:`AcousticEnvelope` on ``fleet/<run>/acoustic/<sender>``: the frame plus the
simulator's metadata (sequence number, send time, true position).

With spatial cells (:mod:`fleet_agents.comm.cells`; the default when the channel has a
maximum range), a packet goes out on the key of the cell it is sent from, and the modem
listens to the cells around itself, moving its subscriptions as the glider moves
(:meth:`AcousticShim.listen`): it hears its neighbours, not the whole fleet.

Receiver side: envelopes from every other vehicle are buffered as they arrive
(:meth:`on_envelope`); :meth:`collect` decides them in one batch with the channel model
(whose decisions are a function of the run seed, sender, receiver and sequence number,
so lockstep runs reproduce exactly), applies the active chaos rules (also seeded), and
returns the messages whose arrival time has come, decoded and checked against replays.
Corrupted bytes go to ``decode`` like any others and are rejected there. Every decision
is reported to ``on_record`` and counted in :attr:`stats`; nothing is dropped silently.
"""

from __future__ import annotations

import heapq
import math
from collections import Counter, deque
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, NamedTuple

from channel_models import BURST_LOSS, LOSS, Channel, Decision, Transmission, uniform
from fleet_agents.comm.bus import Bus, FleetKeys, Subscription
from fleet_agents.comm.cells import Cell, CellGrid, CellTracker, grid_for
from fleet_agents.config import RunConfig
from fleet_agents.control.brain import channel_seed
from fleet_agents.errors import ShimError
from fleet_agents.wire.codec import Codec, ProtocolError, ReplayGuard
from fleet_agents.wire.messages import (
    AcousticEnvelope,
    Blackout,
    ChaosCommand,
    Corrupt,
    DropLink,
    Duplicate,
    Message,
    OverrideDelay,
    OverrideLoss,
    Partition,
    Reorder,
    StateBroadcast,
    VehicleFaultNotice,
)

__all__ = ["AcousticShim", "ShimError", "ShimRecord"]

_CHAOS_LOSS, _CHAOS_DUP, _CHAOS_REORDER, _CHAOS_CORRUPT = 101, 102, 103, 104
_MEMORY_SEQ = 64  # per sender, decided sequence numbers remembered (older: a replay)

Acoustic = StateBroadcast | VehicleFaultNotice


class ShimRecord(NamedTuple):
    """One channel decision as the recorder stores it (a row of ``channel.csv``)."""

    time_s: float
    sender: int
    seq: int
    kind: str
    bytes: int
    delivered: bool
    reason: str
    delay_s: float
    arrival_s: float
    distance_m: float
    snr_db: float | None
    sinr_db: float | None
    per: float
    chaos: str
    outcome: str
    """``accepted``, ``replay``, ``rejected:<ProtocolError reason>``, or ``dropped``."""
    receiver: int

    def row(self) -> tuple[Any, ...]:
        """The record as a :data:`~fleet_agents.wire.messages.ChannelRow` (no receiver: the
        message that carries the rows names it). No chaos rule is ``none``, never an
        empty cell, so ``pandas.read_csv`` reads the ``chaos`` column as strings in
        every run (an all-empty column would read as floats)."""
        return (*self[:13], self.chaos or "none", self.outcome)


@dataclass
class _Pending:
    envelope: AcousticEnvelope
    transmission: Transmission


@dataclass
class _InFlight:
    frame: bytes
    decision: Decision
    chaos: str
    kind: str


class AcousticShim:
    """The modem of vehicle ``vehicle`` on ``bus`` (see the module docstring).

    ``max_message_bytes`` is the frame budget of one message (default 64: two 32-byte
    Micro-Modem frames); ``queue_size`` bounds the transmit queue; ``cells``: the grid
    of spatial cells (``None``: every modem hears every packet of the run).
    """

    def __init__(
        self,
        bus: Bus,
        keys: FleetKeys,
        codec: Codec,
        channel: Channel,
        vehicle: int,
        *,
        max_message_bytes: int = 64,
        queue_size: int = 4,
        on_record: Callable[[ShimRecord], None] | None = None,
        cells: CellGrid | None = None,
    ) -> None:
        self.bus, self.keys, self.codec, self.channel = bus, keys, codec, channel
        self.vehicle = vehicle
        self.max_message_bytes = max_message_bytes
        self.queue_size = queue_size
        self.on_record = on_record
        self.stats: Counter[str] = Counter()
        self.transmit_on = True  # the modem sends (off: dead or mute, or escaped)
        self.receive_on = True  # the modem hears (off: dead or deaf, or escaped)
        self._seq = 0
        self._busy_until = 0.0
        self._queue: deque[tuple[Acoustic, bytes]] = deque()
        self._pending: dict[tuple[int, int], _Pending] = {}
        self._history: list[_Pending] = []
        # per sender, the sequence numbers decided among its last _MEMORY_SEQ; an envelope
        # older than them is a replay too (nothing legitimate comes that late)
        self._seen: dict[int, set[int]] = {}
        self._newest: dict[int, int] = {}
        # a heap of (arrival_s, sender, seq, copy, item): unique keys, never compares items
        self._in_flight: list[tuple[float, int, int, int, _InFlight]] = []
        self._chaos: list[ChaosCommand] = []
        self._replay = ReplayGuard()
        self._closed = False
        # how long a transmission can still be in the water: the longest message on the
        # air plus propagation over the maximum range (CDMA interference only)
        params = channel.params
        reach = params.max_range_m if params.max_range_m is not None else 20000.0
        self._interference_s = (
            8 * max_message_bytes / params.bitrate_bps + reach / params.sound_speed
        )
        self._keep_history = params.cdma is not None
        self.cells = cells
        self._tracker: CellTracker | None = None
        self._subscribe: Callable[[str], Subscription] | None = None
        self._cell_subs: dict[Cell, Subscription] = {}

    @classmethod
    def for_vehicle(
        cls, bus: Bus, keys: FleetKeys, codec: Codec, config: RunConfig, vehicle: int
    ) -> AcousticShim:
        """The modem of ``vehicle`` in the run ``config``: its channel (seeded by the
        run), frame budget, queue and spatial cells."""
        return cls(
            bus,
            keys,
            codec,
            Channel(config.channel.params(), channel_seed(config.run.seed)),
            vehicle,
            max_message_bytes=config.channel.max_message_bytes,
            queue_size=config.channel.queue_size,
            cells=grid_for(config),
        )

    # -- wiring -------------------------------------------------------------------------

    @property
    def subscriptions(self) -> list[str]:
        """Key expressions whose payloads go to :meth:`on_payload` (with spatial cells,
        the acoustic ones are :meth:`listen`'s)."""
        if self.cells is None:
            return [self.keys.acoustic_all, self.keys.chaos]
        return [self.keys.chaos]

    def listen(
        self, subscribe: Callable[[str], Subscription], position: tuple[float, float]
    ) -> None:
        """With spatial cells, subscribe (through ``subscribe``, whose payloads must reach
        :meth:`on_payload`) the cells around the glider's start ``position``; every
        :meth:`collect` then moves them with the glider. Without cells, nothing to do.
        Call before the first packet of the run can be sent."""
        if self.cells is None:
            return
        self._subscribe = subscribe
        self._tracker = CellTracker(self.cells, *position)
        self._resubscribe()

    def _resubscribe(self) -> None:
        assert self._tracker is not None
        assert self._subscribe is not None
        wanted = self._tracker.listening
        for cell in [c for c in self._cell_subs if c not in wanted]:
            self._cell_subs.pop(cell).undeclare()
        for cell in sorted(wanted - self._cell_subs.keys()):
            self._cell_subs[cell] = self._subscribe(self.keys.acoustic_cell(*cell))

    def cell_of(self, position: tuple[float, float]) -> Cell | None:
        """The cell a packet sent from ``position`` goes out on (``None`` without cells)."""
        return None if self.cells is None else self.cells.cell(*position)

    def awaits(self, cell: Cell | None) -> bool:
        """Whether a packet sent from ``cell`` during the running sample is sure to reach
        this modem (the lockstep barrier waits only for those)."""
        return self._tracker is None or cell is None or self._tracker.awaits(cell)

    def on_payload(self, key: str, payload: bytes) -> None:
        """Route a payload from one of :attr:`subscriptions` (call on the agent's loop)."""
        if key == self.keys.chaos:
            self.on_chaos(payload)
        else:
            self.on_envelope(payload, key.rpartition("/")[2])

    def add_chaos(self, rule: ChaosCommand) -> None:
        """Apply a chaos rule (from the config, or decoded from the chaos key)."""
        self._chaos.append(rule)
        self.stats["chaos_commands"] += 1

    def on_chaos(self, payload: bytes) -> None:
        try:
            msg = self.codec.decode(payload)
        except ProtocolError as exc:
            self.stats[f"chaos_rejected:{exc.reason}"] += 1
            return
        if not isinstance(msg, ChaosCommand):
            self.stats["chaos_rejected:type"] += 1
            return
        self.add_chaos(msg)

    def on_envelope(self, payload: bytes, sender_chunk: str | None = None) -> None:
        """Buffer an envelope until the next :meth:`collect` decides it; ``sender_chunk``:
        the last chunk of the key it came on, which must name the envelope's sender."""
        try:
            env = self.codec.decode(payload)
        except ProtocolError as exc:
            self.stats[f"envelope_rejected:{exc.reason}"] += 1
            return
        if not isinstance(env, AcousticEnvelope):
            self.stats["envelope_rejected:type"] += 1
            return
        if sender_chunk is not None and sender_chunk != str(env.sender):
            self.stats["envelope_rejected:key"] += 1  # on another sender's key
            return
        self.take_envelope(env)

    def take_envelope(self, env: AcousticEnvelope) -> None:
        """Buffer an envelope already decoded and validated (an in-process engine
        decodes each once for every modem; the frame inside is still each modem's)."""
        if env.sender == self.vehicle:
            return  # our own transmission, echoed by the bus
        key = (env.sender, env.seq)
        if key in self._pending or env.seq in self._seen.get(env.sender, ()):
            self.stats["envelope_duplicate"] += 1
            return
        if env.seq < self._newest.get(env.sender, -1) - _MEMORY_SEQ:
            self.stats["envelope_stale"] += 1
            return
        self._pending[key] = _Pending(  # the envelope is validated: ids, time, position
            env,
            Transmission.trusted(env.sender, env.seq, env.time_s, env.position, 8 * len(env.frame)),
        )
        self.stats["envelopes_heard"] += 1

    def holds(self, sender: int, seq: int) -> bool:
        """Whether the envelope (sender, seq) has arrived (for the lockstep barrier)."""
        return (sender, seq) in self._pending or seq in self._seen.get(sender, ())

    # -- sending ------------------------------------------------------------------------

    def send(self, msg: Acoustic, time_s: float, position: tuple[float, float]) -> int | None:
        """Queue ``msg`` at simulated time ``time_s`` from true ``position`` (m).

        Returns the sequence number when it went on the air now, ``None`` when it waits
        for the modem (or the modem is off). Raises :class:`ShimError` over budget.
        """
        self.enqueue(msg)
        for seq, sent in self._flush(time_s, position):
            if sent is msg:
                return seq
        return None

    def enqueue(self, msg: Acoustic) -> None:
        """Queue ``msg`` for the modem without putting anything on the air (a
        :meth:`flush` does): a state broadcast replaces a queued stale one. Raises
        :class:`ShimError` over budget."""
        if self._closed:
            raise ShimError("send on a closed shim")
        frame = self.codec.encode(msg)
        if len(frame) > self.max_message_bytes:
            self.stats["refused_oversize"] += 1
            raise ShimError(
                f"{type(msg).__name__} is {len(frame)} bytes; the frame budget is "
                f"{self.max_message_bytes} bytes"
            )
        if not self.transmit_on:
            self.stats["not_sent_modem_off"] += 1
            return
        # the newest state replaces a queued stale one; a fault notice replaces it too
        # (the vehicle is leaving: its notice is what the others must hear, first)
        if isinstance(msg, StateBroadcast | VehicleFaultNotice):
            stale = [i for i, q in enumerate(self._queue) if isinstance(q[0], StateBroadcast)]
            for i in reversed(stale):
                del self._queue[i]
                self.stats["superseded"] += 1
        if len(self._queue) >= self.queue_size:
            self._queue.popleft()
            self.stats["queue_dropped"] += 1
        self._queue.append((msg, frame))

    @property
    def pending(self) -> bool:
        """Whether a packet waits for the modem (it is busy with an earlier one)."""
        return bool(self._queue)

    def flush(self, time_s: float, position: tuple[float, float]) -> list[int]:
        """Put queued packets on the air while the modem is free at ``time_s``."""
        return [seq for seq, _ in self._flush(time_s, position)]

    def _flush(self, time_s: float, position: tuple[float, float]) -> list[tuple[int, Acoustic]]:
        sent: list[tuple[int, Acoustic]] = []
        if not self.transmit_on:  # what waited for a transmitter that died is lost
            self.stats["not_sent_modem_off"] += len(self._queue)
            self._queue.clear()
        while self._queue and self._busy_until <= time_s:
            msg, frame = self._queue.popleft()
            # on the air now: the modem runs at the vehicle's samples, so a packet that
            # waited for it goes out at the first sample it is free, not at the instant it
            # freed. Every packet put on the air at sample k is then sent at k, decided by
            # the others at k + 1 and named in the tick of k + 1 (sent before the sample
            # began, a receiver decided it at k or k + 1 as the processes raced)
            start = time_s
            seq = self._seq
            self._seq += 1
            env = AcousticEnvelope(
                sender=self.vehicle, seq=seq, time_s=start, position=position, frame=frame
            )
            cell = self.cell_of(position)
            key = (
                self.keys.acoustic(self.vehicle)
                if cell is None
                else self.keys.acoustic_from(*cell, self.vehicle)
            )
            self.bus.publish(key, self.codec.encode(env))
            self._busy_until = start + 8 * len(frame) / self.channel.params.bitrate_bps
            self.stats["sent"] += 1
            self.stats["bytes_sent"] += len(frame)
            sent.append((seq, msg))
        return sent

    @property
    def queued(self) -> int:
        """Packets waiting for the modem."""
        return len(self._queue)

    # -- receiving ----------------------------------------------------------------------

    def collect(self, now_s: float, position: tuple[float, float]) -> list[Message]:
        """Decide what was sent before ``now_s``, then return what has arrived by then.

        ``position`` is this vehicle's true (x, y) (m). Messages come oldest first.
        Envelopes sent at or after ``now_s`` (other vehicles may already be ahead) stay
        buffered for a later call, so every decision is taken at the same point of the
        run whatever the processes' relative speed. With spatial cells this is also where
        the modem's subscriptions follow the glider (call once per sample).
        """
        if self._tracker is not None:
            if self._tracker.move(*position):
                self.stats["cell_margin_exceeded"] += 1
            self._resubscribe()
        if any(p.envelope.time_s < now_s for p in self._pending.values()):
            self._decide(now_s, position)
        out: list[Message] = []
        while self._in_flight and self._in_flight[0][0] <= now_s:
            item = heapq.heappop(self._in_flight)[-1]
            outcome, msg = self._accept(item)
            self._record(now_s, item.decision, item.kind, len(item.frame), item.chaos, outcome)
            if msg is not None:
                out.append(msg)
        return out

    def _decide(self, now_s: float, position: tuple[float, float]) -> None:
        batch = sorted(
            (p for p in self._pending.values() if p.envelope.time_s < now_s),
            key=lambda p: (p.envelope.time_s, p.envelope.sender, p.envelope.seq),
        )
        for p in batch:
            del self._pending[(p.envelope.sender, p.envelope.seq)]
        if self.cells is not None:
            # decided: the packets sent from within the cells' reach, whether or not the
            # transport brought others (cells.py): the same packets in every engine
            keep, (rx, ry) = self.cells.keep_m, position
            near = [
                p
                for p in batch
                if math.hypot(p.envelope.position[0] - rx, p.envelope.position[1] - ry) <= keep
            ]
            if len(near) < len(batch):
                self.stats["beyond_cells"] += len(batch) - len(near)
                batch = near
            if not batch:
                return
        horizon = min(p.envelope.time_s for p in batch) - self._interference_s
        if self._history and self._history[0].envelope.time_s < horizon:
            self._history = [p for p in self._history if p.envelope.time_s >= horizon]
        # only transmissions that can overlap the batch in time can interfere
        context = [p.transmission for p in self._history] if self._keep_history else []
        decisions = {
            (d.sender, d.seq): d
            for d in self.channel.decide(
                [*context, *(p.transmission for p in batch)], self.vehicle, position
            )
        }
        for p in batch:
            env = p.envelope
            dec = decisions[(env.sender, env.seq)]
            self._apply_chaos_and_queue(env, dec, now_s)
        if self._keep_history:
            self._history.extend(batch)
        for p in batch:
            sender, seq = p.envelope.sender, p.envelope.seq
            seen = self._seen.setdefault(sender, set())
            seen.add(seq)
            newest = self._newest[sender] = max(seq, self._newest.get(sender, seq))
            if len(seen) > 2 * _MEMORY_SEQ:  # forget what the stale rule now covers
                seen.difference_update([q for q in seen if q < newest - _MEMORY_SEQ])

    def _active(self, t: float) -> list[ChaosCommand]:
        return [c for c in self._chaos if c.start_s <= t < c.end_s]

    def _apply_chaos_and_queue(self, env: AcousticEnvelope, dec: Decision, now_s: float) -> None:
        seed, s, r, q = self.channel.seed, env.sender, self.vehicle, env.seq
        kind = _frame_kind(env.frame)
        delivered, reason, arrival = dec.delivered, dec.reason, dec.arrival_s
        frame, tag = env.frame, ""
        copies = 1
        for rule in self._active(env.time_s) if self._chaos else ():
            if isinstance(rule, Blackout) and rule.vehicle in (s, r):
                delivered, reason, tag = False, "chaos_blackout", "blackout"
            elif isinstance(rule, DropLink) and (rule.src, rule.dst) == (s, r):
                delivered, reason, tag = False, "chaos_drop_link", "drop_link"
            elif isinstance(rule, Partition) and _group(rule, s) != _group(rule, r):
                delivered, reason, tag = False, "chaos_partition", "partition"
            elif isinstance(rule, OverrideLoss) and _on_link(rule, s, r):
                if delivered or reason in (LOSS, BURST_LOSS):
                    lost = uniform(seed, s, r, q, _CHAOS_LOSS) < rule.loss
                    delivered, reason = (not lost, "chaos_loss" if lost else "delivered")
                    tag = "override_loss"
            elif isinstance(rule, OverrideDelay) and _on_link(rule, s, r):
                arrival += rule.delay_s
                tag = "override_delay"
            elif (
                isinstance(rule, Duplicate)
                and uniform(seed, s, r, q, _CHAOS_DUP) < rule.probability
            ):
                copies, tag = 2, "duplicate"
            elif isinstance(rule, Reorder):
                arrival += uniform(seed, s, r, q, _CHAOS_REORDER) * rule.max_delay_s
                tag = "reorder"
            elif (
                isinstance(rule, Corrupt)
                and uniform(seed, s, r, q, _CHAOS_CORRUPT) < rule.probability
            ):
                frame, tag = _corrupt(frame, rule.mode, seed, s, r, q), "corrupt"
        if not delivered:
            self.stats[f"dropped:{reason}"] += 1
            if tag:
                dec = dec._replace(delivered=False, reason=reason)
            self._record(now_s, dec, kind, len(frame), tag, "dropped")
            return
        final = dec
        if tag:
            final = dec._replace(
                delivered=True,
                reason=reason,
                arrival_s=arrival,
                delay_s=dec.delay_s + (arrival - dec.arrival_s),
            )
        item = _InFlight(frame, final, tag, kind)
        for copy in range(copies):
            heapq.heappush(self._in_flight, (arrival, s, q, copy, item))

    def _accept(self, item: _InFlight) -> tuple[str, Message | None]:
        if not self.receive_on:  # the modem's receiver is off: nothing is heard
            self.stats["dropped:modem_off"] += 1
            return "modem_off", None
        try:
            msg = self.codec.decode(item.frame)
        except ProtocolError as exc:
            self.stats[f"rejected:{exc.reason}"] += 1
            return f"rejected:{exc.reason}", None
        if not isinstance(msg, StateBroadcast | VehicleFaultNotice) or (
            msg.sender != item.decision.sender
        ):
            self.stats["rejected:sender"] += 1
            return "rejected:sender", None
        if self._replay.accept(msg.sender, msg.sample) is None:
            self.stats["rejected:replay"] += 1
            return "replay", None
        self.stats["delivered"] += 1
        return "accepted", msg

    def _record(
        self, now_s: float, dec: Decision, kind: str, nbytes: int, chaos: str, outcome: str
    ) -> None:
        if self.on_record is None:
            return
        self.on_record(
            ShimRecord(
                now_s,
                dec.sender,
                dec.seq,
                kind,
                nbytes,
                dec.delivered,
                dec.reason,
                dec.delay_s,
                dec.arrival_s,
                dec.distance_m,
                dec.snr_db,
                dec.sinr_db,
                dec.per,
                chaos,
                outcome,
                dec.receiver,
            )
        )

    def close(self) -> None:
        self._closed = True
        for sub in self._cell_subs.values():
            sub.undeclare()
        self._cell_subs.clear()


_KINDS = {StateBroadcast.TYPE: "state", VehicleFaultNotice.TYPE: "fault_notice"}


def _frame_kind(frame: bytes) -> str:
    return _KINDS.get(frame[0] & 0x1F if frame else -1, "?")


def _group(rule: Partition, vehicle: int) -> int:
    for i, group in enumerate(rule.groups):
        if vehicle in group:
            return i
    return -1  # vehicles named in no group form one more group together


def _on_link(rule: OverrideLoss | OverrideDelay, s: int, r: int) -> bool:
    return (rule.src is None or rule.src == s) and (rule.dst is None or rule.dst == r)


def _corrupt(frame: bytes, mode: str, seed: int, s: int, r: int, q: int) -> bytes:
    """Damage ``frame`` deterministically: flip one bit, truncate, or append bytes."""
    u = [uniform(seed, s, r, q, _CHAOS_CORRUPT, i) for i in range(3)]
    if mode == "any":
        mode = ("flip", "truncate", "extend")[int(u[0] * 3)]
    if mode == "flip":
        bit = int(u[1] * 8 * len(frame))
        data = bytearray(frame)
        data[bit // 8] ^= 1 << (bit % 8)
        return bytes(data)
    if mode == "truncate":
        return frame[: int(u[1] * len(frame))]
    return frame + bytes(int(u[2] * 255) for _ in range(1 + int(u[1] * 8)))
