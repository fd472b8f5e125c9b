"""OSQP through its C API: the library the ``osqp`` package installs, without its Python layer.

Why not ``osqp.OSQP``: importing the ``osqp`` package imports SciPy's sparse matrices (its
``setup`` takes ``scipy.sparse`` matrices and its C++ ``CSC`` type imports
``scipy.sparse`` itself; SciPy's array-API layer then loads most of numpy's optional
submodules) and Jinja2 (for code generation): 13 MiB more resident after an agent's
imports, and 79.6 instead of 69.5 MiB per agent in a 100-vehicle fleet, for a solver
whose matrices here have 15 columns. This module calls the same C functions of the same
library, with the same arguments, as ``osqp.OSQP`` does: ``tests/test_qp.py`` checks the
results are bit-identical on random problems and on the controller's own QPs.

The C structures are declared for OSQP 1.0 as the ``osqp`` 1.1 wheels build it (32-bit
``OSQPInt``, double ``OSQPFloat``). A wrong declaration would not fail loudly, so the
library is checked once, when first used: its version, every default setting read back
through the declared layout, and a small QP with a known solution solved and its status,
solution and objective read back. Anything unexpected raises
:class:`SolverLibraryError`, which says what was expected and what was got.

The class mirrors ``osqp.OSQP``: set up once, then ``update`` (vectors and matrix values,
fixed sparsity), ``warm_start``, ``solve``.
"""

from __future__ import annotations

import ctypes
import enum
import importlib.machinery
import importlib.util
import math
import threading
import weakref
from dataclasses import dataclass
from pathlib import Path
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

_Int = ctypes.c_int32  # OSQPInt of the osqp 1.x wheels (OSQP_USE_LONG off)
_Float = ctypes.c_double  # OSQPFloat (OSQP_USE_FLOAT off)
_Enum = ctypes.c_int
_INDEX = np.int32


class QpStatus(enum.IntEnum):
    """OSQP 1.0 status values (``osqp_api_constants.h``; ``osqp.SolverStatus``)."""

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


# -- the C structures ------------------------------------------------------------------


class _CscMatrix(ctypes.Structure):
    _fields_ = [
        ("m", _Int),
        ("n", _Int),
        ("p", ctypes.c_void_p),
        ("i", ctypes.c_void_p),
        ("x", ctypes.c_void_p),
        ("nzmax", _Int),
        ("nz", _Int),
        # Newer OSQP 1.0 headers end with ``owned``; older ones do not. Setup only reads
        # the fields above (it copies the matrix), and 0 means "the caller owns the data".
        ("owned", _Int),
    ]


_INT_SETTINGS = (
    "verbose",
    "warm_starting",
    "scaling",
    "polishing",
    "rho_is_vec",
    "adaptive_rho",
    "adaptive_rho_interval",
    "max_iter",
    "scaled_termination",
    "check_termination",
    "check_dualgap",
    "polish_refine_iter",
)
_FLOAT_SETTINGS = (
    "rho",
    "sigma",
    "alpha",
    "adaptive_rho_fraction",
    "adaptive_rho_tolerance",
    "eps_abs",
    "eps_rel",
    "eps_prim_inf",
    "eps_dual_inf",
    "time_limit",
    "delta",
)


class _Settings(ctypes.Structure):
    _fields_ = [
        ("device", _Int),
        ("linsys_solver", _Enum),
        ("allocate_solution", _Int),
        ("verbose", _Int),
        ("profiler_level", _Int),
        ("warm_starting", _Int),
        ("scaling", _Int),
        ("polishing", _Int),
        ("rho", _Float),
        ("rho_is_vec", _Int),
        ("sigma", _Float),
        ("alpha", _Float),
        ("cg_max_iter", _Int),
        ("cg_tol_reduction", _Int),
        ("cg_tol_fraction", _Float),
        ("cg_precond", _Enum),
        ("adaptive_rho", _Int),
        ("adaptive_rho_interval", _Int),
        ("adaptive_rho_fraction", _Float),
        ("adaptive_rho_tolerance", _Float),
        ("max_iter", _Int),
        ("eps_abs", _Float),
        ("eps_rel", _Float),
        ("eps_prim_inf", _Float),
        ("eps_dual_inf", _Float),
        ("scaled_termination", _Int),
        ("check_termination", _Int),
        ("check_dualgap", _Int),
        ("time_limit", _Float),
        ("delta", _Float),
        ("polish_refine_iter", _Int),
    ]


