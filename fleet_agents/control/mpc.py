"""The decentralized MPC controller of one agent: Gauss-Newton SQP on OSQP.

At sample k the agent minimizes the cost (7) over its profile ``U = [u_k … u_{k+p-1}]``
subject to (1a)-(1b), with the leader's inputs predicted by (8). The tracking part of
(7) is a sum of squared residuals (6); the effort, smoothness and broadcast parts are
exactly quadratic. Each iteration linearizes the residuals around the current profile
(exact Jacobian), which gives a convex QP in ``U``:

    min ½ Uᵀ P U + qᵀ U   s.t.  l <= A U <= u
    P = 2 JᵀJ + 2(μI + σDᵀD + ηSᵀS),   q = 2Jᵀ(r₀ - J U₀) - 2σDᵀc_σ - 2ηSᵀc_η

``A`` stacks the identity (bounds 1a) and the difference matrix ``D`` (rates 1b, the
first row taken against the input actually applied at k-1). ``A`` never changes; ``P``
is a dense upper triangle whose sparsity never changes, so one OSQP instance is set up
per controller and each iteration only updates ``P``'s values, ``q`` (and once per
sample ``l``, ``u``), warm starts and solves.

The QP's solution is repaired onto the exact feasible set (a sequential clip: each
input into the box intersected with the rate band around its predecessor), and a
backtracking line search between the current profile and the repaired one accepts a
step only if the true nonlinear cost decreases. Both ends are feasible and the set is
convex, so every accepted profile satisfies (1a)-(1b) to rounding.

Fallbacks (never an exception inside the loop):

- The QP fails (any OSQP status other than solved, solved-inaccurate or
  iteration-limit, a non-finite solution, or data OSQP refuses) before any step was
  accepted: the result
  is the initial guess, the previous profile shifted by one sample with its last input
  repeated and clipped feasible. Status ``QP_FAILED``; its first input satisfies
  (1a)-(1b) because ``u_prev`` does.
- With the stability condition enabled, its linearized row makes the QP infeasible:
  the row is dropped for the rest of this sample and the QP solved again. Status
  ``TERMINAL_RELAXED``.

Homing (see :class:`MpcSettings`): far from its slot or pointing away from it, the
follower weighs x and y of (6) alike, so that turning towards the slot is not judged
costlier than flying away; the stability condition is not in force meanwhile.
"""

from __future__ import annotations

import enum
import math
import time
from dataclasses import dataclass, replace

import numpy as np

from channel_models.checks import FloatArray, as_array, int_in
from fleet_agents.control.params import MpcSettings
from fleet_agents.control.prediction import (
    HorizonModel,
    leader_inputs,
    measure,
    predict_displacements,
)
from fleet_agents.control.qp import Csc, OsqpSolver, QpStatus
from fleet_agents.errors import ArgumentError, SolverError

__all__ = ["DmpcController", "SolveStatus", "StepResult", "initial_guess"]

_ACCEPTED_QP = {QpStatus.SOLVED, QpStatus.SOLVED_INACCURATE, QpStatus.MAX_ITER_REACHED}
_INFEASIBLE_QP = {QpStatus.PRIMAL_INFEASIBLE, QpStatus.PRIMAL_INFEASIBLE_INACCURATE}
# Tolerance on u_prev lying inside the box (1a): it is the input actually applied, which
# this controller always returns inside the box; rounding in a record may add a little.
_BOX_TOL = 1e-9


class SolveStatus(enum.Enum):
    """How one control step ended."""

    CONVERGED = "converged"
    """The step or cost change fell below tolerance, or no step decreased the cost."""
    ITERATION_LIMIT = "iteration_limit"
    """``max_iterations`` reached; the best profile found is returned."""
    TERMINAL_RELAXED = "terminal_relaxed"
    """The stability condition made the QP infeasible and was dropped for this sample."""
    QP_FAILED = "qp_failed"
    """The QP solver failed; the best feasible profile so far (or the fallback) is used."""
    HOLD = "hold"
    """No information on the leader yet: the previous profile, shifted, is applied."""


@dataclass(frozen=True)
class StepResult:
    """The outcome of one control step.

    ``u`` (3,) is the input to apply now (row 0 of ``profile``); ``profile`` (p, 3) is
    the optimized profile to broadcast; ``cost`` the true nonlinear cost (7) of it;
    ``predicted`` (p+1, 3) the displacements (5) it leads to; ``solve_time_s`` the wall
    time of the whole step.
    """

    u: FloatArray
    profile: FloatArray
    cost: float
    status: SolveStatus
    iterations: int
    solve_time_s: float
    predicted: FloatArray
    terminal_margin: float | None = None
    """``r_k - g(u_{k+p-1})`` of condition (9) when it was active, else ``None``."""
    homing: bool = False
    """Solved with the homing weights (far from the slot), not the method's."""


