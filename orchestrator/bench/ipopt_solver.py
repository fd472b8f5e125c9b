"""A second reference for the D-MPC problem: IPOPT with exact derivatives (casadi).

The controller is fast against SLSQP with finite differences, but that baseline
flatters it; this is what a serious nonlinear solver does with the same problem. The
problem is the reference solver's, written once as a casadi SX graph: the cost (7) over
the formation model (3)-(4) (the leader's inputs by (8), computed per instance and
passed as parameters), the box (1a) as simple bounds and the rate bounds (1b) as linear
constraints. The solver is built once per settings (its graph and derivatives
generated once); per instance only the parameters and the initial guess change, and it
starts from the controller's initial guess. Needs the optional ``bench`` extra
(``pip install -e '.[bench]'``); :func:`ipopt_available` says whether it is there.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from channel_models.checks import FloatArray
from fleet_agents.control.params import MpcSettings
from fleet_agents.errors import ArgumentError
from orchestrator.bench.reference_solver import leader_inputs

__all__ = ["IpoptReference", "IpoptResult", "ipopt_available"]


def ipopt_available() -> bool:
    """Whether casadi (with its IPOPT) can be imported."""
    try:
        import casadi  # noqa: F401
    except ImportError:
        return False
    return True


@dataclass(frozen=True)
class IpoptResult:
    """IPOPT's answer: profile (p, 3), its cost, success flag, iterations, wall time."""

    profile: FloatArray
    cost: float
    success: bool
    status: str
    iterations: int
    solve_time_s: float


class IpoptReference:
    """The D-MPC problem of :mod:`orchestrator.bench.reference_solver`, on IPOPT."""

    def __init__(self, settings: MpcSettings, *, tol: float = 1e-10, max_iter: int = 500) -> None:
        try:
            import casadi as ca
        except ImportError:
            raise ArgumentError(
                "IPOPT needs casadi: expected the bench extra (pip install -e '.[bench]')"
            ) from None
        self.settings = settings
        p = settings.horizon
        w, lim = settings.weights, settings.limits
        u = ca.SX.sym("u", 3 * p)
        par = ca.SX.sym("par", 3 + 3 + 3 * p + 3 * p + 3)  # d, u_prev, own, leader, d_bar
        d, u_prev = par[0:3], par[3:6]
        own = par[6 : 6 + 3 * p]
        lead = par[6 + 3 * p : 6 + 6 * p]
        d_bar = par[6 + 6 * p : 9 + 6 * p]

        def rot(a: Any) -> Any:
            c, s = ca.cos(a), ca.sin(a)
            return ca.vertcat(ca.horzcat(c, s, 0), ca.horzcat(-s, c, 0), ca.horzcat(0, 0, 1))

        cost = 0
        dh = d
        for h in range(p):
            ui, uj = u[3 * h : 3 * h + 3], lead[3 * h : 3 * h + 3]
            a = rot(ui[2])
            dh = a @ dh - a @ ui + a @ rot(-dh[2]) @ uj  # (3)-(4)
            e = dh - d_bar
            cost += w.rho_x * e[0] ** 2 + w.rho_y * e[1] ** 2
            cost += w.rho_theta * ca.sin(e[2] / 2) ** 2 + w.mu * ca.sumsqr(ui)
            du = ui - (u_prev if h == 0 else u[3 * h - 3 : 3 * h])
            cost += w.sigma * ca.sumsqr(du)
            if h < p - 1:
                cost += w.eta * ca.sumsqr(ui - own[3 * h + 3 : 3 * h + 6])
        rates = ca.vertcat(u[0:3] - u_prev, u[3:] - u[:-3])
        opts: dict[str, Any] = {
            "ipopt.print_level": 0,
            "ipopt.sb": "yes",
            "print_time": False,
            "ipopt.tol": tol,
            "ipopt.max_iter": max_iter,
        }
        self._solver = ca.nlpsol("dmpc", "ipopt", {"x": u, "p": par, "f": cost, "g": rates}, opts)
        self._lbx = np.tile(lim.lower, p)
        self._ubx = np.tile(lim.upper, p)
        self._rate = np.tile(lim.rate, p)

    def solve(
        self,
        d: FloatArray,
        u_prev: FloatArray,
        own_profile: FloatArray,
        leader_profile: FloatArray,
        leader_age: int,
        d_bar: FloatArray,
        x0: FloatArray | None = None,
    ) -> IpoptResult:
        """One instance (the arguments of the reference solver); ``x0`` (p, 3) the
        initial guess (default: ``own_profile`` shifted one sample, as the controller)."""
        if x0 is None:
            x0 = np.vstack([own_profile[1:], own_profile[-1:]])
        start = np.clip(x0.reshape(-1), self._lbx, self._ubx)
        par = np.concatenate(
            [
                d,
                u_prev,
                own_profile.reshape(-1),
                leader_inputs(leader_profile, leader_age).reshape(-1),
                d_bar,
            ]
        )
        t0 = time.perf_counter()
        sol = self._solver(
            x0=start, p=par, lbx=self._lbx, ubx=self._ubx, lbg=-self._rate, ubg=self._rate
        )
        elapsed = time.perf_counter() - t0
        stats = self._solver.stats()
        return IpoptResult(
            profile=np.asarray(sol["x"], dtype=np.float64).reshape(-1, 3),
            cost=float(sol["f"]),
            success=bool(stats["success"]),
            status=str(stats["return_status"]),
            iterations=int(stats["iter_count"]),
            solve_time_s=elapsed,
        )
