"""OSQP through its own Python API (``osqp.OSQP``), behind a small checked facade.

``OsqpSolver`` is set up once, then ``update`` (vectors and matrix values, fixed
sparsity), ``warm_start`` and ``solve``, as OSQP's documentation prescribes. What the
facade adds to ``osqp.OSQP``:

- every argument is checked first and a bad one raises
  :class:`~fleet_agents.errors.ArgumentError` or :class:`~fleet_agents.errors.SolverError`
  that says what was expected and what was got (``osqp.OSQP`` asserts, or passes NaN on);
- a ``P`` that is not positive semidefinite is refused *before* OSQP sees it: OSQP 1.x
  refuses the factorization of such an update, prints an error and returns a code that
  ``osqp.OSQP.update`` drops, after which ``solve`` reports the *old* problem solved;
- :class:`Csc`, a validated compressed-column matrix whose explicit zeros stay
  structural (so values can change later without changing the pattern);
- ``close`` (thread-safe against a call in flight) and a plain result tuple.

``osqp`` imports SciPy's sparse matrices (13 MiB resident); agents started by the
orchestrator fork from a parent that has already imported them
(:mod:`fleet_agents.process.preload`), so those pages are shared, not copied.
"""

from __future__ import annotations

import enum
import math
import threading
from dataclasses import dataclass
from functools import cache
from typing import Any, NamedTuple

import numpy as np
from numpy.typing import NDArray

from fleet_agents.errors import ArgumentError, SolverError, SolverLibraryError

__all__ = [
    "OSQP_INFTY",
    "Csc",
    "OsqpSolver",
    "QpResult",
    "QpStatus",
    "SolverLibraryError",
]

OSQP_INFTY = 1e30
"""OSQP's infinity: bounds beyond it are clipped to it (as ``osqp.OSQP`` does)."""

_INDEX = np.int32  # OSQPInt of the osqp 1.x wheels


class QpStatus(enum.IntEnum):
    """OSQP 1.x status values (``osqp.SolverStatus``)."""

    SOLVED = 1
    SOLVED_INACCURATE = 2
    PRIMAL_INFEASIBLE = 3
    PRIMAL_INFEASIBLE_INACCURATE = 4
    DUAL_INFEASIBLE = 5
    DUAL_INFEASIBLE_INACCURATE = 6
    MAX_ITER_REACHED = 7
    TIME_LIMIT_REACHED = 8
    NON_CVX = 9
    SIGINT = 10
    UNSOLVED = 11


class QpResult(NamedTuple):
    """One solve: ``x`` and ``y`` are copies (NaN where OSQP has no solution)."""

    status: QpStatus
    x: NDArray[np.float64]
    y: NDArray[np.float64]
    objective: float
    """Primal objective ½xᵀPx + qᵀx (NaN for a non-convex problem, as ``osqp.OSQP``)."""
    iterations: int


# -- the package -----------------------------------------------------------------------


@cache
def _osqp() -> Any:
    """The ``osqp`` module, imported on first use (a clear error if it is missing)."""
    try:
        import osqp
    except ImportError as exc:
        raise SolverLibraryError(
            f"OSQP: expected the osqp package installed (pip install 'osqp>=1.1'), got {exc}"
        ) from None
    version = str(getattr(osqp, "__version__", "?"))
    if not version.startswith("1."):
        raise SolverLibraryError(f"OSQP: expected osqp 1.x, got {version}")
    return osqp


@cache
def _setting_kinds() -> dict[str, type]:
    """OSQP's settings that take a number, by name, with their kind (int or float),
    read from the defaults of the installed build."""
    ext = _osqp().OSQP().ext  # the algebra's extension module that osqp.OSQP drives
    defaults = ext.OSQPSettings()
    ext.osqp_set_default_settings(defaults)
    kinds: dict[str, type] = {}
    for name in dir(defaults):
        value = getattr(defaults, name)
        if not name.startswith("_") and type(value) in (int, float):
            kinds[name] = type(value)
    return kinds


