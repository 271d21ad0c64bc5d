"""The built-in QP/LP backends: one small adapter (:class:`apmpc.numerics.qp.Solver`) per
solver, registered by :mod:`apmpc.numerics.solvers` (as CVXPY keys its solvers by name).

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

Options are the solver's own settings by its own names (they override the defaults above);
every adapter runs single-threaded unless told otherwise.
"""

from __future__ import annotations

from typing import Any, ClassVar

import numpy as np
import scipy.sparse as sp

from .._validation import Array
from ..errors import SolverFailure
from .qp import (
    FAILED,
    INF,
    INFEASIBLE,
    OPTIMAL,
    Mask,
    Solver,
    SolverResult,
    UpperTriangle,
    infinite_ends,
)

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
        return f"{self.label} (LP, proximal point)" if self.is_lp else self.label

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

    def _bounded(self) -> Mask:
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
        self._triu = UpperTriangle(self.H, self.n)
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

    def _eq(self) -> Mask:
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
            self._triu = UpperTriangle(self.H, self.n)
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
            kw.update(G=G, h_l=infinite_ends(self.lo[~eq]), h_u=infinite_ends(self.hi[~eq]))
        if self.has_bounds:
            kw.update(x_l=infinite_ends(self.lb), x_u=infinite_ends(self.ub))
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
                kw.update(h_l=infinite_ends(self.lo[~eq]), h_u=infinite_ends(self.hi[~eq]))
        if changed & {"lb", "ub"}:
            kw.update(x_l=infinite_ends(self.lb), x_u=infinite_ends(self.ub))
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
        lp.row_lower_, lp.row_upper_ = infinite_ends(self.lo), infinite_ends(self.hi)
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
            h.changeRowsBounds(self.m, self._rows, infinite_ends(self.lo), infinite_ends(self.hi))
        if changed & {"lb", "ub"}:
            h.changeColsBounds(self.n, self._cols, *self._col_bounds())

    def _col_bounds(self) -> tuple[Array, Array]:
        lb, ub = infinite_ends(self.lb), infinite_ends(self.ub)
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

    def _structure(self) -> tuple[Mask, Mask, Mask]:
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
        self._triu = UpperTriangle(self.H, self.n)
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


