"""Seeded random D-MPC problem instances, for tests and benchmarks.

An instance is everything one :meth:`DmpcController.step` takes. The generator draws
wedge-like targets, displacement errors (a quarter of them large, so that the input
bounds become active), feasible previous and leader profiles, and leader ages 1..p-1.
"""

from __future__ import annotations

import numpy as np

from channel_models.checks import FloatArray
from fleet_agents.control.instance import MpcInstance
from fleet_agents.control.mpc import initial_guess
from fleet_agents.control.params import InputLimits
from fleet_agents.control.prediction import own_positions

__all__ = [
    "MpcInstance",
    "neighbour_paths",
    "random_instance",
    "random_instances",
    "random_walk_profile",
]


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


# how far (m) a follower can move sideways off its planned path within h = 1..5 samples
# under the paper's limits (sway 0.05 then 0.1 per sample, and turning): a conflict
# closer than 1 m minus this at sample h cannot be avoided by any profile
_REACH_M = (0.05, 0.15, 0.3, 0.45, 0.6)


def neighbour_paths(
    rng: np.random.Generator, inst: MpcInstance, count: int, limits: InputLimits
) -> list[FloatArray]:
    """``count`` neighbours' paths (p, 2) on a collision course with this instance's
    planned path: each passes 0.6-1.4 m from the follower's initial-guess position at a
    random sample 3..p of the horizon (the fleet's constraints engage at the safety
    radius, 1.5 m, so a conflict is seen while it is still this small), closing on it at
    0.1-0.4 m per sample from a random direction (the separation set of ``fleet bench
    mpc``). Paths no profile could keep 1 m from (closer than 1 m minus the follower's
    reach at some sample) are drawn again."""
    guess = initial_guess(inst.own_profile, inst.u_prev, limits.lower, limits.upper, limits.rate)
    own = own_positions(guess)[0]
    p = own.shape[0]
    reach = np.array([_REACH_M[min(h, len(_REACH_M) - 1)] for h in range(p)])
    paths: list[FloatArray] = []
    while len(paths) < count:
        meet = int(rng.integers(min(2, p - 1), p))  # row of the near miss
        angle = rng.uniform(-np.pi, np.pi)
        miss = rng.uniform(0.6, 1.4) * np.array([np.cos(angle), np.sin(angle)])
        heading = rng.uniform(-np.pi, np.pi)
        velocity = rng.uniform(0.1, 0.4) * np.array([np.cos(heading), np.sin(heading)])
        path = own[meet] + miss + (np.arange(p)[:, None] - meet) * velocity
        if (np.sqrt(((own - path) ** 2).sum(axis=1)) >= 1.0 - reach).all():
            paths.append(path)
    return paths