def preload() -> None:
    """Import ``osqp`` (and SciPy's sparse matrices) now rather than at the first setup:
    for a parent that forks agents (``fleet_agents.process.preload``)."""
    _osqp()
    _setting_kinds()
    import scipy.sparse  # noqa: F401 - Csc.to_scipy's


# -- the problem data ------------------------------------------------------------------


_MAX_INDEX = 2**31 - 1


def _numeric(name: str, value: Any) -> NDArray[Any]:
    """``value`` as an array of integers or reals (not bools, strings or complex)."""
    try:
        arr = np.asarray(value)
    except (TypeError, ValueError) as exc:
        raise ArgumentError(
            f"{name}: expected a numeric array, got {type(value).__name__}"
        ) from exc
    if arr.dtype.kind not in "iuf":
        raise ArgumentError(f"{name}: expected integers or reals, got dtype {arr.dtype}")
    return arr


def _indices(name: str, value: Any) -> NDArray[np.int64]:
    """Integer indices (reals only if they are whole numbers)."""
    arr = _numeric(name, value).reshape(-1)
    if arr.dtype.kind == "f" and not (np.isfinite(arr).all() and (arr == np.round(arr)).all()):
        raise ArgumentError(f"{name}: expected integer indices, got {arr.tolist()}")
    if arr.size and (arr.min() < 0 or arr.max() > _MAX_INDEX):
        raise ArgumentError(f"{name}: expected indices in [0, 2^31), got {arr.tolist()}")
    return arr.astype(np.int64)


def _finite(name: str, value: Any) -> NDArray[np.float64]:
    arr = _numeric(name, value).astype(np.float64).reshape(-1)
    if not np.isfinite(arr).all():
        raise ArgumentError(f"{name}: expected finite values, got NaN or inf")
    return arr


def _shape(value: Any) -> tuple[int, int]:
    ok = (
        isinstance(value, tuple | list)
        and len(value) == 2
        and all(isinstance(v, int | np.integer) and not isinstance(v, bool) for v in value)
    )
    if not ok or not all(0 <= v <= _MAX_INDEX for v in value):
        raise ArgumentError(f"Csc shape: expected (rows, cols) of integers >= 0, got {value!r}")
    return int(value[0]), int(value[1])


def _frozen(arr: NDArray[Any], dtype: type) -> NDArray[Any]:
    out: NDArray[Any] = np.array(arr, dtype=dtype, copy=True, order="C")
    out.flags.writeable = False
    return out


