"""The solvers of the optimal control problems: a QP and an LP described apart from the solver,
and one small adapter per solver in a registry keyed by name (as in CVXPY).

The problems
------------
:class:`QP`:  min 1/2 z'Hz + f'z  s.t.  lo <= A z <= hi,  lb <= z <= ub  (bounds optional);
:class:`LP`:  min f'z            s.t.  lo <= A z <= hi,  lb <= z <= ub.

A bound at or beyond +-:data:`INF` (1e30, DAQP's and OSQP's infinity) or +-inf means none; a row
with lo = hi is an equality.  H and A may be dense arrays or scipy sparse matrices.

The adapters
------------
``make_solver(problem, name, options)`` builds the solver once; :meth:`Solver.update` changes
the data that parametric problems change (H, f and the bounds; A is fixed), and
:meth:`Solver.solve` solves from the solver's previous state where it can (warm start).  Every
adapter returns a :class:`SolverResult` with the multipliers in one sign convention,

    H z + f + A' y + y_b = 0,   y_r > 0 when row r is at its upper end, < 0 at its lower end

(y_b likewise for the bounds), so that sensitivities (value gradients) do not depend on the
solver.

========== ========= =================================================================
name       package   notes
========== ========= =================================================================
"daqp"     daqp      dual active set, dense; the default, with the settings the library
                     has always used (QP: primal_tol 1e-9, iter_limit 5000; LP: the
                     proximal-point mode, eta_prox 1e-12, primal_tol 1e-10, from a cold
                     working set at every solve); keeps its working set between QP solves
"osqp"     osqp      ADMM, sparse; eps_abs = eps_rel = 1e-9, warm-started, at most
                     100000 iterations, not polished (OSQP 1.0 prints on stdout when it
                     polishes: osqp/osqp#785)
"piqp"     piqp      proximal interior point; DenseSolver for a dense H, SparseSolver for a
                     sparse one; eps_abs = eps_rel = 1e-9
"highs"    highspy   HiGHS: dual simplex for LPs (hot-started), active set for QPs;
                     primal and dual feasibility tolerances 1e-9
"clarabel" clarabel  interior point (conic), sparse; tolerances 1e-9, no presolve (so that
                     data updates are allowed)
========== ========= =================================================================

``options`` are the solver's own settings by its own names (they override the defaults
above); every adapter runs single-threaded unless told otherwise.
"""

from __future__ import annotations

import importlib
import importlib.util
from abc import ABC, abstractmethod
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any, ClassVar, Literal

import numpy as np
import scipy.sparse as sp
from numpy.typing import ArrayLike

from .._validation import Array
from ..errors import InputError, SolverFailure

#: Bounds at or beyond +-INF mean "no bound" (DAQP's and OSQP's infinity).
INF = 1e30

Status = Literal["optimal", "infeasible", "failed"]
OPTIMAL: Status = "optimal"
INFEASIBLE: Status = "infeasible"
FAILED: Status = "failed"

Matrix = Any      # a 2-D array or a scipy sparse matrix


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
            raise ValueError("give both bounds lb and ub, or neither")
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
            raise ValueError("an LP has no Hessian to update")
        if (lb is not None or ub is not None) and not self.has_bounds:
            raise ValueError("the problem was set up without bounds")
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
def _infinite(v: Array) -> Array:
    """``v`` with every entry at or beyond +-INF replaced by +-inf."""
    return np.where(np.abs(v) >= INF, np.copysign(np.inf, v), v)


class _Triu:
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


# ---- DAQP ----------------------------------------------------------------------------------
_DAQP_FLAGS = {1: "optimal", 2: "optimal (soft constraints relaxed)", -1: "infeasible",
               -2: "cycling detected", -3: "unbounded", -4: "iteration limit reached",
               -5: "nonconvex problem", -6: "initial working set overdetermined"}


