"""Seeded random D-MPC problem instances, for tests and benchmarks.

An instance is everything one :meth:`DmpcController.step` takes. The generator draws
wedge-like targets, displacement errors (a quarter of them large, so that the input
bounds become active), feasible previous and leader profiles, and leader ages 1..p-1.
"""

from __future__ import annotations

import numpy as np

from channel_models.checks import FloatArray
from fleet_agents.control.instance import MpcInstance
from fleet_agents.control.params import InputLimits

__all__ = ["MpcInstance", "random_instance", "random_instances", "random_walk_profile"]


def random_walk_profile(
    rng: np.random.Generator,
    start: FloatArray,
    horizon: int,
    limits: InputLimits,
    include_start: bool = True,
) -> FloatArray:
    """A (p, 3) profile satisfying (1a)-(1b): a random walk of rate-bounded steps.

    Row 0 is ``start`` when ``include_start``, else one step away from it.
    """
    rows = []
    cur = np.clip(start, limits.lower, limits.upper)
    for h in range(horizon):
        if h > 0 or not include_start:
            step = rng.uniform(-1.0, 1.0, 3) * limits.rate
            cur = np.clip(cur + step, limits.lower, limits.upper)
        rows.append(cur)
    return np.array(rows)


def random_instance(rng: np.random.Generator, horizon: int, limits: InputLimits) -> MpcInstance:
    """Draw one instance (see the module docstring)."""
    a = rng.uniform(1.0, 3.0)
    b = rng.choice([-1.0, 0.0, 1.0]) * rng.uniform(0.5, 3.0)
    d_bar = np.array([a, b, 0.0])
    large = rng.random() < 0.25
    scale = np.array([1.5, 1.5, 0.4]) if large else np.array([0.3, 0.3, 0.1])
    d = d_bar + rng.normal(size=3) * scale
    u_prev = rng.uniform(limits.lower, limits.upper)
    own = random_walk_profile(rng, u_prev, horizon, limits)
    lead_start = rng.uniform(limits.lower, limits.upper)
    leader = random_walk_profile(rng, lead_start, horizon, limits)
    age = int(rng.integers(1, max(2, horizon)))
    return MpcInstance(d, u_prev, own, leader, age, d_bar)


def random_instances(
    seed: int, count: int, horizon: int, limits: InputLimits | None = None
) -> list[MpcInstance]:
    """``count`` instances from one seed (the same seed gives the same list)."""
    rng = np.random.default_rng(seed)
    lim = limits or InputLimits()
    return [random_instance(rng, horizon, lim) for _ in range(count)]
