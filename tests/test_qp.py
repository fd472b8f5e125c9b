"""OSQP through ``osqp.OSQP``: solutions that meet their optimality conditions and known
answers, updates that reach the solver, refusals before OSQP sees bad data, clear errors."""

from __future__ import annotations

import subprocess
import sys
from typing import Any

import numpy as np
import osqp
import pytest
import scipy.sparse as sp

from fleet_agents.control import qp
from fleet_agents.control.mpc import DmpcController
from fleet_agents.control.params import MpcSettings
from fleet_agents.control.qp import (
    OSQP_INFTY,
    Csc,
    OsqpSolver,
    QpResult,
    QpStatus,
    SolverLibraryError,
)
from fleet_agents.errors import ArgumentError, SolverError
from orchestrator.bench.instances import random_instances

SETTINGS: dict[str, Any] = {
    "verbose": False,
    "eps_abs": 1e-5,
    "eps_rel": 1e-5,
    "polishing": False,
    "warm_starting": True,
    "max_iter": 4000,
    "scaling": 10,
    "adaptive_rho_interval": 25,
}


def _random_problem(
    rng: np.random.Generator, n: int, m: int, a: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A convex QP with a full P, a sparse A (or the given one) and some infinite bounds,
    feasible: the bounds are around A times a random point."""
    g = rng.normal(size=(n, n))
    p = g @ g.T + 0.1 * np.eye(n)
    if a is None:
        a = rng.normal(size=(m, n)) * (rng.random((m, n)) < 0.4)
        a[np.arange(m), rng.integers(0, n, m)] = 1.0  # no empty row
    center = a @ rng.normal(size=n)
    lo = center - rng.random(m)
    hi = center + rng.random(m)
    lo[rng.random(m) < 0.2] = -np.inf
    hi[rng.random(m) < 0.2] = np.inf
    return p, rng.normal(size=n), a, lo, hi


def _full(upper: np.ndarray) -> np.ndarray:
    return np.triu(upper) + np.triu(upper, 1).T


def _triu(p: np.ndarray) -> Csc:
    rows, cols = np.triu_indices(p.shape[0])
    return Csc.from_entries(p.shape, rows, cols, p[rows, cols])


def _upper_values(p: np.ndarray) -> np.ndarray:
    """The upper triangle of ``p`` in CSC data order."""
    return _triu(p).data.copy()


def _optimality(
    p: np.ndarray, q: np.ndarray, a: np.ndarray, lo: np.ndarray, hi: np.ndarray, res: QpResult
) -> dict[str, float]:
    """How far ``res`` is from the KKT conditions of the convex QP (all 0 at its optimum):
    primal feasibility, stationarity Px + q + Aᵀy = 0, and complementarity (a positive
    multiplier only on an active upper bound, a negative one only on an active lower)."""
    x, y = res.x, res.y
    ax = a @ x
    lo_c, hi_c = np.maximum(lo, -OSQP_INFTY), np.minimum(hi, OSQP_INFTY)
    primal = float(np.max(np.maximum(lo_c - ax, 0.0) + np.maximum(ax - hi_c, 0.0), initial=0.0))
    dual = float(np.max(np.abs(p @ x + q + a.T @ y)))
    # a multiplier on an infinite bound must be 0 (the gap counts as 1 there)
    upper_gap = np.where(np.isfinite(hi), hi - ax, 1.0)
    lower_gap = np.where(np.isfinite(lo), ax - lo, 1.0)
    slack = np.where(y > 0, y * upper_gap, -y * lower_gap)
    return {"primal": primal, "dual": dual, "complementarity": float(np.max(slack, initial=0.0))}


def _assert_optimal(p: Any, q: Any, a: Any, lo: Any, hi: Any, res: QpResult) -> None:
    assert res.status is QpStatus.SOLVED
    worst = _optimality(*(np.asarray(v, dtype=float) for v in (p, q, a, lo, hi)), res)
    assert max(worst.values()) < 1e-6, worst
    full = np.asarray(p, dtype=float)
    assert res.objective == pytest.approx(0.5 * res.x @ full @ res.x + np.dot(q, res.x), abs=1e-9)


TIGHT: dict[str, Any] = {**SETTINGS, "eps_abs": 1e-10, "eps_rel": 1e-10, "max_iter": 100_000}


@pytest.mark.parametrize("seed", range(6))
def test_random_qps_solve_to_their_optimality_conditions_through_updates(seed: int) -> None:
    """Set up once, then new q, P, l, u and A values with warm starts: every solve meets
    the KKT conditions of the problem it was given, and equals a solve set up afresh."""
    rng = np.random.default_rng(seed)
    n, m = int(rng.integers(2, 16)), int(rng.integers(1, 31))
    p, q, a, lo, hi = _random_problem(rng, n, m)
    solver = OsqpSolver(_triu(p), q, Csc.from_dense(a), lo, hi, **TIGHT)
    _assert_optimal(p, q, a, lo, hi, solver.solve())
    pattern = Csc.from_dense(a)
    for _ in range(8):
        ax = pattern.data * (1.0 + 0.1 * rng.normal(size=pattern.nnz))
        a = Csc(pattern.shape, pattern.indptr, pattern.indices, ax).to_scipy().toarray()
        p, q, a, lo, hi = _random_problem(rng, n, m, a)
        solver.update(q=q, Px=_upper_values(p), l=lo, u=hi)
        solver.update(Ax=ax)
        solver.warm_start(x=rng.normal(size=n), y=rng.normal(size=m))
        res = solver.solve()
        _assert_optimal(p, q, a, lo, hi, res)
        fresh = OsqpSolver(_triu(p), q, Csc.from_dense(a), lo, hi, **TIGHT).solve()
        np.testing.assert_allclose(res.x, fresh.x, atol=1e-6)
    solver.close()


@pytest.mark.parametrize(
    ("p", "q", "a", "lo", "hi", "x_known"),
    [
        # min 2x1² + x1x2 + x2² + x1 + x2  s.t. x1 + x2 = 1, 0 <= x <= 0.7 (OSQP's demo)
        ([[4, 1], [1, 2]], [1, 1], [[1, 1], [1, 0], [0, 1]], [1, 0, 0], [1, 0.7, 0.7], [0.3, 0.7]),
        # an inactive box: the unconstrained minimum -P⁻¹q
        ([[2, 0], [0, 4]], [-2, 4], [[1, 0], [0, 1]], [-5, -5], [5, 5], [1.0, -1.0]),
        # both bounds active: the minimum clipped to the box
        ([[1, 0], [0, 1]], [-3, 3], [[1, 0], [0, 1]], [-1, -1], [1, 1], [1.0, -1.0]),
        # a linear program in one variable: min x s.t. x >= 2 (P = 0 is semidefinite)
        ([[0]], [1], [[1]], [2], [np.inf], [2.0]),
    ],
)
def test_known_answers(p: Any, q: Any, a: Any, lo: Any, hi: Any, x_known: Any) -> None:
    p = np.array(p, dtype=float)
    rows, cols = np.triu_indices(p.shape[0])
    upper = Csc.from_entries(p.shape, rows, cols, p[rows, cols])  # explicit zeros kept
    res = OsqpSolver(upper, q, Csc.from_dense(a), lo, hi, **TIGHT).solve()
    np.testing.assert_allclose(res.x, x_known, atol=1e-7)
    _assert_optimal(p, q, a, lo, hi, res)


def test_the_controllers_qps_meet_osqps_termination_criteria(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Every QP the controller solves, rebuilt from the calls it made: each solution it
    accepted as solved meets OSQP's own termination test on the data it was given
    (primal and dual residuals within eps_abs + eps_rel x scale, unscaled)."""
    problems: list[dict[str, Any]] = []
    checked: list[tuple[dict[str, Any], QpResult]] = []
    original_init = OsqpSolver.__init__

    def init(self: OsqpSolver, P: Csc, q: Any, A: Csc, lo: Any, hi: Any, **kw: Any) -> None:
        original_init(self, P, q, A, lo, hi, **kw)
        data = {"P": P.data.copy(), "q": np.array(q, float), "A": A.data.copy()}
        data |= {"l": np.array(lo, float), "u": np.array(hi, float), "Pm": P, "Am": A, **kw}
        problems.append(data)
        inner_update, inner_solve = self.update, self.solve

        def update(**new: Any) -> None:
            inner_update(**new)
            for key, value in new.items():
                if value is not None:
                    data["P" if key == "Px" else "A" if key == "Ax" else key] = np.array(value)

        def solve() -> QpResult:
            res = inner_solve()
            checked.append((dict(data), res))
            return res

        self.update, self.solve = update, solve  # type: ignore[method-assign]

    monkeypatch.setattr(OsqpSolver, "__init__", init)
    rng = np.random.default_rng(3)
    for terminal in (False, True):
        ctrl = DmpcController(MpcSettings(terminal_constraint=terminal))
        lim = ctrl.settings.limits
        u_prev = 0.5 * (lim.lower + lim.upper)
        own = None
        for _ in range(25):
            d = np.array([2.0, 0.0, 0.0]) + rng.normal(0, [1.0, 1.0, 0.3])
            lead = np.clip(u_prev + rng.normal(0, 0.03, (5, 3)), lim.lower, lim.upper)
            res = ctrl.step(d, u_prev, own, lead, 1, np.array([2.0, 0.0, 0.0]))
            own, u_prev = res.profile, res.u
    solved = 0
    for data, res in checked:
        if res.status is not QpStatus.SOLVED:
            continue
        solved += 1
        pm, am = data["Pm"], data["Am"]
        p = _full(Csc(pm.shape, pm.indptr, pm.indices, data["P"]).to_scipy().toarray())
        a = Csc(am.shape, am.indptr, am.indices, data["A"]).to_scipy().toarray()
        x, y = res.x, res.y
        ax = a @ x
        z = np.clip(ax, np.maximum(data["l"], -OSQP_INFTY), np.minimum(data["u"], OSQP_INFTY))
        eps_abs, eps_rel = data["eps_abs"], data["eps_rel"]
        inf = np.linalg.norm
        primal_tol = eps_abs + eps_rel * max(inf(ax, np.inf), inf(z, np.inf))
        px, aty = p @ x, a.T @ y
        dual_tol = eps_abs + eps_rel * max(
            inf(px, np.inf), inf(aty, np.inf), inf(data["q"], np.inf)
        )
        assert inf(ax - z, np.inf) <= primal_tol * (1 + 1e-9)
        assert inf(px + data["q"] + aty, np.inf) <= dual_tol * (1 + 1e-9)
    assert solved > 100, f"{solved} of {len(checked)} solves were solved"


def test_csc_matches_scipy_and_keeps_explicit_zeros() -> None:
    rng = np.random.default_rng(0)
    dense = rng.normal(size=(7, 5)) * (rng.random((7, 5)) < 0.5)
    ours, ref = Csc.from_dense(dense), sp.csc_matrix(dense)
    np.testing.assert_array_equal(ours.indptr, ref.indptr)
    np.testing.assert_array_equal(ours.indices, ref.indices)
    np.testing.assert_array_equal(ours.data, ref.data)
    rows, cols = np.nonzero(np.ones((4, 4)))
    shuffle = rng.permutation(rows.size)
    values = np.where(rows == cols, 0.0, 1.0)  # zeros on the diagonal stay structural
    mat = Csc.from_entries((4, 4), rows[shuffle], cols[shuffle], values[shuffle])
    assert mat.nnz == 16
    coo = sp.coo_matrix((values, (rows, cols)), shape=(4, 4)).tocsc()
    np.testing.assert_array_equal(mat.indptr, coo.indptr)
    np.testing.assert_array_equal(mat.data, coo.data)


def test_statuses_and_infinity_are_osqps() -> None:
    ref = osqp.OSQP()
    enum = getattr(osqp, "SolverStatus", None)  # osqp 1.1 (1.0: constants only)
    for status in QpStatus:
        name = f"OSQP_{status.name}"
        assert int(getattr(enum, name) if enum else ref.constant(name)) == int(status)
    assert ref.constant("OSQP_INFTY") == OSQP_INFTY


def _box(lo: float, hi: float) -> OsqpSolver:
    return OsqpSolver(
        Csc.from_dense(np.eye(2)),
        [1.0, 1.0],
        Csc.from_dense([[1.0, 1.0]]),
        [lo],
        [hi],
        verbose=False,
    )


def test_an_infeasible_problem_is_a_status_not_an_exception() -> None:
    solver = OsqpSolver(
        Csc.from_dense(np.eye(2)),
        [1.0, 1.0],
        Csc.from_dense([[1.0, 1.0], [1.0, 1.0]]),
        [1.0, -np.inf],
        [np.inf, -1.0],  # x1 + x2 >= 1 and <= -1
        verbose=False,
    )
    res = solver.solve()
    assert res.status is QpStatus.PRIMAL_INFEASIBLE
    solver.update(l=[-np.inf, -np.inf], u=[np.inf, np.inf])
    assert solver.solve().status is QpStatus.SOLVED


def test_infinite_bounds_are_clipped_to_osqp_infinity() -> None:
    solver = _box(-np.inf, np.inf)
    res = solver.solve()
    assert res.status is QpStatus.SOLVED
    np.testing.assert_allclose(res.x, [-1.0, -1.0], atol=1e-3)


def _unit(**settings: Any) -> OsqpSolver:
    """min ½|x|² s.t. 0 <= x <= 1, with the given settings."""
    eye = Csc.from_dense(np.eye(2))
    return OsqpSolver(eye, [0, 0], eye, [0, 0], [1, 1], verbose=False, **settings)


@pytest.mark.parametrize(
    ("call", "message"),
    [
        (lambda: _box(0.0, 1.0).update(q=[1.0]), r"q: expected shape \(2,\), got \(1,\)"),
        (lambda: _box(0.0, 1.0).update(l=[2.0]), r"l, u: expected l <= u, got l\[0\] = 2.0 > u"),
        (lambda: _box(0.0, 1.0).update(u=["1"]), "u: expected integers or reals, got dtype <U1"),
        (lambda: _box(0.0, 1.0).update(q=np.ones(2, complex)), "q: expected integers or reals"),
        (lambda: _box(0.0, 1.0).update(q=np.ones((2, 1))), r"q: expected shape \(2,\)"),
        (lambda: _box(0.0, 1.0).update(Px=[1.0]), r"Px: expected shape \(2,\)"),
        (lambda: _box(0.0, 1.0).warm_start(y=[1.0, 2.0]), r"y: expected shape \(1,\)"),
        (lambda: _box(1.0, 0.0), r"l, u: expected l <= u, got l\[0\] = 1.0 > u\[0\] = 0.0"),
        (
            lambda: _box(np.inf, np.inf),
            r"l, u: expected l <= u, got l\[0\] = inf > u\[0\] = 1e\+30",
        ),
        (
            lambda: OsqpSolver(np.eye(2), [0, 0], Csc.from_dense(np.eye(2)), [0, 0], [1, 1]),
            "P: expected a Csc matrix .Csc.from_dense, Csc.from_entries., got ndarray",
        ),
        (
            lambda: OsqpSolver(
                Csc.from_dense(np.ones((2, 2))), [0, 0], Csc.from_dense(np.eye(2)), [0, 0], [1, 1]
            ),
            "P: expected the upper triangle only",
        ),
        (
            lambda: OsqpSolver(
                Csc.from_dense(np.eye(2)), [0, 0], Csc.from_dense(np.eye(3)), [0] * 3, [1] * 3
            ),
            r"A: expected 2 columns \(as P\), got shape \(3, 3\)",
        ),
        (lambda: _unit(tol=1), "OSQP setting 'tol': unknown"),
        (lambda: _unit(max_iter=1.5), "OSQP setting max_iter: expected a 32-bit integer, got 1.5"),
        (lambda: _unit(max_iter=2**32 + 5), "max_iter: expected a 32-bit integer, got 4294967301"),
        (lambda: _unit(eps_abs="small"), "OSQP setting eps_abs: expected a finite number"),
        (lambda: _unit(eps_abs=np.nan), "OSQP setting eps_abs: expected a finite number, got nan"),
        (lambda: _unit(eps_abs=-1.0), "OSQP setup: expected valid data and settings"),
        (lambda: Csc.from_entries((2, 2), [0, 0], [1, 1], [1.0, 2.0]), "each .row, col. once"),
        (lambda: Csc.from_entries((2, 2), [2], [0], [1.0]), r"rows: expected indices in \[0, 2\)"),
        (lambda: Csc.from_entries((2, 2), [0], [0], [np.inf]), "values: expected finite"),
        (lambda: Csc.from_dense([1.0, 2.0]), "expected a 2-D array, got 1"),
        (lambda: Csc.from_dense([["a"]]), "Csc: expected integers or reals, got dtype <U1"),
        (lambda: Csc.from_dense(np.eye(2, dtype=complex)), "Csc: expected integers or reals"),
        (lambda: Csc.from_entries((2, 2), [0.5], [0], [1.0]), r"rows: expected integer indices"),
        (
            lambda: Csc.from_entries((2, 2), [-1], [0], [1.0]),
            r"rows: expected indices in \[0, 2\^31\)",
        ),
        (lambda: Csc.from_entries((2,), [0], [0], [1.0]), r"shape: expected \(rows, cols\)"),
        (lambda: Csc.from_entries((-1, 2), [0], [0], [1.0]), r"shape: expected .* got \(-1, 2\)"),
        (
            lambda: Csc((3, 2), [0, 1, 2], [10**7, 0], [1.0, 1.0]),
            r"indices: expected rows in \[0, 3\)",
        ),
        (
            lambda: Csc((3, 2), [0, 1, 2**30], [0, 0], [1.0, 1.0]),
            "indptr: expected 3 column pointers",
        ),
        (lambda: Csc((3, 2), [0, 2, 1, 2], [0, 1], [1.0, 1.0]), "indptr: expected 3 column"),
        (lambda: Csc((3, 3), [0, 2, 1, 2], [0, 1], [1.0, 1.0]), "indptr: expected non-decreasing"),
        (lambda: Csc((3, 1), [0, 2], [1, 0], [1.0, 1.0]), "expected strictly increasing rows"),
        (lambda: Csc((3, 1), [0, 2], [1, 1], [1.0, 1.0]), "expected strictly increasing rows"),
        (lambda: Csc((3, 1), [0, 1], [0, 1], [1.0]), r"indices: expected 1 .one per entry., got 2"),
        (lambda: Csc((3, 1), [0, 2], [0], [1.0, 1.0]), r"indices: expected 2 .one per entry."),
        (lambda: Csc((3, 1), [0, 1], [0], [np.nan]), "data: expected finite values"),
    ],
)
def test_bad_arguments_are_clear_errors(call: Any, message: str) -> None:
    with pytest.raises(ArgumentError, match=message):
        call()


def test_use_after_close_is_an_error() -> None:
    solver = _box(0.0, 1.0)
    solver.close()
    solver.close()  # idempotent
    assert solver.closed
    with pytest.raises(ArgumentError, match="used after close"):
        solver.solve()


def test_csc_takes_any_integer_and_real_arrays_and_keeps_read_only_copies() -> None:
    """int64 pointers, float32 values, a strided view: normalized, never read as raw memory."""
    values = np.array([[1.0, 9.0], [1.0, 9.0]])[:, 0]  # a strided view: 1.0, 1.0
    mat = Csc((2, 2), np.array([0, 1, 2], dtype=np.int64), np.array([0, 1]), values)
    assert mat.indptr.dtype == np.int32
    assert mat.data.flags.c_contiguous
    np.testing.assert_array_equal(mat.data, [1.0, 1.0])
    assert not mat.data.flags.writeable
    with pytest.raises(ValueError, match="read-only"):
        mat.data[0] = np.nan
    low = Csc((2, 2), [0, 1, 2], [0, 1], np.array([1.0, 1.0], dtype=np.float32))
    res = OsqpSolver(mat, [1.0, 1.0], low, [-2, -2], [2, 2], verbose=False, eps_abs=1e-9).solve()
    np.testing.assert_allclose(res.x, [-1.0, -1.0], atol=1e-6)


def test_a_refused_update_leaves_a_controller_step_failed_not_crashed(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    ctrl = DmpcController()

    def refuse(**_: Any) -> None:
        raise SolverError("OSQP update of P, A: refused (code 1)")

    monkeypatch.setattr(ctrl._plain.solver, "update", refuse)
    res = ctrl.step([2.0, 0.0, 0.0], [0.3, 0.0, 0.0], None, [[0.3, 0.0, 0.0]] * 5, 1, [2.0, 0, 0])
    assert res.status.name == "QP_FAILED"
    assert ctrl.settings.limits.violation(res.profile, np.array([0.3, 0.0, 0.0])) <= 1e-12


def test_a_bug_inside_a_controller_step_is_not_a_failed_step(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """An ArgumentError (a wrong shape: our bug) must propagate, not become QP_FAILED."""
    ctrl = DmpcController()

    def wrong_shape(**_: Any) -> None:
        raise ArgumentError("q: expected shape (15,), got (14,)")

    monkeypatch.setattr(ctrl._plain.solver, "update", wrong_shape)
    with pytest.raises(ArgumentError, match="expected shape"):
        ctrl.step([2.0, 0.0, 0.0], [0.3, 0.0, 0.0], None, [[0.3, 0.0, 0.0]] * 5, 1, [2.0, 0, 0])


@pytest.mark.parametrize(
    ("update", "message"),
    [({"q": [np.nan, 0.0]}, "q: expected finite values"), ({"l": [np.nan]}, "l: expected numbers")],
)
def test_non_finite_step_data_is_a_solver_error(update: dict[str, Any], message: str) -> None:
    """Numerical trouble the controller turns into a failed step, not a caller's bug."""
    with pytest.raises(SolverError, match=message):
        _box(0.0, 1.0).update(**update)


def test_close_from_another_thread_waits_for_the_call_in_flight() -> None:
    """A close() racing solve() must not free the workspace under it (run apart: a
    use-after-free would kill the process)."""
    code = (
        "import sys, threading, numpy as np\n"
        "sys.setswitchinterval(1e-6)  # switch threads as often as possible\n"
        "from fleet_agents.errors import ArgumentError\n"
        "from fleet_agents.control.qp import Csc, OsqpSolver\n"
        "eye = Csc.from_dense(np.eye(15))\n"
        "for _ in range(300):\n"
        "    s = OsqpSolver(eye, np.ones(15), eye, -np.ones(15), np.ones(15), verbose=False)\n"
        "    def work():\n"
        "        try:\n"
        "            for _ in range(1000):\n"
        "                s.update(q=np.ones(15)); s.warm_start(x=np.zeros(15)); s.solve()\n"
        "        except ArgumentError:\n"
        "            pass\n"
        "    t = threading.Thread(target=work); t.start(); s.close(); t.join()\n"
        "print('ok')\n"
    )
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert (out.returncode, out.stdout.strip()) == (0, "ok"), out.stderr[-2000:]


def test_a_missing_osqp_package_is_a_clear_error(monkeypatch: pytest.MonkeyPatch) -> None:
    qp._osqp.cache_clear()
    monkeypatch.setitem(sys.modules, "osqp", None)  # import osqp raises ImportError
    try:
        with pytest.raises(SolverLibraryError, match="expected the osqp package installed"):
            _box(0.0, 1.0)
    finally:
        qp._osqp.cache_clear()


def test_a_p_that_is_not_semidefinite_is_refused_before_osqp_sees_it() -> None:
    """osqp.OSQP.update drops the code of a refused factorization (the next solve would
    report the old problem solved): the facade refuses such a P and keeps the old one."""
    solver = _box(-10.0, 10.0)
    before = solver.solve()
    with pytest.raises(SolverError, match=r"P: expected positive semidefinite.*smallest -5"):
        solver.update(Px=[-5.0, 1.0])
    after = solver.solve()
    np.testing.assert_allclose(after.x, before.x, atol=1e-9)
    with pytest.raises(SolverError, match="positive semidefinite"):
        OsqpSolver(
            _triu(np.array([[1.0, 3.0], [3.0, 1.0]])),
            [0, 0],
            Csc.from_dense(np.eye(2)),
            [0, 0],
            [1, 1],
        )


def test_assume_psd_skips_only_the_factorization_check() -> None:
    """The controller's Gauss-Newton Hessian is semidefinite by construction and is given
    with ``assume_psd``: the result is the checked path's, values are still checked."""
    checked, trusted = _box(-10.0, 10.0), _box(-10.0, 10.0)
    checked.update(Px=[3.0, 2.0], q=[1.0, -1.0])
    trusted.update(Px=[3.0, 2.0], q=[1.0, -1.0], assume_psd=True)
    assert np.array_equal(checked.solve().x, trusted.solve().x)
    with pytest.raises(SolverError, match="Px: expected finite values"):
        trusted.update(Px=[np.inf, 1.0], assume_psd=True)


def test_the_controllers_hessians_are_semidefinite_as_it_assumes(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """What ``assume_psd`` rests on: every P the controller gives, plain or with the
    separation slacks, passes the factorization check it skips."""
    given: list[tuple[OsqpSolver, np.ndarray]] = []
    original = OsqpSolver.update

    def spy(self: OsqpSolver, **kw: Any) -> None:
        if kw.get("Px") is not None:
            given.append((self, np.array(kw["Px"])))
        original(self, **kw)

    monkeypatch.setattr(OsqpSolver, "update", spy)
    settings = MpcSettings(min_separation_m=1.0)
    ctrl = DmpcController(settings)
    rng = np.random.default_rng(3)
    for inst in random_instances(11, 40, settings.horizon, settings.limits):
        crossing = np.cumsum(np.full((settings.horizon, 2), 0.3), axis=0) + rng.normal(0, 1, 2)
        ctrl.step(*inst.args(), neighbours=[crossing])
    assert ctrl._separated is not None
    assert {id(s) for s, _ in given} == {id(ctrl._plain.solver), id(ctrl._separated.solver)}
    for solver, px in given:
        solver._check_convex(px)  # raises SolverError if not


def test_a_warm_start_is_copied_into_osqp() -> None:
    """The start is checked but not copied by the facade: OSQP copies it at once."""
    solver = _box(-10.0, 10.0)
    reference = solver.solve()
    start = np.array([5.0, 5.0])
    solver.warm_start(x=start)
    start[:] = np.nan
    again = solver.solve()
    np.testing.assert_allclose(again.x, reference.x, atol=1e-6)
    with pytest.raises(SolverError, match="x: expected finite values"):
        solver.warm_start(x=start)
