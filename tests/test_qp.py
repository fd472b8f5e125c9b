"""OSQP through its C API: bit-identical to ``osqp.OSQP``, checked layout, clear errors."""

from __future__ import annotations

import ctypes
import subprocess
import sys
from collections.abc import Iterator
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
    rng: np.random.Generator, n: int, m: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """A convex QP with a full upper-triangular P, a sparse A and some infinite bounds."""
    g = rng.normal(size=(n, n))
    p = g @ g.T + 0.1 * np.eye(n)
    a = rng.normal(size=(m, n)) * (rng.random((m, n)) < 0.4)
    a[np.arange(m), rng.integers(0, n, m)] = 1.0  # no empty row
    center = a @ rng.normal(size=n)
    lo = center - rng.random(m)
    hi = center + rng.random(m)
    lo[rng.random(m) < 0.2] = -np.inf
    hi[rng.random(m) < 0.2] = np.inf
    return p, rng.normal(size=n), a, lo, hi


def _pair(
    p: np.ndarray, q: np.ndarray, a: np.ndarray, lo: np.ndarray, hi: np.ndarray
) -> tuple[osqp.OSQP, OsqpSolver, np.ndarray, np.ndarray]:
    n = p.shape[0]
    rows, cols = np.triu_indices(n)
    order = np.lexsort((rows, cols))
    rows, cols = rows[order], cols[order]
    ref = osqp.OSQP()
    ref.setup(
        sp.csc_matrix((p[rows, cols], (rows, cols)), shape=(n, n)),
        q,
        sp.csc_matrix(a),
        lo,
        hi,
        **SETTINGS,
    )
    p_csc = Csc.from_entries((n, n), rows, cols, p[rows, cols])
    ours = OsqpSolver(p_csc, q, Csc.from_dense(a), lo, hi, **SETTINGS)
    return ref, ours, rows, cols


def _same(ref_res: Any, res: QpResult) -> None:
    assert int(res.status) == ref_res.info.status_val
    assert res.iterations == ref_res.info.iter
    np.testing.assert_array_equal(res.x, ref_res.x)
    np.testing.assert_array_equal(res.y, ref_res.y)
    assert res.objective == ref_res.info.obj_val


@pytest.mark.parametrize("seed", range(6))
def test_setup_updates_warm_starts_and_solves_bit_identical_to_osqp(seed: int) -> None:
    rng = np.random.default_rng(seed)
    n, m = int(rng.integers(2, 16)), int(rng.integers(1, 31))
    p, q, a, lo, hi = _random_problem(rng, n, m)
    ref, ours, rows, cols = _pair(p, q, a, lo, hi)
    _same(ref.solve(raise_error=False), ours.solve())
    a_mat = sp.csc_matrix(a)
    for _ in range(8):
        p2, q2, _a, lo2, hi2 = _random_problem(rng, n, m)
        ax = a_mat.data * (1.0 + 0.1 * rng.normal(size=a_mat.nnz))
        ref.update(q=q2, Px=p2[rows, cols], l=lo2, u=hi2)
        ours.update(q=q2, Px=p2[rows, cols], l=lo2, u=hi2)
        ref.update(Ax=ax)
        ours.update(Ax=ax)
        x0, y0 = rng.normal(size=n), rng.normal(size=m)
        ref.warm_start(x=x0, y=y0)
        ours.warm_start(x=x0, y=y0)
        _same(ref.solve(raise_error=False), ours.solve())
    ours.close()