class DAQPSolver(Solver):
    """DAQP (dense dual active set).  An LP is solved in its proximal-point mode (H = 0) from a
    cold working set each time: warm-started proximal-point LPs stop up to ~1e-8 off the
    optimum, cold ones within ~1e-10 (about 5 us dearer).  The bounds go first in DAQP's
    constraint vector.  Ends with lo > hi are reported infeasible without calling DAQP (which
    takes them and may answer "optimal")."""

    name, package, label = "daqp", "daqp", "DAQP"
    stationary = True             # x is computed from the multipliers of its working set
    _CROSSED = "a lower end lies above its upper end"

    def defaults(self) -> dict[str, Any]:
        if self.is_lp:
            return {"eta_prox": 1e-12, "primal_tol": 1e-10}
        return {"primal_tol": 1e-9, "iter_limit": 5000}

    @property
    def description(self) -> str:
        return "DAQP (LP, proximal point)" if self.is_lp else "DAQP"

    def _build(self) -> None:
        self._nb = self.n if self.has_bounds else 0
        self._bu = np.concatenate([self.ub, self.hi]) if self.has_bounds else self.hi.copy()
        self._bl = np.concatenate([self.lb, self.lo]) if self.has_bounds else self.lo.copy()
        self._cold = np.zeros(self._bu.size, dtype=np.int32)
        self._model = self._mod.Model()
        known = set(self._model.settings)
        for key in self.options:
            if key not in known:
                raise self._option_error(key)
        self._fresh = False
        if self._crossed():          # DAQP would take them (and may return "optimal")
            self._model, self._why = None, self._CROSSED
            return
        flag, _ = self._model.setup(self._dense_H(), self.f, self._dense_A(), self._bu,
                                    self._bl, self._cold)
        if flag == -1:               # DAQP's presolve found the constraints inconsistent
            self._model, self._why = None, _DAQP_FLAGS[-1] + " (found at set-up)"
            return
        if flag < 0:
            raise SolverFailure(f"DAQP setup failed (flag {flag}: "
                                f"{_DAQP_FLAGS.get(flag, 'unknown')})")
        self._model.settings = dict(self.options)

    def _apply(self, changed: set[str]) -> None:
        if self._model is None:
            self._build()
            return
        kw: dict[str, Any] = {}
        if "H" in changed:
            kw["H"] = self._dense_H()
        if "f" in changed:
            kw["f"] = self.f
        if changed & {"lo", "hi", "lb", "ub"}:
            if self.has_bounds:
                nb = self._nb
                self._bu[:nb], self._bl[:nb] = self.ub, self.lb
                self._bu[nb:], self._bl[nb:] = self.hi, self.lo
            else:
                self._bu, self._bl = self.hi, self.lo
            if np.count_nonzero(self._bl > self._bu):  # (np.any is slower here)
                self._model, self._why = None, self._CROSSED     # set up again when consistent
                return
            kw["bupper"], kw["blower"] = self._bu, self._bl
        if self.is_lp:
            kw["sense"] = self._cold
            self._fresh = True
        if kw:
            self._model.update(**kw)

    def resolve(self, f: Array, lo: Array, hi: Array, H: Array | None = None) -> SolverResult:
        """A QP without bounds goes straight to DAQP's ``Model.update`` and ``Model.solve``:
        the arrays are DAQP's (kept, not copied), nothing is checked per solve."""
        model = self._model
        if model is None or self.is_lp or self.has_bounds:
            return super().resolve(f, lo, hi, H)
        self.f, self.lo, self.hi = f, lo, hi
        self._bu, self._bl = hi, lo
        if H is None:
            model.update(f=f, bupper=hi, blower=lo)
        else:
            self.H = H
            model.update(H=H, f=f, bupper=hi, blower=lo)
        x, fval, flag, info = model.solve()
        return SolverResult(x, fval, OPTIMAL if flag > 0 else INFEASIBLE if flag == -1 else FAILED,
                            flag, _DAQP_FLAGS.get(flag, "unknown exit flag"), self.label,
                            info["lam"], None)

    def solve(self) -> SolverResult:
        if self._model is None:
            return self._unsolved(-1, self._why)
        if self.is_lp and not self._fresh:
            self._model.update(sense=self._cold)
        self._fresh = False
        x, fval, flag, info = self._model.solve()
        status = OPTIMAL if flag > 0 else INFEASIBLE if flag == -1 else FAILED
        lam = np.asarray(info["lam"], float)
        nb = self._nb
        return self._result(x, fval, status, flag, _DAQP_FLAGS.get(flag, "unknown exit flag"),
                            lam[nb:nb + self.m], lam[:nb])


