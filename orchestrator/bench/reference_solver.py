"""Reference solver of the exact nonlinear D-MPC problem: SciPy SLSQP.

The analogue of the paper's ``fmincon`` (SQP with a quasi-Newton Hessian and, by
default, finite-difference gradients). It shares no numerical code with the controller:
the prediction iterates the formation model (3)-(4) literally, one sample at a time with
the matrices ``A``, ``B``, ``E``, and the cost (6)-(7) is written term by term. It exists
for tests and benchmarks only; it is orders of magnitude slower than the controller.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
from scipy.optimize import minimize

from channel_models.checks import FloatArray
from fleet_agents.control.kinematics import formation_step
from fleet_agents.control.params import MpcSettings

__all__ = ["ReferenceResult", "leader_inputs", "reference_cost", "solve_reference"]


def leader_inputs(profile: FloatArray, age: int) -> FloatArray:
    """Eq. (8) written out case by case: the leader's inputs over the follower's
    horizon, from its profile broadcast ``age`` samples ago."""
    p = profile.shape[0]
    out = np.empty_like(profile)
    for l in range(p):  # noqa: E741 - the paper's index
        out[l] = profile[l + age] if l <= p - 1 - age else profile[p - 1]
    return out


def reference_cost(
    u: FloatArray,
    d: FloatArray,
    u_prev: FloatArray,
    own_profile: FloatArray,
    leader_profile: FloatArray,
    leader_age: int,
    d_bar: FloatArray,
    settings: MpcSettings,
) -> float:
    """The cost (7) of a profile ``u`` (p, 3), term by term from the paper."""
    w = settings.weights
    p = settings.horizon
    uj = leader_inputs(leader_profile, leader_age)
    total = 0.0
    dh = d.copy()
    for h in range(1, p + 1):
        dh = formation_step(dh, u[h - 1], uj[h - 1])
        e = dh - d_bar
        total += w.rho_x * e[0] ** 2 + w.rho_y * e[1] ** 2 + w.rho_theta * math.sin(e[2] / 2) ** 2
        total += w.mu * float(u[h - 1] @ u[h - 1])
        du = u[h - 1] - (u_prev if h == 1 else u[h - 2])
        total += w.sigma * float(du @ du)
    for h in range(1, p):
        dev = u[h - 1] - own_profile[h]
        total += w.eta * float(dev @ dev)
    return total


@dataclass(frozen=True)
class ReferenceResult:
    """SLSQP's answer: profile (p, 3), its cost, success flag, iterations, wall time."""

    profile: FloatArray
    cost: float
    success: bool
    message: str
    iterations: int
    solve_time_s: float


def solve_reference(
    d: FloatArray,
    u_prev: FloatArray,
    own_profile: FloatArray,
    leader_profile: FloatArray,
    leader_age: int,
    d_bar: FloatArray,
    settings: MpcSettings,
    x0: FloatArray | None = None,
    *,
    ftol: float = 1e-12,
    maxiter: int = 500,
) -> ReferenceResult:
    """Solve the D-MPC problem of one sample with SLSQP (finite-difference gradients).

    ``x0`` (p, 3) is the starting profile (default: ``own_profile`` shifted one sample).
    The rate bounds (1b) are linear inequalities, the box (1a) simple bounds.
    """
    p = settings.horizon
    lim = settings.limits
    n = 3 * p
    if x0 is None:
        x0 = np.vstack([own_profile[1:], own_profile[-1:]])
    start = np.clip(x0.reshape(-1), np.tile(lim.lower, p), np.tile(lim.upper, p))
    diff = np.eye(n) - np.eye(n, k=-3)
    offset = np.zeros(n)
    offset[:3] = u_prev
    rate = np.tile(lim.rate, p)
    constraints = [
        {"type": "ineq", "fun": lambda x: rate - (diff @ x - offset), "jac": lambda x: -diff},
        {"type": "ineq", "fun": lambda x: rate + (diff @ x - offset), "jac": lambda x: diff},
    ]
    bounds = list(zip(np.tile(lim.lower, p), np.tile(lim.upper, p), strict=True))

    def fun(x: FloatArray) -> float:
        return reference_cost(
            x.reshape(p, 3), d, u_prev, own_profile, leader_profile, leader_age, d_bar, settings
        )

    t0 = time.perf_counter()
    res = minimize(
        fun,
        start,
        method="SLSQP",
        bounds=bounds,
        constraints=constraints,
        options={"ftol": ftol, "maxiter": maxiter},
    )
    elapsed = time.perf_counter() - t0
    profile = np.asarray(res.x, dtype=np.float64).reshape(p, 3)
    return ReferenceResult(
        profile=profile,
        cost=float(res.fun),
        success=bool(res.success),
        message=str(res.message),
        iterations=int(res.nit),
        solve_time_s=elapsed,
    )