@dataclass(frozen=True)
class Csc:
    """A sparse matrix in compressed-column form, as OSQP takes it.

    Entries are in column-major order with strictly increasing row indices inside a
    column; an entry given explicitly stays structural even when its value is 0.0 (so a
    matrix's values can later change without changing its pattern). The constructor
    checks all of this (OSQP reads the arrays as they are) and keeps read-only copies.
    """

    shape: tuple[int, int]
    indptr: NDArray[np.int32]
    indices: NDArray[np.int32]
    data: NDArray[np.float64]

    def __post_init__(self) -> None:
        m, n = _shape(self.shape)
        indptr = _indices("Csc indptr", self.indptr)
        indices = _indices("Csc indices", self.indices)
        data = _finite("Csc data", self.data)
        nnz = data.size
        if indptr.size != n + 1 or indptr[0] != 0 or indptr[-1] != nnz:
            raise ArgumentError(
                f"Csc indptr: expected {n + 1} column pointers from 0 to the {nnz} entries, "
                f"got {indptr.tolist()}"
            )
        if np.any(np.diff(indptr) < 0):
            raise ArgumentError(f"Csc indptr: expected non-decreasing, got {indptr.tolist()}")
        if indices.size != nnz:
            raise ArgumentError(f"Csc indices: expected {nnz} (one per entry), got {indices.size}")
        if nnz and indices.max() >= m:
            raise ArgumentError(f"Csc indices: expected rows in [0, {m}), got {indices.tolist()}")
        increasing = np.diff(indices) > 0
        starts = indptr[1:-1]
        increasing[starts[(starts > 0) & (starts < nnz)] - 1] = True  # a new column
        if not increasing.all():
            raise ArgumentError(
                "Csc indices: expected strictly increasing rows within each column, got "
                f"{indices.tolist()} (column pointers {indptr.tolist()})"
            )
        object.__setattr__(self, "shape", (m, n))
        object.__setattr__(self, "indptr", _frozen(indptr, _INDEX))
        object.__setattr__(self, "indices", _frozen(indices, _INDEX))
        object.__setattr__(self, "data", _frozen(data, np.float64))

    @classmethod
    def from_entries(cls, shape: tuple[int, int], rows: Any, cols: Any, values: Any) -> Csc:
        """Entries (row, column, value) in any order; a repeated position is an error."""
        m, n = _shape(shape)
        r = _indices("Csc rows", rows)
        c = _indices("Csc cols", cols)
        v = _finite("Csc values", values)
        if not (r.size == c.size == v.size):
            raise ArgumentError(
                f"Csc entries: expected rows, cols, values of one length, got "
                f"{r.size}, {c.size}, {v.size}"
            )
        if r.size and r.max() >= m:
            raise ArgumentError(f"Csc rows: expected indices in [0, {m}), got {r.tolist()}")
        if c.size and c.max() >= n:
            raise ArgumentError(f"Csc cols: expected indices in [0, {n}), got {c.tolist()}")
        order = np.lexsort((r, c))
        r, c, v = r[order], c[order], v[order]
        if r.size > 1 and np.any((np.diff(c) == 0) & (np.diff(r) == 0)):
            raise ArgumentError("Csc entries: expected each (row, col) once, got a repeat")
        indptr = np.zeros(n + 1, dtype=np.int64)
        np.cumsum(np.bincount(c, minlength=n), out=indptr[1:])
        return cls((m, n), indptr.astype(_INDEX), r.astype(_INDEX), v)

    @classmethod
    def from_dense(cls, matrix: Any) -> Csc:
        """The nonzero entries of a dense 2-D array."""
        arr = _numeric("Csc", matrix).astype(np.float64)
        if arr.ndim != 2:
            raise ArgumentError(f"Csc: expected a 2-D array, got {arr.ndim} dimension(s)")
        rows, cols = np.nonzero(arr)
        return cls.from_entries(arr.shape, rows, cols, arr[rows, cols])

    @property
    def nnz(self) -> int:
        return int(self.data.size)

    def upper_triangular(self) -> bool:
        cols = np.repeat(np.arange(self.shape[1]), np.diff(self.indptr))
        return bool(np.all(self.indices <= cols))

    def to_scipy(self) -> Any:
        """The same matrix as ``scipy.sparse.csc_matrix`` (explicit zeros kept)."""
        import scipy.sparse as sparse

        return sparse.csc_matrix((self.data, self.indices, self.indptr), shape=self.shape)


# -- the solver ------------------------------------------------------------------------


def _vector(
    name: str, value: Any, size: int, bound: str = "", copy: bool = True
) -> NDArray[np.float64]:
    """A checked float64 copy of a vector of ``size``. ``bound`` is ``"lower"`` or
    ``"upper"`` for ``l`` and ``u``: infinities are allowed and clipped to OSQP's.
    ``copy=False`` (only for a value OSQP copies at once and never keeps, without a
    ``bound``): a float64 vector is checked and returned as it is."""
    if type(value) is not np.ndarray or value.dtype.kind not in "iuf":
        value = _numeric(name, value)
    if value.shape != (size,):
        raise ArgumentError(f"{name}: expected shape ({size},), got {value.shape}")
    arr: NDArray[np.float64] = np.array(value, dtype=np.float64, copy=copy or None)
    if bound == "lower":
        np.maximum(arr, -OSQP_INFTY, out=arr)
    elif bound == "upper":
        np.minimum(arr, OSQP_INFTY, out=arr)
    if bound:
        if math.isnan(arr.sum()):
            raise SolverError(f"{name}: expected numbers or +-inf, got NaN")
    elif not math.isfinite(arr.dot(arr)) and not np.isfinite(arr).all():
        raise SolverError(f"{name}: expected finite values, got NaN or inf")
    return arr