# What ``osqp_set_default_settings`` writes in OSQP 1.0 (its documented defaults): read
# back through ``_Settings``, these pin the layout of every field.
_DEFAULT_SETTINGS: dict[str, float] = {
    "device": 0,
    "linsys_solver": 1,  # OSQP_DIRECT_SOLVER (QDLDL)
    "allocate_solution": 1,
    "verbose": 1,
    "profiler_level": 0,
    "warm_starting": 1,
    "scaling": 10,
    "polishing": 0,
    "rho": 0.1,
    "rho_is_vec": 1,
    "sigma": 1e-6,
    "alpha": 1.6,
    "cg_max_iter": 20,
    "cg_tol_reduction": 10,
    "cg_tol_fraction": 0.15,
    "cg_precond": 1,  # OSQP_DIAGONAL_PRECONDITIONER
    "adaptive_rho": 1,
    "adaptive_rho_interval": 50,
    "adaptive_rho_fraction": 0.4,
    "adaptive_rho_tolerance": 5.0,
    "max_iter": 4000,
    "eps_abs": 1e-3,
    "eps_rel": 1e-3,
    "eps_prim_inf": 1e-4,
    "eps_dual_inf": 1e-4,
    "scaled_termination": 0,
    "check_termination": 25,
    "check_dualgap": 1,
    "time_limit": 1e10,
    "delta": 1e-6,
    "polish_refine_iter": 3,
}


class _Info(ctypes.Structure):
    _fields_ = [
        ("status", ctypes.c_char * 32),
        ("status_val", _Int),
        ("status_polish", _Int),
        ("obj_val", _Float),
        ("dual_obj_val", _Float),
        ("prim_res", _Float),
        ("dual_res", _Float),
        ("duality_gap", _Float),
        ("iter", _Int),
        ("rho_updates", _Int),
        ("rho_estimate", _Float),
        ("setup_time", _Float),
        ("solve_time", _Float),
        ("update_time", _Float),
        ("polish_time", _Float),
        ("run_time", _Float),
        ("primdual_int", _Float),
        ("rel_kkt_error", _Float),
    ]


class _Solution(ctypes.Structure):
    _fields_ = [
        ("x", ctypes.POINTER(_Float)),
        ("y", ctypes.POINTER(_Float)),
        ("prim_inf_cert", ctypes.POINTER(_Float)),
        ("dual_inf_cert", ctypes.POINTER(_Float)),
    ]


class _Solver(ctypes.Structure):
    _fields_ = [
        ("settings", ctypes.POINTER(_Settings)),
        ("solution", ctypes.POINTER(_Solution)),
        ("info", ctypes.POINTER(_Info)),
        ("work", ctypes.c_void_p),
    ]


# -- the library -----------------------------------------------------------------------


def _library_path() -> Path:
    """The ``osqp`` package's builtin-algebra extension, found without importing it."""
    spec = importlib.util.find_spec("osqp")
    if spec is None or not spec.submodule_search_locations:
        raise SolverLibraryError("OSQP: expected the osqp package installed, got none")
    for folder in spec.submodule_search_locations:
        for suffix in importlib.machinery.EXTENSION_SUFFIXES:
            path = Path(folder) / f"ext_builtin{suffix}"
            if path.is_file():
                return path
    folders = list(spec.submodule_search_locations)
    raise SolverLibraryError(f"OSQP: expected its builtin algebra (ext_builtin) in {folders}")


_library: ctypes.PyDLL | None = None


