"""Direct-sequence CDMA multiple access: interference of overlapping packets.

At a receiver, a packet occupies its arrival interval ``[arrival - T, arrival]`` (s),
``T = bits / bitrate`` its time on the wire. Every other packet whose interval overlaps
the target's interferes with power ``I_j · o_j``: its received power (linear, µPa², from
the link budget at its own distance to the receiver) weighted by the fraction ``o_j`` of
the target's duration it overlaps. After despreading with processing gain ``G``::

    Eb / (N0 + I0) = G · S / (N + Σ_j o_j I_j)

(S, N, I linear powers in the band), the input of the BPSK bit error rate.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from dataclasses import dataclass

from channel_models.checks import finite_float
from channel_models.errors import ArgumentError

__all__ = ["CdmaModel", "interference_power", "overlap_fraction"]


def overlap_fraction(
    target_start: float, target_end: float, other_start: float, other_end: float
) -> float:
    """Fraction in [0, 1] of ``[target_start, target_end]`` (s) covered by the other one.

    The target must have positive duration; the other one non-negative duration.
    Intervals that only touch overlap 0.
    """
    ts = finite_float("target_start", target_start)
    te = finite_float("target_end", target_end)
    os_ = finite_float("other_start", other_start)
    oe = finite_float("other_end", other_end)
    if not te > ts:
        raise ArgumentError(
            f"target_end: expected a number > target_start = {ts!r}, got {target_end!r}"
        )
    if not oe >= os_:
        raise ArgumentError(
            f"other_end: expected a number >= other_start = {os_!r}, got {other_end!r}"
        )
    return _overlap(ts, te, os_, oe)


def _overlap(ts: float, te: float, os_: float, oe: float) -> float:
    width = (te if te < oe else oe) - (ts if ts > os_ else os_)
    return width / (te - ts) if width > 0.0 else 0.0


def interference_power(
    target: tuple[float, float], others: Iterable[tuple[float, float, float]]
) -> float:
    """``Σ_j o_j I_j`` for ``target = (start, end)`` and ``others = (start, end, power)``.

    Times in s, powers linear (e.g. µPa²) and >= 0. Summed in the order given.
    """
    ts, te = target
    if not te > ts:
        raise ArgumentError(f"target: expected (start, end) with end > start, got {target!r}")
    total = 0.0
    for i, (os_, oe, power) in enumerate(others):
        if not (power >= 0.0 and math.isfinite(power)):
            raise ArgumentError(f"others[{i}]: expected a finite power >= 0, got {power!r}")
        total += _overlap(ts, te, os_, oe) * power
    return total


@dataclass(frozen=True)
class CdmaModel:
    """DS-CDMA with ``processing_gain`` G >= 1 (chips per bit, linear).

    The default 31 is a length-31 Gold / m-sequence spreading code: a modelling choice.
    """

    processing_gain: float = 31.0

    def __post_init__(self) -> None:
        gain = finite_float("processing_gain", self.processing_gain, low=1.0)
        object.__setattr__(self, "processing_gain", gain)

    def effective_ebn0(self, signal: float, noise: float, interference: float) -> float:
        """``G · S / (N + I)`` (linear) from linear powers S >= 0, N > 0, I >= 0."""
        s = finite_float("signal", signal, low=0.0)
        n = finite_float("noise", noise, low=0.0)
        i = finite_float("interference", interference, low=0.0)
        if not n > 0.0:
            raise ArgumentError(f"noise: expected a finite number > 0, got {noise!r}")
        return self.processing_gain * s / (n + i)