# ---- OSQP ----------------------------------------------------------------------------------
class OSQPSolver(Solver):
    """OSQP (ADMM).  Bounds become identity rows (for the variables with a finite bound).  A
    change of which bounds are finite, or of a sparse H's pattern, sets the problem up again;
    so does a warm-started solve that fails (the step size rho adapted to the previous data
    can stall ADMM on the new data), which is then repeated once from scratch.  Ends with
    lo > hi, which OSQP refuses, are reported infeasible without calling it."""

    name, package, label = "osqp", "osqp", "OSQP"

    def defaults(self) -> dict[str, Any]:
        # no polishing by default: OSQP 1.0 prints "Polishing not needed ..." to stdout on
        # every solve without an active set, whatever `verbose` says (osqp/osqp#785), which
        # would corrupt `apmpc run --json -`; polishing = true in solver_options turns it on
        return {"eps_abs": 1e-9, "eps_rel": 1e-9, "polishing": False, "warm_starting": True,
                "max_iter": 100_000, "verbose": False}

    def _bounded(self) -> Array:
        return (np.abs(self.lb) < INF) | (np.abs(self.ub) < INF)

    def _ends(self) -> tuple[Array, Array]:
        k = self._mask
        return (np.concatenate([self.lo, self.lb[k]]), np.concatenate([self.hi, self.ub[k]]))

    def _build(self) -> None:
        self._solver = None
        self._warm = False
        self._mask = self._bounded()
        known = {k for k in dir(self._mod.OSQP().ext.OSQPSettings()) if not k.startswith("_")}
        for key in self.options:
            if key not in known:
                raise self._option_error(key)
        if self._crossed():
            return                                  # set up once the ends are consistent
        lo, hi = self._ends()
        self._triu = _Triu(self.H, self.n)
        A = sp.csc_matrix(self.A)
        if self._mask.any():
            A = sp.vstack([A, sp.identity(self.n, format="csc")[self._mask]], format="csc")
        self._solver = self._mod.OSQP()
        try:
            self._solver.setup(self._triu.matrix, self.f, A, lo, hi, **self.options)
        except ValueError as exc:
            raise SolverFailure(f"OSQP setup failed: {exc}") from exc

    def _apply(self, changed: set[str]) -> None:
        if self._solver is None or (changed & {"lb", "ub"}
                                    and not np.array_equal(self._bounded(), self._mask)):
            self._build()
            return
        kw: dict[str, Any] = {}
        if "H" in changed:
            kw["Px"] = self._triu.values(self.H)
            if kw["Px"] is None:
                self._build()
                return
        if "f" in changed:
            kw["q"] = self.f
        if changed & {"lo", "hi", "lb", "ub"}:
            if self._crossed():
                self._solver = None                 # set up again when consistent
                return
            kw["l"], kw["u"] = self._ends()
        self._solver.update(**kw)

    def solve(self) -> SolverResult:
        if self._solver is None:
            return self._unsolved("lo > hi", "a lower end lies above its upper end")
        out = self._solver.solve(raise_error=False)
        S = self._mod.SolverStatus
        if self._warm and out.info.status_val not in (S.OSQP_SOLVED, S.OSQP_PRIMAL_INFEASIBLE):
            self._build()
            out = self._solver.solve(raise_error=False)
        self._warm = True
        code = int(out.info.status_val)
        status = (OPTIMAL if code == S.OSQP_SOLVED else
                  INFEASIBLE if code in (S.OSQP_PRIMAL_INFEASIBLE,
                                         S.OSQP_PRIMAL_INFEASIBLE_INACCURATE) else FAILED)
        y = np.asarray(out.y, float)
        yb = np.zeros(self.n)
        yb[self._mask] = y[self.m:]
        return self._result(out.x, out.info.obj_val, status, code, str(out.info.status),
                            y[:self.m], yb)