def test_the_controllers_qps_match_osqp_bit_for_bit(monkeypatch: pytest.MonkeyPatch) -> None:
    """Record every call the controller makes on its solver, replay them on osqp.OSQP."""
    calls: list[tuple[str, dict[str, Any]]] = []
    results: list[QpResult] = []
    original_init = OsqpSolver.__init__

    def init(self: OsqpSolver, P: Csc, q: Any, A: Csc, lo: Any, hi: Any, **kw: Any) -> None:
        calls.append(("setup", {"P": P, "q": q, "A": A, "l": lo.copy(), "u": hi.copy(), **kw}))
        original_init(self, P, q, A, lo, hi, **kw)
        inner_update, inner_warm, inner_solve = self.update, self.warm_start, self.solve

        def update(**kw: Any) -> None:
            calls.append(("update", {k: np.array(v) for k, v in kw.items() if v is not None}))
            inner_update(**kw)

        def warm_start(**kw: Any) -> None:
            calls.append(("warm_start", {k: np.array(v) for k, v in kw.items()}))
            inner_warm(**kw)

        def solve() -> QpResult:
            calls.append(("solve", {}))
            res = inner_solve()
            results.append(res)
            return res

        self.update, self.warm_start, self.solve = update, warm_start, solve  # type: ignore[method-assign]

    qp._load()  # the library's self-test first, so that it is not recorded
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
    ref = osqp.OSQP()
    replayed = 0
    for name, kw in calls:
        if name == "setup":
            P, A = kw.pop("P"), kw.pop("A")
            ref = osqp.OSQP()
            ref.setup(
                sp.csc_matrix((P.data, P.indices, P.indptr), shape=P.shape),
                kw.pop("q"),
                sp.csc_matrix((A.data, A.indices, A.indptr), shape=A.shape),
                kw.pop("l"),
                kw.pop("u"),
                **kw,
            )
        elif name == "update":
            ref.update(**kw)
        elif name == "warm_start":
            ref.warm_start(**kw)
        else:
            _same(ref.solve(raise_error=False), results[replayed])
            replayed += 1
    assert replayed == len(results) > 100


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
    for status in QpStatus:
        assert int(getattr(osqp.SolverStatus, f"OSQP_{status.name}")) == int(status)
    assert {s.name for s in osqp.SolverStatus} == {f"OSQP_{s.name}" for s in QpStatus}
    assert osqp.constant("OSQP_INFTY") == OSQP_INFTY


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


@pytest.fixture
def fresh_library() -> Iterator[None]:
    saved = qp._library
    qp._library = None
    yield
    qp._library = saved


def test_a_library_with_another_settings_layout_is_refused(
    monkeypatch: pytest.MonkeyPatch, fresh_library: None
) -> None:
    monkeypatch.setitem(qp._DEFAULT_SETTINGS, "max_iter", 2000)
    with pytest.raises(SolverLibraryError, match=r"got \{'max_iter': 4000\}"):
        _box(0.0, 1.0)
    assert qp._library is None  # not cached: the next use checks again


@pytest.mark.parametrize(
    ("wrong", "reported"),
    [
        ({"objective": 7.5}, "objective 7.5"),
        ({"iterations": 0}, "iterations 0"),
        ({"status": QpStatus.SOLVED_INACCURATE}, "status 2"),
        ({"x": np.array([0.7, 0.3])}, r"x \[0.7, 0.3\]"),
    ],
)
def test_a_library_that_reads_back_wrong_is_refused(
    monkeypatch: pytest.MonkeyPatch, fresh_library: None, wrong: dict[str, Any], reported: str
) -> None:
    """What a mis-declared OSQPInfo or OSQPSolution would read: the self-test refuses it."""
    original = OsqpSolver.solve

    def solve(self: OsqpSolver) -> QpResult:
        return original(self)._replace(**wrong)

    monkeypatch.setattr(OsqpSolver, "solve", solve)
    with pytest.raises(SolverLibraryError, match=f"OSQP self-test: expected .*got .*{reported}"):
        _box(0.0, 1.0)


def test_a_missing_osqp_package_is_a_clear_error(
    monkeypatch: pytest.MonkeyPatch, fresh_library: None
) -> None:
    monkeypatch.setattr(qp.importlib.util, "find_spec", lambda name: None)
    with pytest.raises(SolverLibraryError, match="expected the osqp package installed"):
        _box(0.0, 1.0)


def test_agent_processes_import_neither_scipy_nor_the_osqp_python_layer() -> None:
    """The memory this module exists for: an agent's imports leave SciPy, the osqp package
    and Jinja2 out (an agent that imports them is 13 MiB larger)."""
    code = (
        "import sys\n"
        "import fleet_agents.__main__, fleet_agents.process.agent\n"
        "from fleet_agents.config import load_config\n"
        "from fleet_agents.control.mpc import DmpcController\n"
        "DmpcController().step([2.0, 0, 0], [0.3, 0, 0], None, [[0.3, 0, 0]] * 5, 1, [2.0, 0, 0])\n"
        "print(sorted({m.split('.')[0] for m in sys.modules} & {'scipy', 'osqp', 'jinja2'}))\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], capture_output=True, text=True, timeout=120, check=True
    )
    assert out.stdout.strip() == "[]"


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


def test_a_library_with_a_longer_settings_structure_is_refused(
    monkeypatch: pytest.MonkeyPatch, fresh_library: None
) -> None:
    """As if the library's structure had fields beyond those declared here."""

    class Short(ctypes.Structure):
        _fields_ = qp._Settings._fields_[:-2]

    monkeypatch.setattr(qp, "_Settings", Short)
    with pytest.raises(SolverLibraryError, match="expected a settings structure of 176 bytes"):
        _box(0.0, 1.0)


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
