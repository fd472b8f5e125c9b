"""Reference trajectories of the virtual vehicle V0, as input sequences.

V0 moves by the same kinematics (2) and exactly tracks its reference, so a reference is
a sequence of inputs ``u0_k = [v, s, w]`` (K, 3), with s = 0. Every generator respects
the rate and turn limits it is given, which should be gentler than the gliders' own so
that the outer vehicles of a formation can keep up in turns (an outer vehicle at
lateral offset b on a turn of radius R needs speed ``v (R + b) / R``).
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from channel_models.checks import FloatArray, as_array, finite_float, int_in
from fleet_agents.control.kinematics import vehicle_step, wrap_angle
from fleet_agents.errors import ArgumentError

__all__ = ["lawnmower_path", "random_path", "straight_path", "waypoint_path"]


def _inputs(v: Sequence[float] | FloatArray, w: Sequence[float] | FloatArray) -> FloatArray:
    out = np.zeros((len(v), 3))
    out[:, 0] = v
    out[:, 2] = w
    return out


def straight_path(samples: int, speed: float = 0.3) -> FloatArray:
    """Constant speed (m/sample), no turn."""
    n = int_in("samples", samples, low=1)
    v = finite_float("speed", speed, low=0.0)
    return _inputs(np.full(n, v), np.zeros(n))


def random_path(
    samples: int,
    rng: np.random.Generator,
    speed_min: float = 0.3,
    speed_max: float = 0.35,
    turn_max: float = 0.03,
    turn_rate_max: float = 0.01,
    speed_rate_max: float = 0.01,
) -> FloatArray:
    """The paper's randomly moving V0: bounded random walks of speed and turn rate.

    Speed stays in ``[speed_min, speed_max]`` (m/sample) and changes by at most
    ``speed_rate_max`` per sample; the turn ``w`` stays in ``±turn_max`` (rad/sample)
    and changes by at most ``turn_rate_max``. Seeded by ``rng``.
    """
    n = int_in("samples", samples, low=1)
    lo = finite_float("speed_min", speed_min, low=0.0)
    hi = finite_float("speed_max", speed_max, low=lo)
    wmax = finite_float("turn_max", turn_max, low=0.0)
    dw = finite_float("turn_rate_max", turn_rate_max, low=0.0)
    dv = finite_float("speed_rate_max", speed_rate_max, low=0.0)
    v = np.empty(n)
    w = np.empty(n)
    cur_v, cur_w = 0.5 * (lo + hi), 0.0
    for k in range(n):
        cur_v = float(np.clip(cur_v + rng.uniform(-dv, dv), lo, hi))
        cur_w = float(np.clip(cur_w + rng.uniform(-dw, dw), -wmax, wmax))
        v[k], w[k] = cur_v, cur_w
    return _inputs(v, w)


def lawnmower_path(
    samples: int,
    speed: float = 0.3,
    leg_length: float = 40.0,
    spacing: float = 30.0,
    turn_rate_max: float = 0.005,
) -> FloatArray:
    """A survey pattern: straight legs joined by half turns of diameter ``spacing``.

    Turns alternate left and right; the turn rate ramps by at most ``turn_rate_max``
    per sample, so a turn is slightly wider than ``spacing``.
    """
    n = int_in("samples", samples, low=1)
    v = finite_float("speed", speed, low=1e-6)
    leg = finite_float("leg_length", leg_length, low=0.0)
    width = finite_float("spacing", spacing, low=1e-6)
    dw = finite_float("turn_rate_max", turn_rate_max, low=1e-9)
    w_turn = v / (0.5 * width)
    ws = np.zeros(n)
    k, side, cur = 0, 1.0, 0.0
    while k < n:
        travelled = 0.0
        while k < n and travelled < leg:  # straight leg (ramp the turn out first)
            cur = math.copysign(max(0.0, abs(cur) - dw), cur)
            ws[k] = cur
            travelled += v
            k += 1
        turned = 0.0
        while k < n and turned < math.pi:  # half turn
            target = side * w_turn
            cur = cur + float(np.clip(target - cur, -dw, dw))
            cur = math.copysign(min(abs(cur), math.pi - turned), cur)
            ws[k] = cur
            turned += abs(cur)
            k += 1
        side = -side
    return _inputs(np.full(n, v), ws)


def waypoint_path(
    samples: int,
    waypoints: Sequence[Sequence[float]] | FloatArray,
    start: FloatArray,
    speed: float = 0.3,
    turn_max: float = 0.03,
    turn_rate_max: float = 0.01,
    gain: float = 0.2,
    radius: float = 2.0,
) -> FloatArray:
    """Steer from pose ``start`` (3,) through ``waypoints`` (m, 2) at constant speed.

    Heading control ``w = gain · (bearing - θ)``, limited to ``±turn_max`` and rate
    limited; a waypoint counts as reached within ``radius`` m. After the last one V0
    goes straight on.
    """
    n = int_in("samples", samples, low=1)
    wps = np.asarray(waypoints, dtype=np.float64)
    if wps.ndim != 2 or wps.shape[1] != 2 or len(wps) == 0:
        raise ArgumentError(f"waypoints: expected shape (m, 2) with m >= 1, got {wps.shape}")
    wps = as_array("waypoints", wps, wps.shape)
    q = as_array("start", start, (3,)).copy()
    v = finite_float("speed", speed, low=0.0)
    wmax = finite_float("turn_max", turn_max, low=0.0)
    dw = finite_float("turn_rate_max", turn_rate_max, low=0.0)
    g = finite_float("gain", gain, low=0.0)
    r = finite_float("radius", radius, low=0.0)
    out = np.zeros((n, 3))
    target, cur = 0, 0.0
    for k in range(n):
        while target < len(wps) and math.dist(q[:2], wps[target]) <= r:
            target += 1
        desired = 0.0
        if target < len(wps):
            bearing = math.atan2(wps[target, 1] - q[1], wps[target, 0] - q[0])
            desired = float(np.clip(g * float(wrap_angle(bearing - q[2])), -wmax, wmax))
        cur = cur + float(np.clip(desired - cur, -dw, dw))
        out[k] = (v, 0.0, cur)
        q = vehicle_step(q, out[k])
    return out