class OsqpSolver:
    """One OSQP workspace: ``min ½xᵀPx + qᵀx  s.t.  l <= Ax <= u``.

    ``P`` is the upper triangle of the (symmetric) cost matrix. ``settings`` are OSQP's
    own, by name (``eps_abs``, ``max_iter``, ``polishing``, ...); ``verbose`` defaults to
    off. The sparsity of ``P`` and ``A`` is fixed at setup; ``update`` changes values only.
    """

    def __init__(
        self,
        P: Csc,
        q: Any,
        A: Csc,
        l: Any,  # noqa: E741 - OSQP's names
        u: Any,
        **settings: float | int | bool,
    ) -> None:
        osqp = _osqp()
        for name, mat in (("P", P), ("A", A)):
            if not isinstance(mat, Csc):
                raise ArgumentError(
                    f"{name}: expected a Csc matrix (Csc.from_dense, Csc.from_entries), "
                    f"got {type(mat).__name__}"
                )
        n = P.shape[1]
        m = A.shape[0]
        if P.shape != (n, n):
            raise ArgumentError(f"P: expected a square matrix, got shape {P.shape}")
        if A.shape[1] != n:
            raise ArgumentError(f"A: expected {n} columns (as P), got shape {A.shape}")
        if not P.upper_triangular():
            raise ArgumentError("P: expected the upper triangle only, got entries below it")
        self.n, self.m = n, m
        self._p_rows = P.indices.astype(np.intp)
        self._p_cols = np.repeat(np.arange(n), np.diff(P.indptr))
        self._diag = np.diag_indices(n)
        self._p_nnz, self._a_nnz = P.nnz, A.nnz
        options: dict[str, Any] = {"verbose": False}
        options.update((key, _setting(key, value)) for key, value in settings.items())
        self._sigma = float(options.get("sigma", 1e-6))
        q_v, l_v, u_v = _vector("q", q, n), _vector("l", l, m, "lower"), _vector("u", u, m, "upper")
        _check_bounds(l_v, u_v)
        self._check_convex(P.data)
        self._l, self._u = l_v, u_v
        prob = osqp.OSQP()
        try:
            prob.setup(P.to_scipy(), q_v, A.to_scipy(), l_v, u_v, **options)
        except (ValueError, getattr(osqp, "OSQPException", ValueError)) as exc:
            raise ArgumentError(
                f"OSQP setup: expected valid data and settings, got {exc!r}"
            ) from None
        self._prob: Any = prob
        # one call at a time: a close() from another thread waits for the call in flight
        self._lock = threading.Lock()

    # -- per-step API -------------------------------------------------------------------

    def update(
        self,
        *,
        q: Any = None,
        l: Any = None,  # noqa: E741 - OSQP's names
        u: Any = None,
        Px: Any = None,
        Ax: Any = None,
        assume_psd: bool = False,
    ) -> None:
        """New values of ``q``, ``l``, ``u`` and of the entries of ``P`` and ``A``
        (all of them, in CSC data order). A value OSQP would refuse raises
        :class:`~fleet_agents.errors.SolverError` and leaves the problem unchanged.

        ``assume_psd``: the caller knows ``P`` is positive semidefinite by construction
        (a Gram matrix ``JᵀJ`` plus a constant semidefinite part, as the controller's
        Gauss-Newton Hessian), so its factorization check is skipped, in the spirit of
        SciPy's ``assume_a="pos"``. The values are still checked finite. A ``P`` that is
        not semidefinite given this way is OSQP's to refuse, and its refusal is silent:
        the facade cannot see it."""
        with self._lock:
            prob = self._live()
            new: dict[str, NDArray[np.float64]] = {}
            if q is not None:
                new["q"] = _vector("q", q, self.n)
            if l is not None:
                new["l"] = _vector("l", l, self.m, "lower")
            if u is not None:
                new["u"] = _vector("u", u, self.m, "upper")
            if Px is not None:
                new["Px"] = _vector("Px", Px, self._p_nnz)
            if Ax is not None:
                new["Ax"] = _vector("Ax", Ax, self._a_nnz)
            if "l" in new or "u" in new:
                _check_bounds(new.get("l", self._l), new.get("u", self._u))
            if "Px" in new and not assume_psd:
                self._check_convex(new["Px"])
            if new:
                prob.update(**new)
                self._l, self._u = new.get("l", self._l), new.get("u", self._u)

    def warm_start(self, x: Any = None, y: Any = None) -> None:
        """Start the next solve from primal ``x`` and/or dual ``y``."""
        with self._lock:
            prob = self._live()
            # OSQP copies the start into its workspace
            xs = None if x is None else _vector("x", x, self.n, copy=False)
            ys = None if y is None else _vector("y", y, self.m, copy=False)
            if prob.warm_start(x=xs, y=ys) != 0:
                raise ArgumentError("OSQP warm start: refused")

    def solve(self) -> QpResult:
        """Solve; the outcome is the status (never an exception for a hard problem)."""
        with self._lock:
            res = self._live().solve(raise_error=False)
            info = res.info
            status = _status(info.status_val)
            objective = math.nan if status is QpStatus.NON_CVX else float(info.obj_val)
            x = np.array(res.x, dtype=np.float64)
            y = np.array(res.y, dtype=np.float64)
            return QpResult(status, x, y, objective, int(info.iter))

    def close(self) -> None:
        """Free the workspace (also done when the object is collected); idempotent."""
        with self._lock:
            self._prob = None

    @property
    def closed(self) -> bool:
        return self._prob is None

    def _live(self) -> Any:
        if self._prob is None:
            raise ArgumentError("OsqpSolver: used after close()")
        return self._prob

    def _check_convex(self, values: NDArray[np.float64]) -> None:
        """P (its upper-triangle ``values``) plus OSQP's sigma must factor: the condition
        OSQP's KKT factorization needs, checked before OSQP is given the values."""
        n = self.n
        full = np.zeros((n, n))
        full[self._p_rows, self._p_cols] = values
        full[self._p_cols, self._p_rows] = values
        full[self._diag] += self._sigma
        try:
            np.linalg.cholesky(full)
        except np.linalg.LinAlgError:
            raise SolverError(
                "P: expected positive semidefinite, got a matrix with a negative eigenvalue "
                f"(smallest {float(np.linalg.eigvalsh(full - self._sigma * np.eye(n))[0]):.3g}; "
                "OSQP would refuse its factorization)"
            ) from None


