"""The acoustic channel: which packets of a batch reach one receiver, and when.

:meth:`Channel.decide` takes the transmissions on the air (a batch) and one receiver,
and returns a :class:`Decision` for every transmission not sent by the receiver
itself. Stages, in order (the first that drops a packet gives its ``reason``):

1. range: ``distance > max_range_m`` -> ``OUT_OF_RANGE``;
2. the loss process (``PerfectLink``, ``BernoulliLoss``, ``GilbertElliott``) ->
   ``LOSS`` or ``BURST_LOSS``;
3. if ``link_budget`` is set, the packet error probability ``per``, from the SINR
   with CDMA interference of the rest of the batch if ``cdma`` is set, else from the
   plain SNR with ``Eb/N0 = SNR · B / R``; dropped with probability ``per`` -> ``SINR``.

Determinism: every random decision is ``uniform(seed, sender, receiver, seq, stream)``
(the Gilbert-Elliott state at ``seq`` is a function of the draws at 0..seq of its
link), and interference sums run over the batch in a canonical order, so decisions do
not depend on the order of the batch or on which other batches were decided before.
"""

from __future__ import annotations

import math
from bisect import bisect_left
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import NamedTuple

from channel_models.acoustics import LinkBudget, _packet_error
from channel_models.cdma import CdmaModel
from channel_models.checks import finite_float, int_in
from channel_models.errors import ArgumentError
from channel_models.loss import (
    MAX_VEHICLE_ID,
    BernoulliLoss,
    GilbertElliott,
    LossProcess,
    PerfectLink,
)
from channel_models.reasons import DELIVERED, OUT_OF_RANGE, SINR
from channel_models.rng import SINR_STREAM, uniform
from channel_models.timing import DEFAULT_SOUND_SPEED, positive_float

__all__ = [
    "MICROMODEM_FRAME_BITS",
    "Channel",
    "ChannelParams",
    "Decision",
    "Transmission",
]

#: One 32-byte WHOI Micro-Modem FH-FSK frame (bits).
MICROMODEM_FRAME_BITS = 256


def _position(name: str, value: object) -> tuple[float, float]:
    if not isinstance(value, tuple | list) or len(value) != 2:
        got = f"length {len(value)}" if isinstance(value, tuple | list) else type(value).__name__
        raise ArgumentError(f"{name}: expected a pair (x, y) of finite numbers (m), got {got}")
    return (finite_float(f"{name}[0]", value[0]), finite_float(f"{name}[1]", value[1]))


@dataclass(frozen=True)
class Transmission:
    """One packet put on the air.

    ``sender``: vehicle id in [0, 255]; ``seq``: the sender's sequence number (>= 0);
    ``t_send``: start of transmission (s, simulated time); ``position``: the sender's
    true (x, y) at ``t_send`` (m); ``bits``: packet length on the wire (>= 1).
    """

    sender: int
    seq: int
    t_send: float
    position: tuple[float, float]
    bits: int

    def __post_init__(self) -> None:
        object.__setattr__(
            self, "sender", int_in("sender", self.sender, low=0, high=MAX_VEHICLE_ID)
        )
        object.__setattr__(self, "seq", int_in("seq", self.seq, low=0))
        object.__setattr__(self, "t_send", finite_float("t_send", self.t_send))
        object.__setattr__(self, "position", _position("position", self.position))
        object.__setattr__(self, "bits", int_in("bits", self.bits, low=1))

    @classmethod
    def trusted(
        cls, sender: int, seq: int, t_send: float, position: tuple[float, float], bits: int
    ) -> Transmission:
        """A transmission from values already validated (a decoded envelope: ids,
        sequence, finite time and position), without checking them again."""
        t = object.__new__(cls)
        t.__dict__.update(sender=sender, seq=seq, t_send=t_send, position=position, bits=bits)
        return t


