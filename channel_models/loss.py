"""Packet loss processes, independent of geometry: perfect, Bernoulli, Gilbert-Elliott.

Every process answers ``lost(seed, sender, receiver, seq) -> bool`` as a pure function
of its arguments (see :mod:`channel_models.rng`): the answer for a sequence number does
not depend on which other sequence numbers were asked before, or in which order. Links
are directed: ``(sender, receiver)`` and ``(receiver, sender)`` are different links.
Vehicle ids are ints in [0, 255], sequence numbers ints >= 0.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import ClassVar

from channel_models.checks import finite_float, int_in
from channel_models.errors import ArgumentError
from channel_models.reasons import BURST_LOSS, LOSS
from channel_models.rng import BERNOULLI_STREAM, BURST_STREAM, _prefix, _uniform_from, uniform

__all__ = [
    "MAX_VEHICLE_ID",
    "BernoulliLoss",
    "GilbertElliott",
    "LossProcess",
    "PerfectLink",
    "check_link",
]

#: Largest vehicle id (ids are 0..255; 0 is the virtual leader).
MAX_VEHICLE_ID = 255


def check_link(sender: int, receiver: int, seq: int) -> tuple[int, int, int]:
    """Validate a link and sequence number; returns them as ints or raises."""
    return (
        int_in("sender", sender, low=0, high=MAX_VEHICLE_ID),
        int_in("receiver", receiver, low=0, high=MAX_VEHICLE_ID),
        int_in("seq", seq, low=0),
    )


def _check_seed(seed: int) -> int:
    return int_in("seed", seed, low=0, high=2**64 - 1)


def _loss_probability(name: str, value: object) -> float:
    """A probability in [0, 1) or raise, with the message the rest of the package uses."""
    try:
        out = finite_float(name, value, low=0.0, high=1.0)
    except ArgumentError:
        out = -1.0
    if not 0.0 <= out < 1.0:
        raise ArgumentError(f"{name}: expected a number in [0, 1), got {value!r}")
    return out


@dataclass(frozen=True)
class PerfectLink:
    """No loss: ``lost`` is always False."""

    reason: ClassVar[str] = LOSS

    def lost(self, seed: int, sender: int, receiver: int, seq: int) -> bool:
        """Always False (the arguments are still validated)."""
        _check_seed(seed)
        check_link(sender, receiver, seq)
        return False

    def _lost(self, seed: int, sender: int, receiver: int, seq: int) -> bool:
        return False


@dataclass(frozen=True)
class BernoulliLoss:
    """Independent loss with probability ``p`` in [0, 1) per packet and directed link.

    ``lost`` is ``uniform(seed, sender, receiver, seq, BERNOULLI_STREAM) < p``.
    """

    p: float
    reason: ClassVar[str] = LOSS

    def __post_init__(self) -> None:
        object.__setattr__(self, "p", _loss_probability("p", self.p))

    def lost(self, seed: int, sender: int, receiver: int, seq: int) -> bool:
        """Whether packet ``seq`` from ``sender`` to ``receiver`` is lost."""
        _check_seed(seed)
        s, r, n = check_link(sender, receiver, seq)
        return self._lost(seed, s, r, n)

    def _lost(self, seed: int, sender: int, receiver: int, seq: int) -> bool:
        return uniform(seed, sender, receiver, seq, BERNOULLI_STREAM) < self.p


class _LinkChain:
    """Cached Gilbert-Elliott states of one (seed, sender, receiver) link."""

    __slots__ = ("checkpoints", "last", "prefix", "state", "window")

    def __init__(self, prefix: int, state0: bool, window: int) -> None:
        self.prefix = prefix
        self.last = 0  # latest sequence number reached
        self.state = state0  # state at ``last``; True = Bad
        self.window = bytearray(window)  # state at m is window[m % len] for m in (last-len, last]
        self.window[0] = state0
        self.checkpoints = bytearray([state0])  # state at k * CHECKPOINT_EVERY


@dataclass(frozen=True)
class GilbertElliott:
    """Gilbert-Elliott burst loss: a two-state Markov chain per directed link.

    States Good and Bad; a packet is lost with probability 1 in Bad and 0 in Good (the
    simple Gilbert model, so the loss rate equals the stationary probability of Bad and
    a loss burst is a sojourn in Bad). Transition probabilities per sequence number::

        p_BG = 1 / mean_burst                                   Bad -> Good
        p_GB = loss_rate * p_BG / (1 - loss_rate)               Good -> Bad

    which give a stationary loss rate ``loss_rate`` and geometric bursts of mean length
    ``mean_burst`` packets. The state at seq 0 is Bad iff ``u_0 < loss_rate`` (a draw
    from the stationary distribution); the state at seq n > 0 follows from the state at
    n - 1 by one transition with ``u_n``: from Good go Bad iff ``u_n < p_GB``, from Bad
    go Good iff ``u_n < p_BG``. Here ``u_n = uniform(seed, sender, receiver, n,
    BURST_STREAM)``. The state at seq n is therefore a fixed function of (seed, sender,
    receiver, n), whatever order seqs are queried in.

    Parameters: ``loss_rate`` in [0, 1) and ``mean_burst`` >= 1 (packets), with
    ``p_GB <= 1``, i.e. ``loss_rate <= mean_burst / (1 + mean_burst)``.

    Cache: per link, the latest state, the states of the last ``WINDOW`` seqs and a
    checkpoint every ``CHECKPOINT_EVERY`` seqs (1 byte each). A seq ahead of the latest
    advances the chain one step per seq; an older one outside the window is recomputed
    from the nearest checkpoint (at most ``CHECKPOINT_EVERY - 1`` steps). The cache is
    not part of equality or hashing. Not thread safe.
    """

    loss_rate: float
    mean_burst: float
    reason: ClassVar[str] = BURST_LOSS
    CHECKPOINT_EVERY: ClassVar[int] = 64
    WINDOW: ClassVar[int] = 128
    _p_gb: float = field(init=False, repr=False, compare=False, default=0.0)
    _p_bg: float = field(init=False, repr=False, compare=False, default=1.0)
    _links: dict[tuple[int, int, int], _LinkChain] = field(
        init=False, repr=False, compare=False, default_factory=dict
    )

    def __post_init__(self) -> None:
        loss_rate = _loss_probability("loss_rate", self.loss_rate)
        mean_burst = finite_float("mean_burst", self.mean_burst, low=1.0)
        limit = mean_burst / (1.0 + mean_burst)
        if loss_rate > limit:
            raise ArgumentError(
                f"loss_rate: expected a number <= mean_burst / (1 + mean_burst) = {limit:.6g} "
                f"(so that p_GB <= 1), got {self.loss_rate!r}"
            )
        p_bg = 1.0 / mean_burst
        p_gb = min(1.0, loss_rate * p_bg / (1.0 - loss_rate))
        object.__setattr__(self, "loss_rate", loss_rate)
        object.__setattr__(self, "mean_burst", mean_burst)
        object.__setattr__(self, "_p_gb", p_gb)
        object.__setattr__(self, "_p_bg", p_bg)

    @property
    def p_good_to_bad(self) -> float:
        """``p_GB``, probability of going Good -> Bad at one sequence number."""
        return self._p_gb

    @property
    def p_bad_to_good(self) -> float:
        """``p_BG = 1 / mean_burst``, probability of going Bad -> Good."""
        return self._p_bg

    @property
    def transition_probabilities(self) -> tuple[float, float]:
        """``(p_GB, p_BG)``: Good -> Bad and Bad -> Good per sequence number."""
        return (self._p_gb, self._p_bg)

    def lost(self, seed: int, sender: int, receiver: int, seq: int) -> bool:
        """Whether packet ``seq`` on the link is lost (the link is Bad at ``seq``)."""
        seed = _check_seed(seed)
        s, r, n = check_link(sender, receiver, seq)
        return self._lost(seed, s, r, n)

    def clear_cache(self) -> None:
        """Forget every cached link state (answers do not change, only their cost)."""
        self._links.clear()

    def _lost(self, seed: int, sender: int, receiver: int, seq: int) -> bool:
        key = (seed, sender, receiver)
        chain = self._links.get(key)
        if chain is None:
            prefix = _prefix(seed, sender, receiver)
            state0 = _uniform_from(prefix, 0, BURST_STREAM) < self.loss_rate
            chain = _LinkChain(prefix, state0, self.WINDOW)
            self._links[key] = chain
        last = chain.last
        if seq == last:
            return chain.state
        if seq > last:
            return self._advance(chain, seq)
        if seq > last - self.WINDOW:
            return bool(chain.window[seq % self.WINDOW])
        k = seq // self.CHECKPOINT_EVERY
        return self._walk(chain.prefix, bool(chain.checkpoints[k]), k * self.CHECKPOINT_EVERY, seq)

    def _advance(self, chain: _LinkChain, seq: int) -> bool:
        p_gb, p_bg = self._p_gb, self._p_bg
        prefix, window, checkpoints = chain.prefix, chain.window, chain.checkpoints
        size, every = self.WINDOW, self.CHECKPOINT_EVERY
        bad = chain.state
        for m in range(chain.last + 1, seq + 1):
            u = _uniform_from(prefix, m, BURST_STREAM)
            bad = not u < p_bg if bad else u < p_gb
            window[m % size] = bad
            if m % every == 0:
                checkpoints.append(bad)
        chain.last = seq
        chain.state = bad
        return bad

    def _walk(self, prefix: int, bad: bool, start: int, seq: int) -> bool:
        p_gb, p_bg = self._p_gb, self._p_bg
        for m in range(start + 1, seq + 1):
            u = _uniform_from(prefix, m, BURST_STREAM)
            bad = not u < p_bg if bad else u < p_gb
        return bad


#: The loss processes a :class:`~channel_models.channel.ChannelParams` accepts.
LossProcess = PerfectLink | BernoulliLoss | GilbertElliott