def _check_bounds(lo: NDArray[np.float64], hi: NDArray[np.float64]) -> None:
    bad = np.flatnonzero(lo > hi)
    if bad.size:
        i = int(bad[0])
        raise ArgumentError(f"l, u: expected l <= u, got l[{i}] = {lo[i]} > u[{i}] = {hi[i]}")


_INT32 = (-(2**31), 2**31 - 1)


def _setting(key: str, value: Any) -> int | float:
    kinds = _setting_kinds()
    kind = kinds.get(key)
    if kind is int:
        if not isinstance(value, bool | int | np.integer) or not (_INT32[0] <= value <= _INT32[1]):
            raise ArgumentError(f"OSQP setting {key}: expected a 32-bit integer, got {value!r}")
        return int(value)
    if kind is float:
        ok = not isinstance(value, bool) and isinstance(
            value, int | float | np.integer | np.floating
        )
        if not ok or not math.isfinite(value):
            raise ArgumentError(f"OSQP setting {key}: expected a finite number, got {value!r}")
        return float(value)
    known = ", ".join(sorted(kinds))
    raise ArgumentError(f"OSQP setting {key!r}: unknown (known: {known})")


def _status(value: int) -> QpStatus:
    """OSQP's status value (a value this module does not know counts as unsolved)."""
    try:
        return QpStatus(value)
    except ValueError:
        return QpStatus.UNSOLVED