class Decision(NamedTuple):
    """What the channel did with one transmission at one receiver.

    ``delivered`` and ``reason`` (one of :mod:`channel_models.reasons`);
    ``distance_m`` (m) sender to receiver; ``delay_s = bits / bitrate + distance / c``
    (s); ``arrival_s = t_send + delay_s`` (s), the end of reception, computed for
    dropped packets too. ``snr_db``: SNR in the band (dB), None without link budget;
    ``sinr_db``: ``10 log10(S / (N + I))`` before despreading (dB), None without CDMA;
    ``per``: the packet error probability of the link budget stage (0 if not
    modelled), evaluated for every packet when a link budget is set, whether or not an
    earlier stage dropped it.

    An immutable named tuple: one is made per packet and receiver, a hundred thousand a
    minute in a large fleet; ``_replace`` gives a changed copy.
    """

    sender: int
    receiver: int
    seq: int
    delivered: bool
    reason: str
    distance_m: float
    delay_s: float
    arrival_s: float
    snr_db: float | None
    sinr_db: float | None
    per: float


@dataclass(frozen=True)
class ChannelParams:
    """Parameters of the channel.

    ``bitrate_bps`` (bit/s > 0, default 80: WHOI Micro-Modem FH-FSK); ``sound_speed``
    (m/s > 0); ``max_range_m`` (m > 0, or None for unlimited); ``loss`` the loss
    process; ``link_budget`` (None: no SNR stage); ``cdma`` (None: no interference;
    requires ``link_budget``).
    """

    bitrate_bps: float = 80.0
    sound_speed: float = DEFAULT_SOUND_SPEED
    max_range_m: float | None = 2000.0
    loss: LossProcess = field(default_factory=PerfectLink)
    link_budget: LinkBudget | None = None
    cdma: CdmaModel | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "bitrate_bps", positive_float("bitrate_bps", self.bitrate_bps))
        object.__setattr__(self, "sound_speed", positive_float("sound_speed", self.sound_speed))
        if self.max_range_m is not None:
            object.__setattr__(self, "max_range_m", positive_float("max_range_m", self.max_range_m))
        if not isinstance(self.loss, PerfectLink | BernoulliLoss | GilbertElliott):
            raise ArgumentError(
                "loss: expected PerfectLink, BernoulliLoss or GilbertElliott, "
                f"got {type(self.loss).__name__}"
            )
        if self.link_budget is not None and not isinstance(self.link_budget, LinkBudget):
            raise ArgumentError(
                f"link_budget: expected a LinkBudget or None, got {type(self.link_budget).__name__}"
            )
        if self.cdma is not None:
            if not isinstance(self.cdma, CdmaModel):
                raise ArgumentError(
                    f"cdma: expected a CdmaModel or None, got {type(self.cdma).__name__}"
                )
            if self.link_budget is None:
                raise ArgumentError("cdma: expected None when link_budget is None, got a CdmaModel")


def _order(t: Transmission) -> tuple[float, int, int, float, float, int]:
    return (t.t_send, t.sender, t.seq, t.position[0], t.position[1], t.bits)