def _load() -> ctypes.PyDLL:
    """Load and check the library once per process."""
    global _library
    if _library is not None:
        return _library
    # PyDLL: calls keep the GIL. A CDLL call releases it, and at each of the
    # controller's many short calls (microseconds) a Zenoh callback thread waiting for
    # it could take it and make the control loop wait for it back.
    lib = ctypes.PyDLL(str(_library_path()))
    ptr, i = ctypes.c_void_p, _Int
    sigs: dict[str, tuple[Any, list[Any]]] = {
        "osqp_version": (ctypes.c_char_p, []),
        "osqp_error_message": (ctypes.c_char_p, [i]),
        "osqp_set_default_settings": (None, [ptr]),
        "osqp_setup": (i, [ptr, ptr, ptr, ptr, ptr, ptr, i, i, ptr]),
        "osqp_solve": (i, [ptr]),
        "osqp_cleanup": (i, [ptr]),
        "osqp_warm_start": (i, [ptr, ptr, ptr]),
        "osqp_update_data_vec": (i, [ptr, ptr, ptr, ptr]),
        "osqp_update_data_mat": (i, [ptr, ptr, ptr, i, ptr, ptr, i]),
    }
    for name, (restype, argtypes) in sigs.items():
        fn = getattr(lib, name)
        fn.restype = restype
        fn.argtypes = argtypes
    version = (lib.osqp_version() or b"").decode(errors="replace")
    if not version.startswith("1."):
        raise SolverLibraryError(f"OSQP: expected library version 1.x, got {version!r}")
    # A library whose settings structure is longer than declared would write past ours:
    # let it write into a larger buffer first and look at what lies beyond.
    size = ctypes.sizeof(_Settings)
    probe = (ctypes.c_ubyte * (size + 512))(*([0xA5] * (size + 512)))
    lib.osqp_set_default_settings(probe)
    beyond = bytes(probe)[size:]
    if beyond != bytes([0xA5]) * len(beyond):
        written = size + max(i for i, b in enumerate(beyond) if b != 0xA5) + 1
        raise SolverLibraryError(
            f"OSQP {version}: expected a settings structure of {size} bytes, got one of at "
            f"least {written} (a build this module was not written for)"
        )
    settings = _Settings.from_buffer_copy(bytes(probe)[:size])
    wrong = {
        name: getattr(settings, name)
        for name, value in _DEFAULT_SETTINGS.items()
        if getattr(settings, name) != value
    }
    if wrong:
        raise SolverLibraryError(
            f"OSQP {version}: expected the default settings {_DEFAULT_SETTINGS} through the "
            f"declared layout, got {wrong} (a build this module was not written for)"
        )
    _library = lib
    try:
        _self_test()
    except BaseException:
        _library = None
        raise
    return lib


def _self_test() -> None:
    """Solve a QP with a known solution and check what the declared layout reads back."""
    p = Csc.from_dense(np.array([[4.0, 1.0], [0.0, 2.0]]))
    a = Csc.from_dense(np.array([[1.0, 1.0], [1.0, 0.0], [0.0, 1.0]]))
    q = np.array([1.0, 1.0])
    solver = OsqpSolver(
        p,
        q,
        a,
        np.array([1.0, 0.0, 0.0]),
        np.array([1.0, 0.7, 0.7]),
        verbose=False,
        eps_abs=1e-9,
        eps_rel=1e-9,
        max_iter=10_000,
    )
    try:
        res = solver.solve()
        info = solver._info()
        status_text = info.status.decode(errors="replace")
    finally:
        solver.close()
    x_known = np.array([0.3, 0.7])
    full = np.array([[4.0, 1.0], [1.0, 2.0]])
    objective = 0.5 * float(res.x @ full @ res.x) + float(q @ res.x)
    problems = []
    if res.status is not QpStatus.SOLVED or status_text != "solved":
        problems.append(f"status {int(res.status)} {status_text!r}")
    if not (np.all(np.isfinite(res.x)) and np.abs(res.x - x_known).max() < 1e-6):
        problems.append(f"x {res.x.tolist()}")
    if not math.isclose(res.objective, objective, rel_tol=1e-9):
        problems.append(f"objective {res.objective} (x gives {objective})")
    if not 1 <= res.iterations <= 10_000:
        problems.append(f"iterations {res.iterations}")
    if problems:
        raise SolverLibraryError(
            "OSQP self-test: expected status 1 'solved', x = [0.3, 0.7], the objective of x "
            f"and 1..10000 iterations, got {'; '.join(problems)}"
        )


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

    def _struct(self) -> _CscMatrix:
        return _CscMatrix(
            self.shape[0],
            self.shape[1],
            self.indptr.ctypes.data,
            self.indices.ctypes.data,
            self.data.ctypes.data,
            self.nnz,
            -1,
            0,
        )


