"""Packet timing: time on the wire and acoustic propagation delay.

A packet of ``bits`` sent at ``t_send`` over ``distance_m`` arrives completely at
``t_send + bits / bitrate_bps + distance_m / sound_speed`` (s).
"""

from __future__ import annotations

from channel_models.checks import finite_float, int_in
from channel_models.errors import ArgumentError

__all__ = ["DEFAULT_SOUND_SPEED", "positive_float", "propagation_delay", "transmission_time"]

#: Nominal speed of sound in sea water (m/s).
DEFAULT_SOUND_SPEED = 1500.0


def positive_float(name: str, value: object) -> float:
    """Return ``value`` as a finite float > 0 or raise :class:`ArgumentError`."""
    out = finite_float(name, value)
    if not out > 0.0:
        raise ArgumentError(f"{name}: expected a finite number > 0, got {value!r}")
    return out


def propagation_delay(distance_m: float, sound_speed: float = DEFAULT_SOUND_SPEED) -> float:
    """Acoustic travel time (s) over ``distance_m`` (m >= 0) at ``sound_speed`` (m/s > 0)."""
    d = finite_float("distance_m", distance_m, low=0.0)
    c = positive_float("sound_speed", sound_speed)
    return d / c


def transmission_time(bits: int, bitrate_bps: float) -> float:
    """Time on the wire (s) of ``bits`` (int >= 0) at ``bitrate_bps`` (bit/s > 0)."""
    n = int_in("bits", bits, low=0)
    return n / positive_float("bitrate_bps", bitrate_bps)
