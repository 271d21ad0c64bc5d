"""The problems the QP/LP backends solve and the contract of a backend's adapter.

The problems
------------
:class:`QP`:  min 1/2 z'Hz + f'z  s.t.  lo <= A z <= hi,  lb <= z <= ub  (bounds optional);
:class:`LP`:  min f'z            s.t.  lo <= A z <= hi,  lb <= z <= ub.

A bound at or beyond +-:data:`INF` (1e30, DAQP's and OSQP's infinity) or +-inf means none; a row
with lo = hi is an equality.  H and A may be dense arrays or scipy sparse matrices.

The adapter
-----------
A :class:`Solver` sets one problem up in one solver; :meth:`Solver.update` changes the data
that parametric problems change (H, f and the bounds; A is fixed), and :meth:`Solver.solve`
solves from the solver's previous state where it can (warm start).  Every adapter returns a
:class:`SolverResult` with the multipliers in one sign convention,

    H z + f + A' y + y_b = 0,   y_r > 0 when row r is at its upper end, < 0 at its lower end

(y_b likewise for the bounds), so that sensitivities (value gradients) do not depend on the
solver.  The built-in adapters are in :mod:`apmpc.numerics.qp_backends`, the registry of
backends by name in :mod:`apmpc.numerics.solvers`.
"""

from __future__ import annotations

import importlib
from abc import ABC, abstractmethod
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, ClassVar, Literal

import numpy as np
import scipy.sparse as sp
from numpy.typing import ArrayLike, NDArray

from .._validation import Array
from ..errors import InputError

#: Bounds at or beyond +-INF mean "no bound" (DAQP's and OSQP's infinity).
INF = 1e30

Status = Literal["optimal", "infeasible", "failed"]
OPTIMAL: Status = "optimal"
INFEASIBLE: Status = "infeasible"
FAILED: Status = "failed"

Matrix = Any      # a 2-D array or a scipy sparse matrix
Mask = NDArray[np.bool_]      # which rows or bounds (equalities, finite ends, ...)


@dataclass(frozen=True)
class QP:
    """min 1/2 z'Hz + f'z  s.t.  lo <= A z <= hi,  lb <= z <= ub.

    Attributes
    ----------
    H : ndarray or scipy sparse matrix, shape (n, n)
        Symmetric positive (semi-)definite Hessian.
    f : array_like, shape (n,)
        Linear cost.
    A : ndarray or scipy sparse matrix, shape (m, n)
        Constraint rows (m may be 0).
    lo, hi : array_like, shape (m,)
        Their lower and upper ends.
    lb, ub : array_like, shape (n,), optional
        Bounds of z (both or neither).
    """

    H: Matrix
    f: ArrayLike
    A: Matrix
    lo: ArrayLike
    hi: ArrayLike
    lb: ArrayLike | None = None
    ub: ArrayLike | None = None


@dataclass(frozen=True)
class LP:
    """min f'z  s.t.  lo <= A z <= hi,  lb <= z <= ub  (fields as in :class:`QP`)."""

    f: ArrayLike
    A: Matrix
    lo: ArrayLike
    hi: ArrayLike
    lb: ArrayLike | None = None
    ub: ArrayLike | None = None


@dataclass(slots=True)
class SolverResult:
    """What a solve returned.

    Attributes
    ----------
    x : ndarray, shape (n,)
        The solution (the solver's last iterate unless ``status`` is "optimal").
    objective : float
        The objective at ``x`` as the solver reports it.
    status : {"optimal", "infeasible", "failed"}
        "infeasible": the solver proved the constraints inconsistent; "failed": anything else
        short of an optimum (iteration limit, inaccurate solution, numerical trouble).
    code : int or str
        The solver's own exit code.
    message : str
        Its meaning.
    solver : str
        The solver's display name.
    duals : ndarray, shape (m,)
        Multipliers y of the rows (sign convention in the module docstring).
    bound_duals : ndarray, shape (n,), or None
        Multipliers of the bounds (None without bounds).
    """

    x: Array
    objective: float
    status: Status
    code: int | str
    message: str
    solver: str
    duals: Array
    bound_duals: Array | None


