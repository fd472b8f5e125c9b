"""The decentralized MPC controller of one agent: Gauss-Newton SQP on OSQP.

At sample k the agent minimizes the cost (7) over its profile ``U = [u_k … u_{k+p-1}]``
subject to (1a)-(1b), with the leader's inputs predicted by (8). The tracking part of
(7) is a sum of squared residuals (6); the effort, smoothness and broadcast parts are
exactly quadratic. Each iteration linearizes the residuals around the current profile
(exact Jacobian), which gives a convex QP in ``U``:

    min ½ Uᵀ P U + qᵀ U   s.t.  l <= A U <= u
    P = 2 JᵀJ + 2(μI + σDᵀD + ηSᵀS),   q = 2Jᵀ(r₀ - J U₀) - 2σDᵀc_σ - 2ηSᵀc_η

``A`` stacks the identity (bounds 1a) and the difference matrix ``D`` (rates 1b, the
first row taken against the input actually applied at k-1). ``A``'s pattern never
changes (only the optional rows below change values); ``P`` is a dense upper triangle
whose sparsity never changes, so one OSQP instance is set up per controller (a second,
with slacks, for the separation constraints) and each iteration only updates values,
``q`` and the bounds, warm starts and solves.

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
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

from channel_models.checks import FloatArray, as_array, int_in
from fleet_agents.control.params import MpcSettings
from fleet_agents.control.prediction import (
    HorizonModel,
    leader_inputs,
    measure,
    own_path,
    own_positions,
    predict_displacements,
    slot_target,
)
from fleet_agents.control.qp import Csc, OsqpSolver, QpStatus
from fleet_agents.errors import ArgumentError, SolverError

__all__ = ["DmpcController", "SolveStatus", "StepResult", "initial_guess"]

_ACCEPTED_QP = {QpStatus.SOLVED, QpStatus.SOLVED_INACCURATE, QpStatus.MAX_ITER_REACHED}
_INFEASIBLE_QP = {QpStatus.PRIMAL_INFEASIBLE, QpStatus.PRIMAL_INFEASIBLE_INACCURATE}
# The separation constraints are soft: a slack σ >= 0 per row, priced λσ + ρσ² in the QP
# and in the merit of the line search. λ is an exact penalty (far above any marginal
# tracking cost of (7) at the fleet's scales), so the constraints hold whenever the
# linearized problem can meet them; the slack only keeps an impossible one feasible.
_SLACK_LINEAR = 1e4
# The half-plane of each separation row is turned clockwise from the line of centres:
# ``nᵀ(p - o) >= r`` with any unit ``n`` still implies ``|p - o| >= r``, and turning
# every vehicle's the same way breaks the mirror symmetry of two vehicles crossing
# (each pushed straight away from the other, both stop where their paths meet): both
# give way to the right, as vessels do, and they pass.
_GIVE_WAY_RAD = 0.35
_GIVE_WAY = np.array(
    [
        [math.cos(_GIVE_WAY_RAD), math.sin(_GIVE_WAY_RAD)],
        [-math.sin(_GIVE_WAY_RAD), math.cos(_GIVE_WAY_RAD)],
    ]
)
_SLACK_QUADRATIC = 1e3
# The consistency rows are hard in the QP (their floors lowered to hold the current
# profile, so it stays feasible) and a drift past them, which linearization leaves, is
# priced in the merit at this multiple of a separation shortfall: the neighbours'
# margins rely on it, so it gives way after their separation does (measured with the
# rule's first form, a box held over the whole horizon: at the same price a plan short
# of separation drifted 0.13 m against a 0.1 m setting; at this one, 0.109 m).
_DRIFT_PRICE = 10.0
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
    the optimized profile to broadcast; ``cost`` the true nonlinear cost (7) of it
    (with neighbours near, plus the separation penalty and the consistency rule's
    drift penalty, both 0 when every such constraint holds);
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
    neighbours: int = 0
    """How many neighbours' paths had separation constraints."""
    separation_shortfall: float = 0.0
    """Largest ``min_separation_m - distance`` over the horizon of the returned
    profile to those paths (m), 0 when it keeps every separation."""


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
    pairs = list(zip(range(3), lo_box, hi_box, rt, strict=True))
    for row in rows:
        for j, lo_j, hi_j, rt_j in pairs:
            # lo = max(lo_j, prev - rt), hi = min(hi_j, prev + rt), as max/min pick them
            lo = prev[j] - rt_j
            if not lo > lo_j:
                lo = lo_j
            hi = prev[j] + rt_j
            if not hi < hi_j:
                hi = hi_j
            x = row[j]
            row[j] = lo if x < lo else hi if x > hi else x
        prev = row
    return np.array(rows)