def initial_guess(
    own_profile: FloatArray,
    u_prev: FloatArray,
    lower: FloatArray,
    upper: FloatArray,
    rate: FloatArray,
) -> FloatArray:
    """The previous profile shifted by one sample, last row repeated, clipped feasible.

    ``own_profile`` (p, 3) was broadcast at k-1 (row 0 is the input at k-1). Returns a
    (p, 3) profile satisfying (1a)-(1b) after ``u_prev``.
    """
    shifted = np.vstack([own_profile[1:], own_profile[-1:]])
    return _repair(shifted, u_prev, lower, upper, rate)


def _repair(
    u: FloatArray, u_prev: FloatArray, lower: FloatArray, upper: FloatArray, rate: FloatArray
) -> FloatArray:
    """Sequentially clip ``u`` (p, 3) into the box and the rate band of its predecessor.

    Returns a new (p, 3) array satisfying (1a)-(1b) exactly (to rounding), provided
    ``u_prev`` lies in the box. A point that already satisfies them is unchanged.
    """
    lo_box, hi_box, rt = lower.tolist(), upper.tolist(), rate.tolist()
    prev = u_prev.tolist()
    rows = u.tolist()
    for row in rows:
        for j in range(3):
            lo = max(lo_box[j], prev[j] - rt[j])
            hi = min(hi_box[j], prev[j] + rt[j])
            x = row[j]
            row[j] = lo if x < lo else hi if x > hi else x
        prev = row
    return np.array(rows)


def _dense_upper_pattern(n: int) -> tuple[FloatArray, FloatArray]:
    """Row and column indices of a dense upper triangle in CSC order (column-major)."""
    rows, cols = [], []
    for j in range(n):
        for i in range(j + 1):
            rows.append(i)
            cols.append(j)
    return np.array(rows), np.array(cols)