class Solver(ABC):
    """One problem set up in one solver: :meth:`update` the data, :meth:`solve`.

    Parameters
    ----------
    problem : QP or LP
        The problem as first solved; its matrices define the structure kept by updates.
    options : mapping, optional
        The solver's own settings (override the adapter's defaults).

    Raises
    ------
    InputError
        For an option the solver does not know (key ``solver_options``).
    SolverFailure
        If the solver refuses the problem at set-up.
    """

    #: Registry key.
    name: ClassVar[str]
    #: The package that must be importable.
    package: ClassVar[str]
    #: Display name.
    label: ClassVar[str]
    #: Whether a result's x and duals satisfy H x + f + A'y + y_b = 0 to round-off (an
    #: active-set solver's do; an iterative solver's only to its tolerance).
    stationary: ClassVar[bool] = False

    def __init__(self, problem: QP | LP, options: Mapping[str, Any] | None = None):
        self.is_lp = isinstance(problem, LP)
        H = None if isinstance(problem, LP) else problem.H
        self.H: Matrix | None = H if H is None or sp.issparse(H) else np.asarray(H, float)
        self.f = np.array(problem.f, float)
        A = problem.A
        self.A: Matrix = A if sp.issparse(A) else np.asarray(A, float).reshape(-1, self.f.size)
        self.lo = np.array(problem.lo, float)
        self.hi = np.array(problem.hi, float)
        if (problem.lb is None) != (problem.ub is None):
            raise InputError("expected both bounds lb and ub, or neither", key="lb, ub",
                             source="argument")
        self.has_bounds = problem.lb is not None
        n = self.f.size
        self.lb = np.array(problem.lb, float) if self.has_bounds else np.full(n, -np.inf)
        self.ub = np.array(problem.ub, float) if self.has_bounds else np.full(n, np.inf)
        self.n, self.m = n, self.A.shape[0]
        self.options = {**self.defaults(), **dict(options or {})}
        self._mod = importlib.import_module(self.package)
        self._build()

    # ---- what an adapter provides --------------------------------------------------------
    def defaults(self) -> dict[str, Any]:
        """The adapter's default settings for this problem."""
        return {}

    @abstractmethod
    def _build(self) -> None:
        """Set the problem up in the solver (also after a structural change)."""

    @abstractmethod
    def _apply(self, changed: set[str]) -> None:
        """Pass the changed data (names among H, f, lo, hi, lb, ub) to the solver."""

    @abstractmethod
    def solve(self) -> SolverResult:
        """Solve with the current data."""

    # ---- common --------------------------------------------------------------------------
    def update(self, *, H: Matrix | None = None, f: ArrayLike | None = None,
               lo: ArrayLike | None = None, hi: ArrayLike | None = None,
               lb: ArrayLike | None = None, ub: ArrayLike | None = None) -> None:
        """Change the data of the problem; the next :meth:`solve` uses it.  The arrays are
        kept, not copied: pass them again after changing them in place.

        Parameters
        ----------
        H : ndarray or scipy sparse matrix, optional
            The new Hessian (QP only; same shape; a sparse H of another pattern sets the
            problem up again where the solver needs a fixed pattern).
        f : array_like, optional
            The new linear cost.
        lo, hi : array_like, optional
            The new ends of the rows (A itself is fixed).
        lb, ub : array_like, optional
            The new bounds (only for a problem set up with bounds).

        Raises
        ------
        ValueError
            For a Hessian of an LP or bounds of a problem set up without them.
        """
        if H is not None and self.is_lp:
            raise InputError("an LP has no Hessian to update", key="H", source="argument")
        if (lb is not None or ub is not None) and not self.has_bounds:
            raise InputError("the problem was set up without bounds", key="lb, ub",
                             source="argument")
        changed = set()
        if H is not None:
            self.H = H if sp.issparse(H) else np.asarray(H, float)
            changed.add("H")
        if f is not None:
            self.f = np.asarray(f, float)
            changed.add("f")
        if lo is not None:
            self.lo = np.asarray(lo, float)
            changed.add("lo")
        if hi is not None:
            self.hi = np.asarray(hi, float)
            changed.add("hi")
        if lb is not None:
            self.lb = np.asarray(lb, float)
            changed.add("lb")
        if ub is not None:
            self.ub = np.asarray(ub, float)
            changed.add("ub")
        if changed:
            self._apply(changed)

    def resolve(self, f: Array, lo: Array, hi: Array, H: Array | None = None) -> SolverResult:
        """:meth:`update` of f, lo, hi (and H when given), then :meth:`solve`: the per-solve
        path of a parametric problem, checked once when it was set up.  The caller passes
        float arrays of the set-up sizes whose ends do not cross where they did not at set-up
        (ends moved by one common shift, as Problem 3.1's are); an adapter may then hand
        them to its solver without copying or checking them (DAQP does)."""
        self.update(H=H, f=f, lo=lo, hi=hi)
        return self.solve()

    @property
    def description(self) -> str:
        """The solver and its mode, for settings records."""
        return self.label

    def _option_error(self, key: str) -> InputError:
        return InputError(f"{key!r} is not a setting of {self.label}", key="solver_options")

    def _result(self, x: ArrayLike, objective: float, status: Status, code: int | str,
                message: str, y_rows: ArrayLike, y_bounds: ArrayLike | None) -> SolverResult:
        return SolverResult(np.asarray(x, float), float(objective), status, code, message,
                            self.label, np.asarray(y_rows, float),
                            np.asarray(y_bounds, float) if self.has_bounds else None)

    def _crossed(self) -> bool:
        """Whether some lower end lies above its upper end (infeasible at a glance)."""
        return bool(np.count_nonzero(self.lo > self.hi)
                    or (self.has_bounds and np.count_nonzero(self.lb > self.ub)))

    def _unsolved(self, code: int | str, message: str) -> SolverResult:
        """The result of a problem found infeasible without solving it."""
        return self._result(np.full(self.n, np.nan), np.nan, INFEASIBLE, code, message,
                            np.zeros(self.m), np.zeros(self.n))

    def _dense_H(self) -> Array:
        if self.H is None:
            return np.zeros((self.n, self.n))
        return self.H.toarray() if sp.issparse(self.H) else self.H

    def _dense_A(self) -> Array:
        return self.A.toarray() if sp.issparse(self.A) else self.A