class _Buffer:
    """A float64 vector handed to OSQP: values are checked and copied into memory that
    stays put, so each call passes a fixed address (OSQP copies what it is given).

    ``bound`` is ``"lower"`` or ``"upper"`` for ``l`` and ``u``: infinities are allowed
    and clipped to OSQP's (``l`` from below, ``u`` from above, as ``osqp.OSQP`` does).
    """

    __slots__ = ("address", "array", "bound", "name")

    def __init__(self, name: str, size: int, *, bound: str = "") -> None:
        self.name = name
        self.array: NDArray[np.float64] = np.zeros(size)
        self.address = int(self.array.ctypes.data)
        self.bound = bound

    def load(self, value: Any) -> int:
        arr = self.array
        if type(value) is not np.ndarray or value.dtype.kind not in "iuf":
            value = _numeric(self.name, value)
        if value.shape != arr.shape:
            raise ArgumentError(f"{self.name}: expected shape {arr.shape}, got {value.shape}")
        np.copyto(arr, value)
        if self.bound:
            if self.bound == "lower":
                np.maximum(arr, -OSQP_INFTY, out=arr)
            else:
                np.minimum(arr, OSQP_INFTY, out=arr)
            if math.isnan(arr.sum()):
                raise SolverError(f"{self.name}: expected numbers or +-inf, got NaN")
        elif not math.isfinite(arr @ arr) and not np.isfinite(arr).all():
            raise SolverError(f"{self.name}: expected finite values, got NaN or inf")
        return self.address


# -- the solver ------------------------------------------------------------------------