# ---- PIQP ----------------------------------------------------------------------------------
class PIQPSolver(Solver):
    """PIQP (proximal interior point): :class:`piqp.DenseSolver` for a dense H (and A),
    :class:`piqp.SparseSolver` for a sparse one.  Rows with lo = hi go to PIQP's equalities
    A z = b, the others to h_l <= G z <= h_u, the bounds to x_l <= z <= x_u; a change of which
    rows are equalities sets the problem up again."""

    name, package, label = "piqp", "piqp", "PIQP"

    def defaults(self) -> dict[str, Any]:
        return {"eps_abs": 1e-9, "eps_rel": 1e-9, "verbose": False}

    def _eq(self) -> Array:
        return (self.lo == self.hi) & (np.abs(self.hi) < INF)

    def _build(self) -> None:
        self._sparse = sp.issparse(self.A if self.H is None else self.H)
        self._eq_mask = eq = self._eq()
        self._solver = (self._mod.SparseSolver if self._sparse else self._mod.DenseSolver)()
        for key, value in self.options.items():
            if not hasattr(self._solver.settings, key):
                raise self._option_error(key)
            setattr(self._solver.settings, key, value)
        if self._sparse:
            self._triu = _Triu(self.H, self.n)
            A = sp.csc_matrix(self.A)
            E, G = A[eq], A[~eq]
            P = self._triu.matrix
        else:
            A = self._dense_A()
            E, G = np.asfortranarray(A[eq]), np.asfortranarray(A[~eq])
            P = np.asfortranarray(self._dense_H())
        kw: dict[str, Any] = {}
        if eq.any():
            kw.update(A=E, b=self.hi[eq])
        if (~eq).any():
            kw.update(G=G, h_l=_infinite(self.lo[~eq]), h_u=_infinite(self.hi[~eq]))
        if self.has_bounds:
            kw.update(x_l=_infinite(self.lb), x_u=_infinite(self.ub))
        self._solver.setup(P, self.f, **kw)

    def _apply(self, changed: set[str]) -> None:
        eq = self._eq_mask
        if changed & {"lo", "hi"} and not np.array_equal(self._eq(), eq):
            self._build()
            return
        kw: dict[str, Any] = {}
        if "H" in changed:
            if self._sparse:
                values = self._triu.values(self.H)
                if values is None:
                    self._build()
                    return
                P = self._triu.matrix.copy()
                P.data = values
                kw["P"] = P
            else:
                kw["P"] = np.asfortranarray(self._dense_H())
        if "f" in changed:
            kw["c"] = self.f
        if changed & {"lo", "hi"}:
            if eq.any():
                kw["b"] = self.hi[eq]
            if (~eq).any():
                kw.update(h_l=_infinite(self.lo[~eq]), h_u=_infinite(self.hi[~eq]))
        if changed & {"lb", "ub"}:
            kw.update(x_l=_infinite(self.lb), x_u=_infinite(self.ub))
        self._solver.update(**kw)

    def solve(self) -> SolverResult:
        code = self._solver.solve()
        mod = self._mod
        status = (OPTIMAL if code == mod.PIQP_SOLVED else
                  INFEASIBLE if code == mod.PIQP_PRIMAL_INFEASIBLE else FAILED)
        r = self._solver.result
        eq = self._eq_mask
        y = np.zeros(self.m)
        if eq.any():
            y[eq] = np.asarray(r.y, float)
        if (~eq).any():
            y[~eq] = np.asarray(r.z_u, float) - np.asarray(r.z_l, float)
        yb = np.asarray(r.z_bu, float) - np.asarray(r.z_bl, float) if self.has_bounds else None
        return self._result(r.x, r.info.primal_obj, status, int(code), code.name, y, yb)