@dataclass(frozen=True)
class Channel:
    """A channel with ``params`` and run ``seed`` (int in [0, 2^64))."""

    params: ChannelParams
    seed: int

    def __post_init__(self) -> None:
        if not isinstance(self.params, ChannelParams):
            raise ArgumentError(
                f"params: expected a ChannelParams, got {type(self.params).__name__}"
            )
        object.__setattr__(self, "seed", int_in("seed", self.seed, low=0, high=2**64 - 1))

    def decide(
        self,
        batch: Sequence[Transmission],
        receiver: int,
        receiver_position: tuple[float, float],
    ) -> list[Decision]:
        """Decisions for every transmission of ``batch`` whose sender is not ``receiver``.

        ``receiver``: vehicle id in [0, 255]; ``receiver_position``: its (x, y) (m).
        The receiver's own transmissions get no decision and do not interfere (self
        interference / half duplex is not modelled). Sorted by (t_send, sender, seq);
        independent of the order of ``batch``.
        """
        rcv = int_in("receiver", receiver, low=0, high=MAX_VEHICLE_ID)
        rx, ry = _position("receiver_position", receiver_position)
        items: list[Transmission] = []
        for i, t in enumerate(batch):
            if not isinstance(t, Transmission):
                raise ArgumentError(f"batch[{i}]: expected a Transmission, got {type(t).__name__}")
            if t.sender != rcv:
                items.append(t)
        items.sort(key=_order)

        p = self.params
        seed = self.seed
        rate, c, max_range = p.bitrate_bps, p.sound_speed, p.max_range_m
        loss, lb, cdma = p.loss, p.link_budget, p.cdma
        dist = [math.hypot(t.position[0] - rx, t.position[1] - ry) for t in items]
        tx = [t.bits / rate for t in items]
        delay = [tx[i] + dist[i] / c for i in range(len(items))]

        snr: list[float | None] = [None] * len(items)
        sinr: list[float | None] = [None] * len(items)
        per = [0.0] * len(items)
        if lb is not None:
            nl = lb.noise_level_db
            rl = [lb.source_level_db - lb._tl(d) for d in dist]
            snr = [x - nl for x in rl]
            if cdma is not None:
                sinr_list = _sinr_db(items, rl, nl, tx, delay)
                gain = cdma.processing_gain
                for i, t in enumerate(items):
                    sinr[i] = sinr_list[i]
                    ebn0 = gain * math.pow(10.0, sinr_list[i] / 10.0)
                    per[i] = _packet_error(0.5 * math.erfc(math.sqrt(ebn0)), t.bits)
            else:
                spread = lb.bandwidth_hz / rate
                for i, t in enumerate(items):
                    ebn0 = math.pow(10.0, (rl[i] - nl) / 10.0) * spread
                    per[i] = _packet_error(0.5 * math.erfc(math.sqrt(ebn0)), t.bits)

        out: list[Decision] = []
        for i, t in enumerate(items):
            if max_range is not None and dist[i] > max_range:
                reason = OUT_OF_RANGE
            elif loss._lost(seed, t.sender, rcv, t.seq):
                reason = loss.reason
            elif per[i] > 0.0 and uniform(seed, t.sender, rcv, t.seq, SINR_STREAM) < per[i]:
                reason = SINR
            else:
                reason = DELIVERED
            out.append(
                Decision(
                    sender=t.sender,
                    receiver=rcv,
                    seq=t.seq,
                    delivered=reason == DELIVERED,
                    reason=reason,
                    distance_m=dist[i],
                    delay_s=delay[i],
                    arrival_s=t.t_send + delay[i],
                    snr_db=snr[i],
                    sinr_db=sinr[i],
                    per=per[i],
                )
            )
        return out


def _sinr_db(
    items: Sequence[Transmission],
    rl: Sequence[float],
    nl: float,
    tx: Sequence[float],
    delay: Sequence[float],
) -> list[float]:
    """``10 log10(S / (N + Σ o_j I_j))`` (dB) of every item against all the others.

    Levels in dB re 1 µPa(²); intervals ``[t_send + delay - tx, t_send + delay]`` (s).
    Powers are taken relative to the noise (N = 1) to keep them near unity. The sum
    for each target runs over the others in order of interval start, then index:
    a canonical order, since ``items`` is canonically sorted.
    """
    n = len(items)
    ends = [items[i].t_send + delay[i] for i in range(n)]
    starts = [ends[i] - tx[i] for i in range(n)]
    power = [math.pow(10.0, (x - nl) / 10.0) for x in rl]
    order = sorted(range(n), key=lambda i: (starts[i], i))
    sorted_starts = [starts[i] for i in order]
    longest = max(tx, default=0.0)
    out: list[float] = []
    for i in range(n):
        ts, te = starts[i], ends[i]
        duration = te - ts
        # any j starting before ts - longest ends before ts (margin for rounding)
        lo = bisect_left(sorted_starts, ts - longest - 1e-9 * (abs(ts) + longest))
        hi = bisect_left(sorted_starts, te)
        interference = 0.0
        for k in range(lo, hi):
            j = order[k]
            if j == i:
                continue
            oe = ends[j]
            os_ = starts[j]
            width = (te if te < oe else oe) - (ts if ts > os_ else os_)
            if width > 0.0:
                interference += width / duration * power[j]
        out.append(10.0 * math.log10(power[i] / (1.0 + interference)))
    return out