# ---- helpers shared by the sparse adapters -------------------------------------------------
def infinite_ends(v: Array) -> Array:
    """``v`` with every entry at or beyond +-INF replaced by +-inf."""
    return np.where(np.abs(v) >= INF, np.copysign(np.inf, v), v)


class UpperTriangle:
    """The upper triangle of H in CSC with a fixed pattern: every entry for a dense H (so that
    any dense update fits), the nonzeros for a sparse one."""

    def __init__(self, H: Matrix | None, n: int):
        if H is None:
            self.matrix = sp.csc_matrix((n, n))
        elif sp.issparse(H):
            self.matrix = sp.triu(H, format="csc")
            self.matrix.sort_indices()
        else:
            counts = np.arange(1, n + 1)
            indptr = np.concatenate([[0], np.cumsum(counts)])
            rows = np.concatenate([np.arange(c) for c in counts]) if n else np.zeros(0, int)
            cols = np.repeat(np.arange(n), counts)
            self._idx = (rows, cols)
            self.matrix = sp.csc_matrix((H[rows, cols], rows, indptr), shape=(n, n))
        self.dense = H is not None and not sp.issparse(H)

    def values(self, H: Matrix) -> Array | None:
        """The entries of H in this pattern, or None when H does not fit it."""
        if not sp.issparse(H):
            if not self.dense:
                return None
            return H[self._idx]
        T = sp.triu(H, format="csc")
        T.sort_indices()
        if (T.indptr.size != self.matrix.indptr.size or not np.array_equal(T.indptr,
                                                                           self.matrix.indptr)
                or not np.array_equal(T.indices, self.matrix.indices)):
            return None
        return T.data