def _shortfall(pos: FloatArray, near: list[FloatArray], r_min: float | FloatArray) -> FloatArray:
    """``max(0, r_min - |p_h - o_h|)`` (len(near), p) for the positions ``pos`` (p, 2);
    ``r_min`` is one distance, or one per near path (len(near),)."""
    gaps = np.stack([np.sqrt(((pos - path) ** 2).sum(axis=1)) for path in near])
    kept = np.asarray(r_min)
    out: FloatArray = np.maximum(0.0, (kept[:, None] if kept.ndim else kept) - gaps)
    return out


def _behind(d: FloatArray, d_bar: FloatArray) -> bool:
    """``x < x̄``: the leader is nearer ahead, in the vehicle's own frame, than the cost
    wants it. With the heading near the leader's, the slot is behind the vehicle; with
    it far off, this is the cost's view (its error in the vehicle's frame), not the
    slot's bearing."""
    return float(d[0]) < float(d_bar[0])


def _turned_round_near(
    d: FloatArray, d_bar: FloatArray, u_leader: FloatArray, w_max: float
) -> bool:
    """The vehicle points more than a right angle off its slot's heading (it flies
    against the fleet) and is nearer its slot than the ground a half turn at ``w_max``
    loses to the leader (``|v_leader| π / w_max``, 9.4 m at the paper's 0.3 m/s and
    0.1 rad/s): turning on round would overshoot the slot. Distances in the slot's
    frame. Never with ``w_max = 0`` (no turn round)."""
    off = _heading_error(d, d_bar)
    if abs(off) <= 0.5 * math.pi or w_max <= 0.0:
        return False
    tx, ty = slot_target(float(d_bar[0]), float(d_bar[1]), off)
    distance = math.hypot(float(d[0]) - tx, float(d[1]) - ty)
    speed = math.hypot(float(u_leader[0, 0]), float(u_leader[0, 1]))
    return distance * w_max < speed * math.pi


def _heading_error(d: FloatArray, d_bar: FloatArray) -> float:
    """``θ - θ̄`` wrapped to [-π, π] (rad)."""
    return math.remainder(float(d[2] - d_bar[2]), math.tau)


def _separation_penalty(shortfall: FloatArray) -> float:
    return float(_SLACK_LINEAR * shortfall.sum() + _SLACK_QUADRATIC * (shortfall**2).sum())


def _hold(
    ref: FloatArray, near: list[FloatArray], tolerance: float
) -> tuple[FloatArray, FloatArray]:
    """The consistency rule's half-planes: for every near path ``o`` (m, (p, 2)) and each
    of the ``c = len(ref)`` next samples, the unit vector ``n`` from ``o_h`` to ``ref_h``
    (the path broadcast last sample, m, (c, 2)) and the floor ``nᵀref_h - tolerance``;
    a plan holds when ``nᵀp_h >= floor``: it comes no more than ``tolerance`` nearer that
    neighbour than it said it would. Returns (normals (m, c, 2), floors (m, c))."""
    c = len(ref)
    normals = np.empty((len(near), c, 2))
    for j, path in enumerate(near):
        gap = ref - path[:c]
        dist = np.sqrt((gap**2).sum(axis=1))
        for h in range(c):
            normals[j, h] = gap[h] / dist[h] if dist[h] > 1e-9 else (0.0, 1.0)
    floors: FloatArray = (normals * ref).sum(axis=2) - tolerance
    return normals, floors