class OsqpSolver:
    """One OSQP workspace: ``min ½xᵀPx + qᵀx  s.t.  l <= Ax <= u``.

    ``P`` is the upper triangle of the (symmetric) cost matrix. ``settings`` are OSQP's
    own, by their C names (``eps_abs``, ``max_iter``, ``polishing``, ...). The sparsity of
    ``P`` and ``A`` is fixed at setup; ``update`` changes values only.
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
        lib = _load()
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
        self._q, self._l = _Buffer("q", n), _Buffer("l", m, bound="lower")
        self._u = _Buffer("u", m, bound="upper")
        self._px, self._ax = _Buffer("Px", P.nnz), _Buffer("Ax", A.nnz)
        self._x, self._y = _Buffer("x", n), _Buffer("y", m)
        q_at, l_at, u_at = self._q.load(q), self._l.load(l), self._u.load(u)
        self._check_bounds()
        config = _Settings()
        lib.osqp_set_default_settings(ctypes.byref(config))
        for key, value in settings.items():
            _set(config, key, value)
        p_struct, a_struct = P._struct(), A._struct()
        handle = ctypes.POINTER(_Solver)()
        flag = lib.osqp_setup(
            ctypes.byref(handle),
            ctypes.byref(p_struct),
            q_at,
            ctypes.byref(a_struct),
            l_at,
            u_at,
            m,
            n,
            ctypes.byref(config),
        )
        if flag != 0:
            if handle:
                lib.osqp_cleanup(handle)
            raise ArgumentError(f"OSQP setup: expected valid data and settings, got {_error(flag)}")
        self._lib = lib
        self._handle: Any = handle
        self._finalizer = weakref.finalize(self, lib.osqp_cleanup, handle)
        # one call at a time: a close() from another thread waits for the call in flight
        # (the workspace must not be freed under it)
        self._lock = threading.Lock()
        # OSQP allocates these once, at setup, and frees them at cleanup: views stay valid
        # for the solver's life (and are only read while it is alive)
        self._info_struct: _Info = handle.contents.info.contents
        solution = handle.contents.solution.contents
        self._x_view = np.ctypeslib.as_array(solution.x, shape=(n,))
        self._y_view = np.ctypeslib.as_array(solution.y, shape=(m,))

    # -- per-step API -------------------------------------------------------------------

    def update(
        self,
        *,
        q: Any = None,
        l: Any = None,  # noqa: E741 - OSQP's names
        u: Any = None,
        Px: Any = None,
        Ax: Any = None,
    ) -> None:
        """New values of ``q``, ``l``, ``u`` and of the entries of ``P`` and ``A``
        (all of them, in CSC data order). A value OSQP would refuse raises
        :class:`~fleet_agents.errors.SolverError` and leaves the problem unchanged."""
        with self._lock:
            handle = self._live()
            if q is not None or l is not None or u is not None:
                q_at = None if q is None else self._q.load(q)
                l_at = None if l is None else self._l.load(l)
                u_at = None if u is None else self._u.load(u)
                if l is not None or u is not None:
                    self._check_bounds()
                flag = self._lib.osqp_update_data_vec(handle, q_at, l_at, u_at)
                if flag != 0:
                    raise SolverError(f"OSQP update of q, l, u: refused (code {flag})")
            if Px is not None or Ax is not None:
                p_nnz, a_nnz = self._px.array.size, self._ax.array.size
                flag = self._lib.osqp_update_data_mat(
                    handle,
                    None if Px is None else self._px.load(Px),
                    None,
                    0 if Px is None else p_nnz,
                    None if Ax is None else self._ax.load(Ax),
                    None,
                    0 if Ax is None else a_nnz,
                )
                if flag != 0:
                    raise SolverError(
                        f"OSQP update of P, A: refused (code {flag}; a P that is not positive "
                        "semidefinite fails the factorization)"
                    )

    def warm_start(self, x: Any = None, y: Any = None) -> None:
        """Start the next solve from primal ``x`` and/or dual ``y``."""
        with self._lock:
            handle = self._live()
            flag = self._lib.osqp_warm_start(
                handle,
                None if x is None else self._x.load(x),
                None if y is None else self._y.load(y),
            )
            if flag != 0:
                raise ArgumentError(f"OSQP warm start: refused (code {flag})")

    def solve(self) -> QpResult:
        """Solve; the outcome is the status (never an exception for a hard problem)."""
        with self._lock:
            handle = self._live()
            self._lib.osqp_solve(handle)
            info = self._info_struct
            status = _status(info.status_val)
            objective = math.nan if status is QpStatus.NON_CVX else float(info.obj_val)
            x, y = self._x_view.copy(), self._y_view.copy()
            return QpResult(status, x, y, objective, info.iter)

    def close(self) -> None:
        """Free the workspace (also done when the object is collected); idempotent."""
        with self._lock:
            self._finalizer()

    @property
    def closed(self) -> bool:
        return not self._finalizer.alive

    def _live(self) -> Any:
        if not self._finalizer.alive:
            raise ArgumentError("OsqpSolver: used after close()")
        return self._handle

    def _check_bounds(self) -> None:
        lo, hi = self._l.array, self._u.array
        bad = np.flatnonzero(lo > hi)
        if bad.size:
            i = int(bad[0])
            raise ArgumentError(f"l, u: expected l <= u, got l[{i}] = {lo[i]} > u[{i}] = {hi[i]}")

    def _info(self) -> _Info:
        with self._lock:
            self._live()
            return self._info_struct


_INT32 = (-(2**31), 2**31 - 1)


def _set(config: _Settings, key: str, value: Any) -> None:
    if key in _INT_SETTINGS:
        if not isinstance(value, bool | int | np.integer) or not (_INT32[0] <= value <= _INT32[1]):
            raise ArgumentError(f"OSQP setting {key}: expected a 32-bit integer, got {value!r}")
        setattr(config, key, int(value))
    elif key in _FLOAT_SETTINGS:
        ok = not isinstance(value, bool) and isinstance(
            value, int | float | np.integer | np.floating
        )
        if not ok or not math.isfinite(value):
            raise ArgumentError(f"OSQP setting {key}: expected a finite number, got {value!r}")
        setattr(config, key, float(value))
    else:
        known = ", ".join(sorted(_INT_SETTINGS + _FLOAT_SETTINGS))
        raise ArgumentError(f"OSQP setting {key!r}: unknown (known: {known})")


def _status(value: int) -> QpStatus:
    """OSQP's status value (a value this module does not know counts as unsolved)."""
    try:
        return QpStatus(value)
    except ValueError:
        return QpStatus.UNSOLVED


def _error(flag: int) -> str:
    assert _library is not None
    message = (_library.osqp_error_message(flag) or b"").decode(errors="replace")
    return f"error {flag} ({message or 'no message'})"