# ---- HiGHS ---------------------------------------------------------------------------------
class HiGHSSolver(Solver):
    """HiGHS through highspy: the dual simplex for an LP (hot-started from the last basis),
    the active-set QP solver for a QP (H as its lower triangle).

    HiGHS's QP solver can fail on free columns (on Problem 3.1 it stops with "Solve error"
    after thousands of iterations), so in a QP every missing column bound is replaced by
    +-:attr:`FREE_BOUND`; a solution that reaches one of these artificial bounds is reported
    as failed, never as optimal."""

    name, package, label = "highs", "highspy", "HiGHS"
    #: The artificial column bound of a QP's free columns.
    FREE_BOUND: ClassVar[float] = 1e6

    def defaults(self) -> dict[str, Any]:
        return {"output_flag": False, "threads": 1, "primal_feasibility_tolerance": 1e-9,
                "dual_feasibility_tolerance": 1e-9}

    def _build(self) -> None:
        mod = self._mod
        h = mod.Highs()
        for key, value in self.options.items():
            if h.setOptionValue(key, value) != mod.HighsStatus.kOk:
                raise self._option_error(key)
        n, m = self.n, self.m
        lp = mod.HighsLp()
        lp.num_col_, lp.num_row_ = n, m
        lp.col_cost_ = self.f
        lp.col_lower_, lp.col_upper_ = self._col_bounds()
        lp.row_lower_, lp.row_upper_ = _infinite(self.lo), _infinite(self.hi)
        A = sp.csc_matrix(self.A)
        lp.a_matrix_.format_ = mod.MatrixFormat.kColwise
        lp.a_matrix_.start_ = A.indptr
        lp.a_matrix_.index_ = A.indices
        lp.a_matrix_.value_ = A.data
        lp.a_matrix_.num_col_, lp.a_matrix_.num_row_ = n, m
        model = mod.HighsModel()
        model.lp_ = lp
        if self.H is not None:
            L = sp.tril(sp.csc_matrix(self.H), format="csc")
            model.hessian_.dim_ = n
            model.hessian_.format_ = mod.HessianFormat.kTriangular
            model.hessian_.start_ = L.indptr
            model.hessian_.index_ = L.indices
            model.hessian_.value_ = L.data
        # kWarning: HiGHS may drop round-off-sized entries of H
        if h.passModel(model) not in (mod.HighsStatus.kOk, mod.HighsStatus.kWarning):
            raise SolverFailure("HiGHS refused the problem")
        self._h = h
        self._cols = np.arange(n, dtype=np.int32)
        self._rows = np.arange(m, dtype=np.int32)

    def _apply(self, changed: set[str]) -> None:
        h, mod = self._h, self._mod
        if "H" in changed:
            L = sp.tril(sp.csc_matrix(self.H), format="csc")
            h.passHessian(self.n, L.nnz, mod.HessianFormat.kTriangular, L.indptr, L.indices,
                          L.data)
        if "f" in changed:
            h.changeColsCost(self.n, self._cols, self.f)
        if changed & {"lo", "hi"} and self.m:
            h.changeRowsBounds(self.m, self._rows, _infinite(self.lo), _infinite(self.hi))
        if changed & {"lb", "ub"}:
            h.changeColsBounds(self.n, self._cols, *self._col_bounds())

    def _col_bounds(self) -> tuple[Array, Array]:
        lb, ub = _infinite(self.lb), _infinite(self.ub)
        if self.H is None:
            self._free = np.zeros(self.n, bool), np.zeros(self.n, bool)
            return lb, ub
        self._free = np.isinf(lb), np.isinf(ub)
        return (np.where(self._free[0], -self.FREE_BOUND, lb),
                np.where(self._free[1], self.FREE_BOUND, ub))

    def solve(self) -> SolverResult:
        h, mod = self._h, self._mod
        h.run()
        st = h.getModelStatus()
        status = (OPTIMAL if st == mod.HighsModelStatus.kOptimal else
                  INFEASIBLE if st == mod.HighsModelStatus.kInfeasible else FAILED)
        sol = h.getSolution()
        x = np.asarray(sol.col_value, float)
        if x.size != self.n:
            x = np.full(self.n, np.nan)
        # HiGHS: H z + f = A' row_dual + col_dual
        y = -np.asarray(sol.row_dual, float) if sol.dual_valid else np.zeros(self.m)
        yb = -np.asarray(sol.col_dual, float) if sol.dual_valid else np.zeros(self.n)
        message = h.modelStatusToString(st)
        edge = self.FREE_BOUND * (1 - 1e-9)
        if status == OPTIMAL and (np.any(x[self._free[0]] <= -edge)
                                  or np.any(x[self._free[1]] >= edge)):
            status = FAILED
            message = f"the artificial column bound |z| <= {self.FREE_BOUND:g} is active"
        return self._result(x, h.getInfo().objective_function_value, status, int(st), message,
                            y, yb)