def _drift(pos: FloatArray, hold: tuple[FloatArray, FloatArray]) -> FloatArray:
    """How far (m, per near path and sample) the first ``c`` of the positions ``pos``
    come nearer a neighbour than the consistency rule ``hold`` (from :func:`_hold`)
    allows."""
    normals, floors = hold
    out: FloatArray = np.maximum(0.0, floors - (normals * pos[None, : floors.shape[1]]).sum(axis=2))
    return out


def _dense_upper_pattern(n: int) -> tuple[NDArray[np.intp], NDArray[np.intp]]:
    """Row and column indices of a dense upper triangle in CSC order (column-major)."""
    rows, cols = [], []
    for j in range(n):
        for i in range(j + 1):
            rows.append(i)
            cols.append(j)
    return np.array(rows, dtype=np.intp), np.array(cols, dtype=np.intp)


class _Qp:
    """One OSQP instance of the controller and the data it was last given.

    Variables ``[U (3p); σ (m)]``: the profile and, with ``m > 0``, one slack per
    separation row. Rows: the box (1a) on ``U``, the rates (1b), the terminal row (9)
    when enabled, then ``m`` separation rows, ``m`` rows ``σ >= 0`` and, with ``m > 0``
    and ``consistency_m`` set, ``c`` rows per neighbour on the planned positions of the
    ``c = consistency_steps`` next samples (the consistency rule). ``A`` keeps its
    pattern: only the terminal, separation and consistency rows change values.
    """

    def __init__(self, ctrl: DmpcController, slacks: int, hessian: FloatArray) -> None:
        s = ctrl.settings
        p = s.horizon
        n = 3 * p
        self.n, self.slacks = n, slacks
        rows, cols = _dense_upper_pattern(n)
        p_rows = np.concatenate([rows, np.arange(n, n + slacks)])
        p_cols = np.concatenate([cols, np.arange(n, n + slacks)])
        self.p_rows, self.p_cols = rows, cols
        penalty = np.full(slacks, 2.0 * _SLACK_QUADRATIC)
        p_vals = np.concatenate([hessian[rows, cols], penalty])
        self.p_tail = penalty
        p_mat = Csc.from_entries((n + slacks, n + slacks), p_rows, p_cols, p_vals)
        # A's pattern (placeholder ones where values will change)
        blocks = [np.eye(n), ctrl.model.difference]
        self.terminal_row: int | None = None
        if s.terminal_constraint:
            term = np.zeros((1, n))
            term[0, n - 3 :] = 1.0
            blocks.append(term)
        a_u = np.vstack(blocks)
        if s.terminal_constraint:
            self.terminal_row = a_u.shape[0] - 1
        self.sep_row = a_u.shape[0]
        # with separation rows, a row per neighbour and sample of the consistency rule
        # keeps the planned positions from coming nearer it than the broadcast path
        held = s.consistency_steps * s.max_neighbours
        self.compat = held if slacks and s.consistency_m is not None else 0
        self.compat_row = self.sep_row + 2 * slacks
        a_dense = np.zeros((a_u.shape[0] + 2 * slacks + self.compat, n + slacks))
        a_dense[: a_u.shape[0], :n] = a_u
        a_dense[self.sep_row : self.sep_row + slacks, :] = 1.0
        a_dense[self.sep_row + slacks : self.compat_row, n:] = np.eye(slacks)
        a_dense[self.compat_row :, :n] = 1.0
        a_mat = Csc.from_dense(a_dense)
        a_dense[self.sep_row : self.sep_row + slacks, :n] = 0.0  # no separation row yet
        a_dense[self.sep_row : self.sep_row + slacks, n:] = np.eye(slacks)
        a_dense[self.compat_row :, :n] = 0.0
        entries = _csc_positions(a_mat)
        self.a_data = a_dense[entries].copy()
        position = np.full(a_dense.shape, -1)
        position[entries] = np.arange(a_mat.nnz)
        if self.terminal_row is not None:
            self.terminal_idx = position[self.terminal_row, n - 3 : n]
        self.sep_idx = position[self.sep_row : self.sep_row + slacks, :n]
        self.compat_idx = position[self.compat_row :, :n]
        lo, hi, rate = ctrl._lower, ctrl._upper, ctrl._rate
        self.l = np.concatenate([np.tile(lo, p), np.tile(-rate, p)])
        self.u = np.concatenate([np.tile(hi, p), np.tile(rate, p)])
        if self.terminal_row is not None:
            self.l = np.append(self.l, -np.inf)
            self.u = np.append(self.u, np.inf)
        self.l = np.concatenate(
            [self.l, np.full(slacks, -np.inf), np.zeros(slacks), np.full(self.compat, -np.inf)]
        )
        self.u = np.concatenate([self.u, np.full(2 * slacks + self.compat, np.inf)])
        self.q_tail = np.full(slacks, _SLACK_LINEAR)
        a_mat = Csc(a_mat.shape, a_mat.indptr, a_mat.indices, self.a_data)
        self.solver = OsqpSolver(
            p_mat,
            np.concatenate([np.zeros(n), self.q_tail]),
            a_mat,
            self.l,
            self.u,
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
        self.y = np.zeros(len(self.l))


def _csc_positions(mat: Csc) -> tuple[NDArray[np.int64], NDArray[np.int64]]:
    """(rows, cols) of a CSC matrix's entries in data order."""
    cols = np.repeat(np.arange(mat.shape[1]), np.diff(mat.indptr))
    return mat.indices.astype(np.int64), cols


class DmpcController:
    """One agent's D-MPC: set up once (one OSQP instance), then :meth:`step` per sample.

    Stateful only for the stability condition (9)-(10), which needs the previous
    sample's prediction, and for homing; call :meth:`reset` when the leader or the shape
    changes. With separation constraints in use a second OSQP instance, with slack
    variables, is set up the first time a neighbour comes close.
    """

    def __init__(self, settings: MpcSettings | None = None) -> None:
        self.settings = settings or MpcSettings()
        s = self.settings
        p = s.horizon
        self.model = HorizonModel(p, s.weights)
        w = s.weights
        level = max(w.rho_x, w.rho_y)
        alike = replace(w, rho_x=level, rho_y=level)  # homing's first form
        crossing = replace(alike, rho_theta=w.rho_theta * s.homing_heading_weight)
        self._homing_model = HorizonModel(p, crossing, s.homing_terminal_weight)
        self._homing_near_model = HorizonModel(p, crossing)
        self._homing_behind_model = HorizonModel(p, alike)
        self._homing_behind_slot_model = HorizonModel(p, alike, slot_frame=True)
        self._homing = False
        lim = s.limits
        self._lower, self._upper, self._rate = lim.lower, lim.upper, lim.rate
        self._lower_list, self._upper_list = lim.lower.tolist(), lim.upper.tolist()
        # OSQP computes its Ruiz scaling once, at setup: set it up on a representative
        # Gauss-Newton Hessian (a follower 2 m behind a leader cruising straight).
        cruise = np.tile(0.5 * (lim.lower + lim.upper), (p, 1))
        nominal = self.model.linearize(cruise, np.array([2.0, 0.0, 0.0]), cruise, np.zeros(3))
        self._nominal = 2.0 * nominal.jacobian.T @ nominal.jacobian + self.model.quadratic_hessian
        self._plain = _Qp(self, 0, self._nominal)
        self._separated: _Qp | None = None  # set up when a neighbour first comes close
        self._q_lin_diff = self.model.difference.T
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
        heading = abs(_heading_error(d, d_bar))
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
        neighbours: Sequence[FloatArray] = (),
        ages: Sequence[int] = (),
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
            neighbours: the predicted positions (p, 2) of other vehicles in the plane at
               samples k+1..k+p, in this vehicle's frame at k (origin at it, x along its
               heading). Those whose path comes within ``safety_radius_m`` of this
               vehicle's initial guess (the nearest ``max_neighbours``) get separation
               constraints of ``min_separation_m``; ignored when that is 0.
            ages: for each of ``neighbours``, how many samples old the broadcast its path
               was predicted from is (1, the previous sample's, when not given); the
               separation kept from it grows with it
               (:meth:`MpcSettings.kept_separation_m`).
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
        if any(
            x < lo - _BOX_TOL or x > hi + _BOX_TOL
            for x, lo, hi in zip(u_prev.tolist(), self._lower_list, self._upper_list, strict=True)
        ):
            raise ArgumentError(
                f"u_prev: expected an input inside the bounds (1a) [{self._lower.tolist()}, "
                f"{self._upper.tolist()}], got {u_prev.tolist()}"
            )
        u_prev = np.clip(u_prev, self._lower, self._upper)
        homing = self._update_homing(d, d_bar)
        paths = [as_array("neighbours[]", n, (p, 2)) for n in neighbours]
        given = list(ages)
        if given and len(given) != len(paths):
            raise ArgumentError(
                f"ages: expected one per neighbour ({len(paths)}), got {len(given)}"
            )
        path_ages = [int_in("ages[]", a, low=0) for a in given] or [1] * len(paths)
        uj = leader_inputs(lead, age)
        # the consistency rule holds a plan to what was broadcast: nothing on the first step
        held = own_profile is not None
        return self._solve(d, u_prev, own, uj, d_bar, t0, homing, paths, path_ages, held=held)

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
        paths: list[FloatArray],
        ages: list[int],
        also: frozenset[int] = frozenset(),
        held: bool = True,
    ) -> StepResult:
        s = self.settings
        n = 3 * s.horizon
        u_cur = initial_guess(own, u_prev, self._lower, self._upper, self._rate)
        chosen = self._near(u_cur, paths, range(len(paths)), also, homing)
        near = [paths[i] for i in chosen]
        if not homing:
            model = self.model
        elif _behind(d, d_bar):
            # a slot behind is reached by slowing down and letting it come: pulled to it
            # with the heading weight cut, the vehicle turned round at v_min and w_max,
            # loops of 27-33 samples (random schedules 33, 75, 134 and 361 ended 10-15 m
            # off; within 1.1 m with this)
            model = self._homing_behind_model
            if _turned_round_near(d, d_bar, uj, s.limits.w_max):
                # in the vehicle's frame the error shrinks as it turns towards the
                # leader, which behind it means on round: pushed past a right angle
                # (passing a neighbour, say) it looped at w_max, 50 samples, and came
                # back after up to 99; measured in the slot's frame only the heading
                # term turns it, back to the leader's heading the short way
                model = self._homing_behind_slot_model
        elif near:
            # passing a neighbour, no weight on the horizon's end: that pull, up to 50
            # times the position cost's, outweighs the separation rows' exact penalty,
            # and a Gauss-Newton step accepted on it led into a path too near to leave
            # within the horizon (overtaking a slower vehicle, 1.4 m kept: 1.352 m with
            # it, 1.410 m without, the least over 20 such passes)
            model = self._homing_near_model
        else:
            model = self._homing_model
        qp = self._plain if not near else self._separated_qp()
        self._qp = qp
        c_sigma, c_eta = model.quadratic_offsets(u_prev, own)
        w = s.weights
        q_const = -2.0 * w.sigma * (self._q_lin_diff @ c_sigma)
        q_const[: c_eta.size] -= 2.0 * w.eta * c_eta
        # rate rows of the first input are taken against u_prev
        qp.l[n : n + 3] = u_prev - self._rate
        qp.u[n : n + 3] = u_prev + self._rate
        r_k = None if homing else self._terminal_bound(d, u_prev, own, uj, d_bar)
        if qp.terminal_row is not None:
            qp.l[qp.terminal_row] = -np.inf
            qp.u[qp.terminal_row] = np.inf
        bounds_stale = True  # l, u go to OSQP with the first QP update below

        flat = u_cur.reshape(-1)
        lists = (d.tolist(), uj.tolist(), d_bar.tolist(), u_prev.tolist(), own.tolist())
        penalty = 0.0  # ℓ1 merit weight of (9); 0 while the condition is not in force
        # the constraints keep a margin over the setting: a neighbour's path is its
        # broadcast of the previous sample (or older), and it replans every sample too
        r_min = np.array([s.kept_separation_m(homing, ages[i]) for i in chosen])
        # with neighbours near, the plan comes no nearer them than the path this vehicle
        # broadcast last sample (the one they plan against) does: its positions under the
        # shifted profile
        hold = None
        if near and qp.compat and held and not homing and s.consistency_m is not None:
            ref = own_path(np.vstack([own[1:], own[-1:]]))[: s.consistency_steps]
            hold = _hold(ref, near, s.consistency_m)

        def merit(u: FloatArray) -> tuple[float, float, list[list[float]]]:
            """(cost, merit, prediction): cost = (7) + the separation penalty; merit =
            cost + penalty · violation of (9); the prediction (5) under ``u``."""
            c, pred = model.cost_and_prediction(u.tolist(), *lists)
            if near:
                pos = own_path(u)
                c += _separation_penalty(_shortfall(pos, near, r_min))
                if hold is not None:
                    c += _DRIFT_PRICE * _separation_penalty(_drift(pos, hold))
            if penalty == 0.0:
                return c, c, pred
            assert r_k is not None
            viol = max(0.0, self._terminal_value(u[-1], d, uj, d_bar, own) - r_k)
            return c, c + penalty * viol, pred

        cost, phi, pred_cur = merit(u_cur)
        status = SolveStatus.ITERATION_LIMIT
        relaxed = False
        iterations = 0
        while iterations < s.max_iterations:
            iterations += 1
            residuals, jac = model.residuals_and_jacobian(u_cur.tolist(), *lists[:3])
            hess = 2.0 * (jac.T @ jac) + model.quadratic_hessian
            q = 2.0 * (jac.T @ (residuals - jac @ flat)) + q_const
            x0 = flat
            pen0 = 0.0
            try:
                if r_k is not None and not relaxed:
                    self._update_terminal_row(u_cur, d, uj, d_bar, own, r_k)
                    bounds_stale = False
                px = hess[qp.p_rows, qp.p_cols]
                if near:
                    slack0 = self._load_separation(qp, u_cur, near, r_min, hold)
                    pen0 = _separation_penalty(slack0)
                    x0 = np.concatenate([flat, slack0])
                    self._solver_update(qp, q, px, True)
                    bounds_stale = False
                elif bounds_stale:
                    self._solver_update(qp, q, px, True)
                    bounds_stale = False
                else:
                    self._solver_update(qp, q, px, False)
                qp.solver.warm_start(x=x0, y=qp.y)
                res = qp.solver.solve()
                if res.status in _INFEASIBLE_QP and r_k is not None and not relaxed:
                    relaxed = True
                    penalty = 0.0
                    self._relax_terminal()
                    res = qp.solver.solve()
            except SolverError:
                # OSQP refused the data (e.g. non-finite values): a failed QP, not a crash;
                # an ArgumentError here would be a bug, and propagates
                status = SolveStatus.QP_FAILED
                break
            x = res.x[:n]
            if res.status not in _ACCEPTED_QP or not np.isfinite(res.x).all():
                status = SolveStatus.QP_FAILED
                break
            qp.y = res.y
            if r_k is not None and not relaxed:
                assert qp.terminal_row is not None
                penalty = max(penalty, 2.0 * abs(float(res.y[qp.terminal_row])), 1.0)
                cost, phi, pred_cur = merit(u_cur)
            terminal_ok = phi <= cost + 1e-6 * max(1.0, abs(r_k or 0.0)) * max(penalty, 1.0)
            # decrease the Gauss-Newton model predicts for this step: m(U) - m(x)
            model_now = 0.5 * float(flat @ hess @ flat) + float(q @ flat) + pen0
            model_decrease = model_now - res.objective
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
            trial_cost, trial_phi, trial_pred = merit(trial)
            n_back = 0
            while trial_phi >= phi and n_back < s.max_line_search and alpha * size >= s.step_tol:
                alpha *= 0.5
                n_back += 1
                trial = u_cur + alpha * step
                trial_cost, trial_phi, trial_pred = merit(trial)
            if trial_phi >= phi:
                status = SolveStatus.CONVERGED  # no descent along the Gauss-Newton step
                break
            actual = cost - trial_cost
            u_cur, flat, cost, phi = trial, trial.reshape(-1), trial_cost, trial_phi
            pred_cur = trial_pred
            terminal_ok = phi <= cost + 1e-6 * max(1.0, abs(r_k or 0.0)) * max(penalty, 1.0)
            # A full step on which the model predicted the true decrease to within the
            # tolerance leaves too little for another QP to find: stop here.
            if (
                alpha * size < s.step_tol
                or (alpha == 1.0 and abs(actual - model_decrease) <= s.cost_rtol * cost)
            ) and terminal_ok:
                status = SolveStatus.CONVERGED
                break
        if status is not SolveStatus.QP_FAILED and len(near) < s.max_neighbours:
            # screened on the initial guess; a plan that moved into a path left out
            # (a homing vehicle cutting across a slower one) is solved again with it
            # (each pass constrains more paths: at most max_neighbours passes)
            left_out = [i for i in range(len(paths)) if i not in chosen]
            late = self._near(u_cur, paths, left_out, frozenset(), homing)
            if late:
                also = frozenset([*chosen, *late])
                return self._solve(d, u_prev, own, uj, d_bar, t0, homing, paths, ages, also, held)
        if relaxed and status is not SolveStatus.QP_FAILED:
            status = SolveStatus.TERMINAL_RELAXED
        predicted = np.array(pred_cur)
        margin = None
        if r_k is not None:
            margin = r_k - self._terminal_value(u_cur[-1], d, uj, d_bar, own)
        if not homing:
            self._prev_prediction = predicted
            self._prev_u_prev = u_prev
        shortfall = 0.0
        if near:
            shortfall = float(_shortfall(own_path(u_cur), near, s.min_separation_m).max())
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
            neighbours=len(near),
            separation_shortfall=shortfall,
        )

    @staticmethod
    def _solver_update(qp: _Qp, q: FloatArray, px: FloatArray, bounds: bool) -> None:
        if qp.slacks:
            q = np.concatenate([q, qp.q_tail])
            px = np.concatenate([px, qp.p_tail])
        # P = 2JᵀJ + 2(μI + σDᵀD + ηSᵀS) (+ the slacks' 2ρI), weights >= 0: semidefinite
        if bounds:
            qp.solver.update(q=q, Px=px, l=qp.l, u=qp.u, assume_psd=True)
        else:
            qp.solver.update(q=q, Px=px, assume_psd=True)

    # -- separation ---------------------------------------------------------------------

    def _separated_qp(self) -> _Qp:
        if self._separated is None:
            slacks = self.settings.horizon * self.settings.max_neighbours
            self._separated = _Qp(self, slacks, self._nominal)
        return self._separated

    def _near(
        self,
        u: FloatArray,
        paths: list[FloatArray],
        among: Iterable[int],
        also: frozenset[int],
        homing: bool,
    ) -> list[int]:
        """The indices, among ``among``, of the neighbours' paths that come within the
        screening radius (wider while ``homing``) of this vehicle's path under the
        profile ``u``, and those in ``also`` whatever their distance, nearest first, at
        most ``max_neighbours`` (the separation kept from an older broadcast's path stays
        inside the screening radius, so its age does not change which are screened in)."""
        s = self.settings
        if s.min_separation_m <= 0.0 or not paths:
            return []
        own = own_positions(u)[0]
        radius = s.screening_radius_m(homing)
        close = []
        for i in among:
            gap = float(np.sqrt(((own - paths[i]) ** 2).sum(axis=1)).min())
            if gap < radius or i in also:
                close.append((gap, i))
        close.sort(key=lambda item: item[0])
        return [i for _, i in close[: s.max_neighbours]]

    def _load_separation(
        self,
        qp: _Qp,
        u: FloatArray,
        near: list[FloatArray],
        r_min: FloatArray,
        hold: tuple[FloatArray, FloatArray] | None = None,
    ) -> FloatArray:
        """Linearize ``|p_h - o_h| >= r_min`` around ``u`` for every near path ``o`` and
        every ``h``: ``nᵀ J_h U + σ >= r_min - nᵀ(p_h - J_h U₀ - o_h)`` with ``n`` the unit
        vector from ``o_h`` to ``p_h``; loads the rows; returns the slacks ``U₀`` needs."""
        p = self.horizon
        n = 3 * p
        pos, jac = own_positions(u)
        flat = u.reshape(-1)
        rows = np.zeros((qp.slacks, n))
        lower = np.full(qp.slacks, -np.inf)
        slack0 = np.zeros(qp.slacks)
        for j, path in enumerate(near):
            gap = pos - path  # (p, 2)
            dist = np.sqrt((gap**2).sum(axis=1))
            for h in range(p):
                r = j * p + h
                # on top of it: push sideways (any direction is as good as another)
                away = gap[h] / dist[h] if dist[h] > 1e-9 else np.array([0.0, 1.0])
                normal = _GIVE_WAY @ away
                g = normal @ jac[h]
                rows[r] = g
                lower[r] = r_min[j] - float(normal @ gap[h]) + float(g @ flat)
                slack0[r] = max(0.0, r_min[j] - float(dist[h]))
        qp.a_data[qp.sep_idx] = rows
        qp.l[qp.sep_row : qp.sep_row + qp.slacks] = lower
        if hold is not None:
            # nᵀp_h >= floor, linearized around u: nᵀJ_h U >= floor - nᵀ(p_h - J_h U₀); the
            # floor is lowered to hold p_h, so the current profile is always feasible
            normals, floors = hold
            c = floors.shape[1]
            values = np.zeros((qp.compat, n))
            lower = np.full(qp.compat, -np.inf)
            for j in range(len(floors)):
                for h in range(c):
                    r = j * c + h
                    g = normals[j, h] @ jac[h]
                    here = float(normals[j, h] @ pos[h])
                    values[r] = g
                    lower[r] = min(float(floors[j, h]), here) - here + float(g @ flat)
            qp.a_data[qp.compat_idx] = values
            qp.l[qp.compat_row :] = lower
            qp.u[qp.compat_row :] = np.inf
        elif qp.compat:  # homing, or nothing broadcast yet: no such rows this sample
            qp.l[qp.compat_row :] = -np.inf
            qp.u[qp.compat_row :] = np.inf
        qp.solver.update(Ax=qp.a_data)
        return slack0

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
        if not self.settings.terminal_constraint or self._prev_prediction is None:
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
        qp = self._qp
        assert qp.terminal_row is not None
        w = self.settings.weights
        z = u_cur[-1]
        disp, jac = self.model.displacement_jacobian(self._candidate(z, own), d, uj)
        e = disp[-1] - d_bar
        grad_measure = np.array(
            [2.0 * w.rho_x * e[0], 2.0 * w.rho_y * e[1], 0.5 * w.rho_theta * np.sin(e[2])]
        )
        grad = grad_measure @ jac[-1, :, -1, :] + 2.0 * w.mu * z + 2.0 * w.sigma * (z - own[-1])
        value = self._terminal_value(z, d, uj, d_bar, own)
        qp.a_data[qp.terminal_idx] = grad
        qp.l[qp.terminal_row] = -np.inf
        qp.u[qp.terminal_row] = r_k - value + float(grad @ z)
        qp.solver.update(Ax=qp.a_data, l=qp.l, u=qp.u)

    def _relax_terminal(self) -> None:
        qp = self._qp
        assert qp.terminal_row is not None
        qp.l[qp.terminal_row] = -np.inf
        qp.u[qp.terminal_row] = np.inf
        qp.solver.update(l=qp.l, u=qp.u)