class DmpcController:
    """One agent's D-MPC: set up once (one OSQP instance), then :meth:`step` per sample.

    Stateful only for the stability condition (9)-(10), which needs the previous
    sample's prediction; call :meth:`reset` when the leader or the shape changes.
    """

    def __init__(self, settings: MpcSettings | None = None) -> None:
        self.settings = settings or MpcSettings()
        s = self.settings
        p = s.horizon
        n = 3 * p
        self.model = HorizonModel(p, s.weights)
        w = s.weights
        level = max(w.rho_x, w.rho_y)
        self._homing_model = HorizonModel(p, replace(w, rho_x=level, rho_y=level))
        self._homing = False
        lim = s.limits
        self._lower, self._upper, self._rate = lim.lower, lim.upper, lim.rate
        self._p_rows, self._p_cols = _dense_upper_pattern(n)
        # OSQP computes its Ruiz scaling once, at setup: set it up on a representative
        # Gauss-Newton Hessian (a follower 2 m behind a leader cruising straight).
        cruise = np.tile(0.5 * (lim.lower + lim.upper), (p, 1))
        nominal = self.model.linearize(cruise, np.array([2.0, 0.0, 0.0]), cruise, np.zeros(3))
        hq = 2.0 * nominal.jacobian.T @ nominal.jacobian + self.model.quadratic_hessian
        p_mat = Csc.from_entries((n, n), self._p_rows, self._p_cols, hq[self._p_rows, self._p_cols])
        # A = [I; D] (+ the terminal row (9) with placeholder values: the pattern is what
        # matters); its values change only in the terminal row.
        a_dense = np.vstack([np.eye(n), self.model.difference])
        n_rows = 2 * n
        self._terminal_row: int | None = None
        if s.terminal_constraint:
            term = np.zeros((1, n))
            term[0, n - 3 :] = 1.0
            a_dense = np.vstack([a_dense, term])
            self._terminal_row = n_rows
            n_rows += 1
        a_mat = Csc.from_dense(a_dense)
        self._a_data = a_mat.data.copy()
        if self._terminal_row is not None:
            # positions in CSC data order of the terminal row's three entries
            self._terminal_idx = np.flatnonzero(a_mat.indices == self._terminal_row)
        self._l = np.concatenate([np.tile(self._lower, p), np.tile(-self._rate, p)])
        self._u = np.concatenate([np.tile(self._upper, p), np.tile(self._rate, p)])
        if self._terminal_row is not None:
            self._l = np.append(self._l, -np.inf)
            self._u = np.append(self._u, np.inf)
        self._solver = OsqpSolver(
            p_mat,
            np.zeros(n),
            a_mat,
            self._l,
            self._u,
            verbose=False,
            eps_abs=s.osqp_eps,
            eps_rel=s.osqp_eps,
            polishing=False,
            warm_starting=True,
            max_iter=s.osqp_max_iter,
            scaling=10,
            # rho adapts every 25 iterations: a count, never a time (adaptation timed by
            # the measured setup time would make results depend on the wall clock)
            adaptive_rho_interval=25,
        )
        self._q_lin_diff = self.model.difference.T
        self._y = np.zeros(n_rows)
        self._prev_prediction: FloatArray | None = None
        self._prev_u_prev: FloatArray | None = None

    # -- public API ---------------------------------------------------------------------

    @property
    def horizon(self) -> int:
        """The prediction horizon ``p``."""
        return self.settings.horizon

    def reset(self) -> None:
        """Forget the previous sample (the stability condition restarts next step)."""
        self._prev_prediction = None
        self._prev_u_prev = None
        self._homing = False

    def _update_homing(self, d: FloatArray, d_bar: FloatArray) -> bool:
        """Enter homing beyond the thresholds, leave it below half of both."""
        s = self.settings
        heading = abs(math.remainder(float(d[2] - d_bar[2]), math.tau))
        distance = math.hypot(float(d[0] - d_bar[0]), float(d[1] - d_bar[1]))
        if heading > s.homing_heading_rad or distance > s.homing_distance_m:
            homing = True
        else:
            homing = self._homing and (
                heading > 0.5 * s.homing_heading_rad or distance > 0.5 * s.homing_distance_m
            )
        if homing != self._homing:
            self._prev_prediction = None  # the stability condition restarts
            self._prev_u_prev = None
        self._homing = homing
        return homing

    def step(
        self,
        d: FloatArray,
        u_prev: FloatArray,
        own_profile: FloatArray | None,
        leader_profile: FloatArray,
        leader_age: int,
        d_bar: FloatArray,
    ) -> StepResult:
        """Compute the input to apply at sample k and the profile to broadcast.

        Args:
            d: (3,) measured displacement ``d^{ji}_k`` of the leader in this vehicle's
               frame (m, m, rad).
            u_prev: (3,) the input actually applied at k-1; must satisfy (1a).
            own_profile: (p, 3) the profile this agent broadcast at k-1, or ``None`` on
               the first sample (then ``u_prev`` repeated stands for it).
            leader_profile: (p, 3) the leader's latest profile.
            leader_age: ``τ >= 0``, how many samples old ``leader_profile`` is (1 in the
               synchronous case of the paper; 0 for a profile valid from k on).
            d_bar: (3,) the desired displacement ``d̄^{ji}``.
        """
        t0 = time.perf_counter()
        p = self.horizon
        d = as_array("d", d, (3,))
        u_prev = as_array("u_prev", u_prev, (3,))
        if own_profile is None:
            own = np.tile(u_prev, (p, 1))
        else:
            own = as_array("own_profile", own_profile, (p, 3))
        lead = as_array("leader_profile", leader_profile, (p, 3))
        age = int_in("leader_age", leader_age, low=0)
        d_bar = as_array("d_bar", d_bar, (3,))
        if (u_prev < self._lower - _BOX_TOL).any() or (u_prev > self._upper + _BOX_TOL).any():
            raise ArgumentError(
                f"u_prev: expected an input inside the bounds (1a) [{self._lower.tolist()}, "
                f"{self._upper.tolist()}], got {u_prev.tolist()}"
            )
        u_prev = np.clip(u_prev, self._lower, self._upper)
        homing = self._update_homing(d, d_bar)
        return self._solve(d, u_prev, own, leader_inputs(lead, age), d_bar, t0, homing)

    # -- internals ----------------------------------------------------------------------

    def _solve(
        self,
        d: FloatArray,
        u_prev: FloatArray,
        own: FloatArray,
        uj: FloatArray,
        d_bar: FloatArray,
        t0: float,
        homing: bool,
    ) -> StepResult:
        s = self.settings
        model = self._homing_model if homing else self.model
        n = 3 * s.horizon
        c_sigma, c_eta = model.quadratic_offsets(u_prev, own)
        w = s.weights
        q_const = -2.0 * w.sigma * (self._q_lin_diff @ c_sigma)
        q_const[: c_eta.size] -= 2.0 * w.eta * c_eta
        # rate rows of the first input are taken against u_prev
        self._l[n : n + 3] = u_prev - self._rate
        self._u[n : n + 3] = u_prev + self._rate
        r_k = None if homing else self._terminal_bound(d, u_prev, own, uj, d_bar)
        if self._terminal_row is not None:
            self._l[self._terminal_row] = -np.inf
            self._u[self._terminal_row] = np.inf
        bounds_stale = True  # l, u go to OSQP with the first QP update below

        u_cur = initial_guess(own, u_prev, self._lower, self._upper, self._rate)
        flat = u_cur.reshape(-1)
        lists = (d.tolist(), uj.tolist(), d_bar.tolist(), u_prev.tolist(), own.tolist())
        penalty = 0.0  # ℓ1 merit weight of (9); 0 while the condition is not in force

        def merit(u: FloatArray) -> tuple[float, float]:
            """(true cost, merit): merit = cost + penalty · violation of (9)."""
            c = model.cost(u.tolist(), *lists)
            if penalty == 0.0:
                return c, c
            assert r_k is not None
            viol = max(0.0, self._terminal_value(u[-1], d, uj, d_bar, own) - r_k)
            return c, c + penalty * viol

        cost, phi = merit(u_cur)
        status = SolveStatus.ITERATION_LIMIT
        relaxed = False
        iterations = 0
        while iterations < s.max_iterations:
            iterations += 1
            lin = model.linearize(u_cur, d, uj, d_bar)
            jac = lin.jacobian
            hess = 2.0 * (jac.T @ jac) + model.quadratic_hessian
            q = 2.0 * (jac.T @ (lin.residuals - jac @ flat)) + q_const
            try:
                if r_k is not None and not relaxed:
                    self._update_terminal_row(u_cur, d, uj, d_bar, own, r_k)
                    bounds_stale = False
                px = hess[self._p_rows, self._p_cols]
                if bounds_stale:
                    self._solver.update(q=q, Px=px, l=self._l, u=self._u)
                    bounds_stale = False
                else:
                    self._solver.update(q=q, Px=px)
                self._solver.warm_start(x=flat, y=self._y)
                res = self._solver.solve()
                if res.status in _INFEASIBLE_QP and r_k is not None and not relaxed:
                    relaxed = True
                    penalty = 0.0
                    self._relax_terminal()
                    res = self._solver.solve()
            except SolverError:
                # OSQP refused the data (e.g. non-finite values): a failed QP, not a crash;
                # an ArgumentError here would be a bug, and propagates
                status = SolveStatus.QP_FAILED
                break
            x = res.x
            if res.status not in _ACCEPTED_QP or not np.isfinite(x).all():
                status = SolveStatus.QP_FAILED
                break
            self._y = res.y
            if r_k is not None and not relaxed:
                assert self._terminal_row is not None
                penalty = max(penalty, 2.0 * abs(float(res.y[self._terminal_row])), 1.0)
                cost, phi = merit(u_cur)
            terminal_ok = phi <= cost + 1e-6 * max(1.0, abs(r_k or 0.0)) * max(penalty, 1.0)
            # decrease the Gauss-Newton model predicts for this step: m(U) - m(x)
            model_decrease = 0.5 * float(flat @ hess @ flat) + float(q @ flat) - res.objective
            if model_decrease <= s.cost_rtol * cost and terminal_ok:
                status = SolveStatus.CONVERGED
                break
            cand = _repair(x.reshape(-1, 3), u_prev, self._lower, self._upper, self._rate)
            step = cand - u_cur
            size = float(np.abs(step).max())
            if size < s.step_tol:
                status = SolveStatus.CONVERGED
                break
            alpha = 1.0
            trial = cand
            trial_cost, trial_phi = merit(trial)
            n_back = 0
            while trial_phi >= phi and n_back < s.max_line_search and alpha * size >= s.step_tol:
                alpha *= 0.5
                n_back += 1
                trial = u_cur + alpha * step
                trial_cost, trial_phi = merit(trial)
            if trial_phi >= phi:
                status = SolveStatus.CONVERGED  # no descent along the Gauss-Newton step
                break
            actual = cost - trial_cost
            u_cur, flat, cost, phi = trial, trial.reshape(-1), trial_cost, trial_phi
            terminal_ok = phi <= cost + 1e-6 * max(1.0, abs(r_k or 0.0)) * max(penalty, 1.0)
            # A full step on which the model predicted the true decrease to within the
            # tolerance leaves too little for another QP to find: stop here.
            if (
                alpha * size < s.step_tol
                or (alpha == 1.0 and abs(actual - model_decrease) <= s.cost_rtol * cost)
            ) and terminal_ok:
                status = SolveStatus.CONVERGED
                break
        if relaxed and status is not SolveStatus.QP_FAILED:
            status = SolveStatus.TERMINAL_RELAXED
        predicted = predict_displacements(d, u_cur, uj)
        margin = None
        if r_k is not None:
            margin = r_k - self._terminal_value(u_cur[-1], d, uj, d_bar, own)
        if not homing:
            self._prev_prediction = predicted
            self._prev_u_prev = u_prev
        return StepResult(
            u=u_cur[0].copy(),
            profile=u_cur,
            cost=cost,
            status=status,
            iterations=iterations,
            solve_time_s=time.perf_counter() - t0,
            predicted=predicted,
            terminal_margin=margin,
            homing=homing,
        )

    # -- stability condition (9)-(10) ---------------------------------------------------

    def _terminal_bound(
        self,
        d: FloatArray,
        u_prev: FloatArray,
        own: FloatArray,
        uj: FloatArray,
        d_bar: FloatArray,
    ) -> float | None:
        """``r_k`` of (10), or ``None`` when the condition is off or has no history."""
        if self._terminal_row is None or self._prev_prediction is None:
            return None
        assert self._prev_u_prev is not None
        w = self.settings.weights
        p = self.horizon
        # predictions of k..k+p-1 made now and at k-1, both with the profile of k-1
        now = predict_displacements(d, own[1:], uj[: p - 1])
        before = self._prev_prediction[1 : p + 1]
        du = u_prev - self._prev_u_prev
        stage = (
            float(measure(d, d_bar, w)) + w.mu * float(u_prev @ u_prev) + w.sigma * float(du @ du)
        )
        drift = float(measure(now, d_bar, w).sum() - measure(before, d_bar, w).sum())
        return stage - drift

    def _candidate(self, u_last: FloatArray, own: FloatArray) -> FloatArray:
        """The previous profile shifted, completed with ``u_last`` (the (9) candidate)."""
        return np.vstack([own[1:], u_last[None, :]])

    def _terminal_value(
        self,
        u_last: FloatArray,
        d: FloatArray,
        uj: FloatArray,
        d_bar: FloatArray,
        own: FloatArray,
    ) -> float:
        """Left-hand side of (9) for a last input ``u_last`` (3,)."""
        w = self.settings.weights
        d_end = predict_displacements(d, self._candidate(u_last, own), uj)[-1]
        du = u_last - own[-1]
        return (
            float(measure(d_end, d_bar, w))
            + w.mu * float(u_last @ u_last)
            + w.sigma * float(du @ du)
        )

    def _update_terminal_row(
        self,
        u_cur: FloatArray,
        d: FloatArray,
        uj: FloatArray,
        d_bar: FloatArray,
        own: FloatArray,
        r_k: float,
    ) -> None:
        """Linearize (9) in the last input around the current iterate and load the row."""
        assert self._terminal_row is not None
        w = self.settings.weights
        z = u_cur[-1]
        disp, jac = self.model.displacement_jacobian(self._candidate(z, own), d, uj)
        e = disp[-1] - d_bar
        grad_measure = np.array(
            [2.0 * w.rho_x * e[0], 2.0 * w.rho_y * e[1], 0.5 * w.rho_theta * np.sin(e[2])]
        )
        grad = grad_measure @ jac[-1, :, -1, :] + 2.0 * w.mu * z + 2.0 * w.sigma * (z - own[-1])
        value = self._terminal_value(z, d, uj, d_bar, own)
        self._a_data[self._terminal_idx] = grad
        self._l[self._terminal_row] = -np.inf
        self._u[self._terminal_row] = r_k - value + float(grad @ z)
        self._solver.update(Ax=self._a_data, l=self._l, u=self._u)

    def _relax_terminal(self) -> None:
        assert self._terminal_row is not None
        self._l[self._terminal_row] = -np.inf
        self._u[self._terminal_row] = np.inf
        self._solver.update(l=self._l, u=self._u)