# ---- Clarabel ------------------------------------------------------------------------------
class ClarabelSolver(Solver):
    """Clarabel (conic interior point): rows with lo = hi in the zero cone, every finite end
    of a row or a bound as a row of the nonnegative cone; a change of which ends are finite
    (or equal), or of a sparse H's pattern, sets the problem up again."""

    name, package, label = "clarabel", "clarabel", "Clarabel"

    def defaults(self) -> dict[str, Any]:
        return {"verbose": False, "tol_gap_abs": 1e-9, "tol_gap_rel": 1e-9, "tol_feas": 1e-9,
                "presolve_enable": False, "direct_solve_method": "qdldl", "max_threads": 1}

    def _ends(self) -> tuple[Array, Array]:
        """(lower, upper) ends of [rows; bounds] (rows only without bounds)."""
        if not self.has_bounds:
            return self.lo, self.hi
        return np.concatenate([self.lo, self.lb]), np.concatenate([self.hi, self.ub])

    def _structure(self) -> tuple[Array, Array, Array]:
        """(equality rows, finite upper ends, finite lower ends) over [rows; bounds]."""
        lo, hi = self._ends()
        eq = (lo == hi) & (np.abs(hi) < INF)
        eq[self.m:] = False
        return eq, (hi < INF) & ~eq, (lo > -INF) & ~eq

    def _b(self) -> Array:
        lo, hi = self._ends()
        eq, up, dn = self._mask
        return np.concatenate([hi[eq], hi[up], -lo[dn]])

    def _build(self) -> None:
        mod = self._mod
        settings = mod.DefaultSettings()
        for key, value in self.options.items():
            if not hasattr(settings, key):
                raise self._option_error(key)
            setattr(settings, key, value)
        self._triu = _Triu(self.H, self.n)
        self._mask = eq, up, dn = self._structure()
        R = sp.vstack([sp.csc_matrix(self.A), sp.identity(self.n, format="csc")],
                      format="csr") if self.has_bounds else sp.csr_matrix(self.A)
        A = sp.vstack([R[eq], R[up], -R[dn]], format="csc")
        cones = []
        if eq.any():
            cones.append(mod.ZeroConeT(int(eq.sum())))
        if up.any() or dn.any():
            cones.append(mod.NonnegativeConeT(int(up.sum() + dn.sum())))
        self._solver = mod.DefaultSolver(self._triu.matrix, self.f, A, self._b(), cones,
                                         settings)

    def _apply(self, changed: set[str]) -> None:
        new = self._structure()
        if changed & {"lo", "hi", "lb", "ub"} and not all(
                np.array_equal(a, b) for a, b in zip(new, self._mask, strict=True)):
            self._build()
            return
        kw: dict[str, Any] = {}
        if "H" in changed:
            values = self._triu.values(self.H)
            if values is None:
                self._build()
                return
            kw["P"] = values
        if "f" in changed:
            kw["q"] = self.f
        if changed & {"lo", "hi", "lb", "ub"}:
            kw["b"] = self._b()
        self._solver.update(**kw)

    def solve(self) -> SolverResult:
        out = self._solver.solve()
        S = self._mod.SolverStatus
        status = (OPTIMAL if out.status == S.Solved else
                  INFEASIBLE if out.status in (S.PrimalInfeasible, S.AlmostPrimalInfeasible)
                  else FAILED)
        eq, up, dn = self._mask
        z = np.asarray(out.z, float)
        k_eq, k_up = int(eq.sum()), int(up.sum())
        y = np.zeros(eq.size)
        y[eq] = z[:k_eq]
        y[up] += z[k_eq:k_eq + k_up]
        y[dn] -= z[k_eq + k_up:]
        return self._result(out.x, out.obj_val, status, str(out.status), str(out.status),
                            y[:self.m], y[self.m:])


# ---- the registry --------------------------------------------------------------------------
SOLVERS: dict[str, type[Solver]] = {
    cls.name: cls for cls in (DAQPSolver, OSQPSolver, PIQPSolver, HiGHSSolver, ClarabelSolver)}

DEFAULT_SOLVER = "daqp"


def available_solvers() -> list[str]:
    """The names of the registered solvers whose package is installed."""
    return [name for name, cls in SOLVERS.items()
            if importlib.util.find_spec(cls.package) is not None]


def solver_class(name: str) -> type[Solver]:
    """The adapter registered as ``name``.

    Raises
    ------
    InputError
        When ``name`` is not registered or its package is not installed (key ``solver``); the
        message names the installed choices.
    """
    cls = SOLVERS.get(name) if isinstance(name, str) else None
    if cls is None:
        raise InputError(f"unknown solver {name!r}; the installed solvers are "
                         f"{_installed_choices()}", key="solver")
    try:
        importlib.import_module(cls.package)
    except ImportError:
        raise InputError(f"solver {name!r} needs the package {cls.package!r}, which is not "
                         f"installed; the installed solvers are {_installed_choices()}",
                         key="solver") from None
    return cls


def _installed_choices() -> str:
    """The installed solvers, quoted, for a message (looked up only then: finding the
    packages' specs takes about 3 ms, more than a DAQP set-up of Problem 3.1)."""
    return ", ".join(f'"{s}"' for s in available_solvers())


def make_solver(problem: QP | LP, name: str = DEFAULT_SOLVER,
                options: Mapping[str, Any] | None = None) -> Solver:
    """Set ``problem`` up in the solver registered as ``name``.

    Parameters
    ----------
    problem : QP or LP
    name : str
        A key of :data:`SOLVERS` ("daqp", the default, "osqp", "piqp", "highs", "clarabel").
    options : mapping, optional
        The solver's own settings.

    Returns
    -------
    Solver

    Raises
    ------
    InputError
        For an unknown or uninstalled solver (key ``solver``) or an unknown option (key
        ``solver_options``).
    SolverFailure
        If the solver refuses the problem.
    """
    return solver_class(name)(problem, options)
