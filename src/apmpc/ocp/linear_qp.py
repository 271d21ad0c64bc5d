"""Problem 3.1: the sampled-data OCP of an LTI plant under sampling pattern i, as a condensed,
pre-stabilised QP solved through :mod:`apmpc.numerics.solvers` (DAQP by default), with the terminal
constraint x'P_f x <= epsilon handled exactly.

Pattern i (eq. (3.3)) holds the first input for i*delta and every later one for delta:
N_i = N_p - i + 1 inputs u_0..u_{N_i-1} on the steps tau_0 = i delta, tau_j = delta.  With
(A_tau, B_tau, Gamma(tau)) of :mod:`apmpc.numerics.discretization` the cost of Section 3.1 is

    J_i(x, u) = sum_j [x_j; u_j]' Gamma(tau_j) [x_j; u_j] + x_N' P_f x_N,

subject to (3.5)-(3.6) x_{j+1} = A_{tau_j} x_j + B_{tau_j} u_j, u_j in U (3.8), x_j in X for
j >= 1 (3.7) and x_N' P_f x_N <= epsilon (3.9).

**Conditioning.**  The inputs are written u_j = K x_j + v_j with the terminal gain K (for the
delta steps; the first hold of a pattern i > 1 keeps u_0 = v_0, since K is designed for
delta), so the condensed prediction x_j = Phi_j x_0 + S_j v is built with the stable closed
loop A_delta + B_delta K instead of powers of A_delta (for Example 3.2, A_delta^100 has entries
near 1e6).  The QP is parametric in x_0 only through its linear term and constraint bounds, so it is
set up once per pattern and warm-started where the solver can be (DAQP keeps its working set
between solves).  Everything is checked and formed when the QP is built: per solve, x_0
enters through one product into buffers (the scaled linear term, both ends of the rows,
Phi_N x_0), which go straight to the solver's update and solve
(:meth:`~apmpc.numerics.solvers.Solver.resolve`), and J_i* is evaluated from the solution
and its multipliers.

**Soft state rows.**  The state constraints named in ``Constraints.soft_rows`` are relaxed
to H_s x_j <= h_s + s_j with slacks s_j >= 0 (j = 1..N), which follow the inputs in the
decision vector, and J_i gains the exact penalty sum c1 s + (c2 / 2) s^2
(:attr:`~apmpc.models.constraints.Constraints.soft_penalty_coefficients`).  The problem is then
feasible from any x_0 for which the input constraints and (3.9) can be met, and equals the hard
one wherever that is feasible and soft_weight exceeds the soft rows' multipliers.  Input
constraints and (3.9) stay hard: the terminal set lies in X, so the penalty vanishes there.

**Terminal constraint.**  The QP is first solved without (3.9).  If the optimum satisfies it,
it is optimal for Problem 3.1.  Otherwise (3.9) is active at the optimum, with a multiplier
mu > 0 for which v*(mu) = argmin J + mu (x_N'P_f x_N - epsilon) over the linear constraints
gives x_N'P_f x_N = epsilon exactly (KKT conditions of the convex QCQP); mu is found by a
bracketing root search on the decreasing map mu -> x_N(mu)' P_f x_N(mu).
"""

from __future__ import annotations

import copy
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from functools import cached_property
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from .._validation import Array
from ..errors import InfeasibleProblem, InputError, SolverFailure
from ..models.constraints import Constraints
from ..numerics.discretization import SampledData
from ..numerics.solvers import (
    DEFAULT_SOLVER,
    INFEASIBLE,
    OPTIMAL,
    QP,
    Solver,
    SolverResult,
    backend,
    make_solver,
)
from ..numerics.terminal import TerminalIngredients

_TERMINAL_RTOL = 1e-9


@dataclass
class QPSolution:
    """Optimum of Problem 3.1 for one pattern.

    Attributes
    ----------
    cost : float
        J_i*(x_0) (with soft state rows: of the relaxed problem, penalty included).
    terminal_value : float
        x_N' P_f x_N.
    terminal_active : bool
        Whether (3.9) is active (solved with its multiplier).
    multiplier : float
        The multiplier mu of (3.9) (0 when inactive).
    qp_solves : int
        Number of QP solves used.
    x0 : ndarray
        The initial state.
    w : ndarray
        The solver's solution of the scaled QP (:attr:`v` = d w: the optimal decision vector,
        u_j = K x_j + v_j, then the slacks of the soft rows, :attr:`slacks`).
    duals : ndarray
        The solver's multipliers of the scaled rows (:attr:`lam`: those of the rows
        lo - D x0 <= A v <= hi - D x0).
    exact : bool
        False when ``cost`` is only the lower bound of ``cost_cap`` (see
        :meth:`SampledDataQP.solve`); u, x then belong to the relaxed problem.

    The first input ``u0`` (shape (m,): u_i*(t_k), the one that is transmitted) is computed
    when asked for, the whole predicted sequences on first access: ``u`` (shape (N_i, m):
    u_i*(t_k), u_i*(t_k + i delta), ...) and ``x`` (shape (N_i + 1, n): x_i*(t_k),
    x_i*(t_k + i delta), ..., x_i*(t_k + N_p delta)).
    """

    cost: float
    terminal_value: float
    terminal_active: bool
    multiplier: float
    qp_solves: int
    x0: Array
    w: Array
    duals: Array
    _qp: SampledDataQP
    exact: bool = True

    @property
    def v(self) -> Array:
        return self._qp._d * self.w

    @property
    def u0(self) -> Array:
        qp = self._qp
        return qp._Phi_u0 @ self.x0 + qp._S_u0 @ self.v

    @cached_property
    def lam(self) -> Array:
        """The multipliers lambda of the rows lo - D x0 <= A v <= hi - D x0."""
        return self._qp._r * self.duals

    def value_gradient(self) -> Array:
        """grad J_i*(x_0): F'v + 2 C x_0 + D'lambda (+ mu grad of x_N'P_f x_N when (3.9) is
        active), from the KKT conditions of the parametric QP.  J_i* is convex in x_0, so
        J_i*(y) >= J_i*(x_0) + grad' (y - x_0) for every feasible y."""
        qp = self._qp
        g = qp.F.T @ self.v + 2.0 * qp.C @ self.x0 + qp.D_con.T @ self.lam
        if self.multiplier > 0:
            xN = qp.Phi_N @ self.x0 + qp.S_N @ self.v
            g = g + 2.0 * self.multiplier * qp.Phi_N.T @ qp.P @ xN
        return g

    @cached_property
    def slacks(self) -> Array:
        """The slacks s_j of the soft state rows at x_1..x_N, shape (N_i, k) (k = 0 when no
        row is soft): s_j = max(0, H_s x_j - h_s) at the optimum."""
        qp = self._qp
        return self.v[qp.N * qp.m:].reshape(qp.N, -1)

    @cached_property
    def u(self) -> Array:
        qp = self._qp
        return (qp.Phi_u_flat @ self.x0 + qp.S_u_flat @ self.v).reshape(qp.N, qp.m)

    @cached_property
    def x(self) -> Array:
        qp = self._qp
        return (qp.Phi_x_flat @ self.x0 + qp.S_x_flat @ self.v).reshape(qp.N + 1, qp.n)


class SampledDataQP:
    """Problem 3.1 for one sampling pattern, set up once and re-used (parametric in x_0).

    Parameters
    ----------
    sampled : SampledData
        Discretisation cache of the plant and the stage cost (Q, R).
    P_f : array_like
        Terminal weight.
    K : array_like
        Pre-stabilising gain (the terminal gain of Assumption 3.1).
    delta : float
        Base interval delta = T_p / N_p.
    N_p : int
        Number of base intervals in the horizon.
    pattern : int
        i in {1, ..., N_p}: the first input is held for i * delta.
    constraints : Constraints, optional
        U and X (soft state rows are relaxed with slacks, see the module docstring).
    terminal_level : float or None
        epsilon of (3.9); None drops the terminal constraint.
    solver : str, optional
        The QP solver, a name of :data:`apmpc.numerics.solvers.QP_SOLVERS` (default "daqp").
    solver_options : mapping, optional
        Its own settings (see :mod:`apmpc.numerics.solvers`).

    Raises
    ------
    InputError
        For an unknown or uninstalled solver (key ``solver``) or option.
    """

    def __init__(self, sampled: SampledData, P_f: ArrayLike, K: ArrayLike, delta: float,
                 N_p: int, pattern: int = 1, constraints: Constraints | None = None,
                 terminal_level: float | None = None, solver: str = DEFAULT_SOLVER,
                 solver_options: Mapping[str, Any] | None = None):
        if not 1 <= pattern <= N_p:
            raise InputError(f"expected a pattern in 1..{N_p}, got {pattern}", key="pattern",
                             source="argument")
        self.pattern = pattern
        self.delta = delta
        self.N_p = N_p
        self.N = N_p - pattern + 1
        n, m = sampled.A.shape[0], sampled.B.shape[1]
        self.n, self.m = n, m
        self.P = np.asarray(P_f, float)
        self.K = np.atleast_2d(np.asarray(K, float))
        self.terminal_level = None if terminal_level is None else float(terminal_level)
        self.taus = np.array([pattern * delta] + [delta] * (self.N - 1))
        self.solver = solver
        self.solver_options = dict(solver_options or {})
        self._build(sampled, constraints)
        self._new_session_state()
        self._model: Solver | None = self._new_solver(self._H_scaled)

    def session(self) -> SampledDataQP:
        """This QP for another plant session: the same data (every matrix of :meth:`_build`,
        the same arrays), buffers and solver workspaces of its own.  Its solver is set up from
        the shared scaled matrices at its first solve (a DAQP set-up factorises H, about 1.6 ms
        for 100 variables and 400 rows; DAQP's Python API cannot share one set-up between two
        workspaces), so it answers as a QP built anew would, bit for bit."""
        new = copy.copy(self)
        new._new_session_state()
        return new

    def _new_session_state(self) -> None:
        """What solves write: the buffers of :meth:`_scaled_data`, the solvers (the first set
        up at the first solve) and the terminal multiplier's warm start."""
        nv, rows = self._H_scaled.shape[0], self.lo.size
        y, ends = np.empty(self._G.shape[0]), np.empty(2 * rows)
        self._y, self._ends = y, ends
        self._views = (y[:nv], y[nv:nv + 2 * rows], ends[:rows], ends[rows:],
                       y[nv + 2 * rows:])
        self._model = None
        self._penalised: Solver | None = None
        self._reach: Solver | None = None
        self._mu_hint = 0.0

    # ---- construction ----------------------------------------------------------------------
    def _build(self, sd: SampledData, constraints: Constraints | None) -> None:
        n, m, N, K = self.n, self.m, self.N, self.K
        nv = N * m
        Phi = np.eye(n)                 # x_j = Phi x0 + S v
        S = np.zeros((n, nv))
        H = np.zeros((nv, nv))
        F = np.zeros((nv, n))
        C = np.zeros((n, n))
        Phi_x = [Phi]
        S_x = [S]
        Phi_u, S_u = [], []
        for j, tau in enumerate(self.taus):
            A, B, G = sd(tau)
            E = np.zeros((m, nv))
            E[:, j * m:(j + 1) * m] = np.eye(m)
            # the long first hold (i delta) is not pre-stabilised: K is designed for delta, and
            # A_{i delta} + B_{i delta} K can be far more unstable than A_{i delta} itself
            Kj = K if j > 0 or self.pattern == 1 else np.zeros_like(K)
            Pu, Su = Kj @ Phi, Kj @ S + E
            Pz, Sz = np.vstack([Phi, Pu]), np.vstack([S, Su])
            H += Sz.T @ G @ Sz
            F += Sz.T @ G @ Pz
            C += Pz.T @ G @ Pz
            Phi_u.append(Pu)
            S_u.append(Su)
            Acl = A + B @ Kj
            Phi, S = Acl @ Phi, Acl @ S + B @ E
            Phi_x.append(Phi)
            S_x.append(S)
        H += S.T @ self.P @ S
        F += S.T @ self.P @ Phi
        C += Phi.T @ self.P @ Phi
        # soft state rows H_s x_j <= h_s + s_j (j = 1..N): the slacks s follow the inputs in
        # the decision vector, with the penalty c1 s + (c2 / 2) s^2 of each slack
        Hs, hs = (constraints.soft_state_polytope() if constraints is not None
                  else (np.zeros((0, n)), np.zeros(0)))
        k = hs.size
        ns = N * k
        self.num_slacks = ns
        c1, c2 = (constraints.soft_penalty_coefficients if ns and constraints is not None
                  else (0.0, 0.0))
        pad = np.zeros((nv + ns, nv + ns))
        pad[:nv, :nv] = H + H.T                 # J = 1/2 v'Hv + x0'F'v... with H, F doubled
        pad[nv:, nv:] = c2 * np.eye(ns)
        self.H = pad
        self.F = np.vstack([2.0 * F, np.zeros((ns, n))])
        self.f0 = np.concatenate([np.zeros(nv), np.full(ns, c1)])
        self.C = 0.5 * (C + C.T)

        def with_slacks(blocks: list[Array]) -> Array:
            return np.concatenate([np.array(blocks),
                                   np.zeros((len(blocks), blocks[0].shape[0], ns))], axis=2)

        self.Phi_x = np.array(Phi_x)            # (N+1, n, n)
        self.S_x = with_slacks(S_x)             # (N+1, n, nv + ns)
        self.Phi_u = np.array(Phi_u)            # (N, m, n)
        self.S_u = with_slacks(S_u)             # (N, m, nv + ns)
        nv += ns
        self.Phi_x_flat = self.Phi_x.reshape(-1, n)
        self.S_x_flat = self.S_x.reshape(-1, nv)
        self.Phi_u_flat = self.Phi_u.reshape(-1, n)
        self._Phi_u0, self._S_u0 = self.Phi_u[0], self.S_u[0]
        self.S_u_flat = self.S_u.reshape(-1, nv)
        # linear constraints  lo - D x0 <= A v <= hi - D x0
        rows_A, rows_D, lo, hi = [], [], [], []
        if constraints is not None:
            Cu, ulo, uhi = constraints.input_rows()
            if Cu.size:
                for j in range(N):
                    rows_A.append(Cu @ self.S_u[j])
                    rows_D.append(Cu @ self.Phi_u[j])
                    lo.append(ulo)
                    hi.append(uhi)
            Cx, xlo, xhi = constraints.hard_state_rows()
            if Cx.size:
                for j in range(1, N + 1):
                    rows_A.append(Cx @ self.S_x[j])
                    rows_D.append(Cx @ self.Phi_x[j])
                    lo.append(xlo)
                    hi.append(xhi)
            if ns:
                for j in range(1, N + 1):
                    E = np.zeros((k, nv))
                    E[:, nv - ns + (j - 1) * k:nv - ns + j * k] = -np.eye(k)
                    rows_A.append(Hs @ self.S_x[j] + E)
                    rows_D.append(Hs @ self.Phi_x[j])
                    lo.append(np.full(k, -np.inf))
                    hi.append(hs)
                rows_A.append(np.hstack([np.zeros((ns, nv - ns)), np.eye(ns)]))   # s >= 0
                rows_D.append(np.zeros((ns, n)))
                lo.append(np.zeros(ns))
                hi.append(np.full(ns, np.inf))
        if rows_A:
            self.A_con = np.vstack(rows_A)
            self.D_con = np.vstack(rows_D)
            self.lo = np.concatenate(lo)
            self.hi = np.concatenate(hi)
        else:   # DAQP needs at least one row: an inactive one
            self.A_con = np.zeros((1, nv))
            self.D_con = np.zeros((1, n))
            self.lo, self.hi = np.array([-1.0]), np.array([1.0])
        self.S_N = self.S_x[-1]
        self.Phi_N = self.Phi_x[-1]
        self.H_terminal = 2.0 * self.S_N.T @ self.P @ self.S_N
        self.F_terminal = 2.0 * self.S_N.T @ self.P @ self.Phi_N
        # Jacobi scaling: v = d * w with unit diagonal of the Hessian in w, constraint rows of
        # unit norm.  A long first hold of an unstable plant makes H's first column dominate
        # (cond(H) ~ 1e11 for Example 3.2 at i = 53); scaled, cond(H) is ~30.
        self._d = 1.0 / np.sqrt(np.diag(self.H))
        As = self.A_con * self._d[None, :]
        norms = np.linalg.norm(As, axis=1)
        self._r = np.where(norms > 0, 1.0 / np.where(norms > 0, norms, 1.0), 1.0)
        self._A_scaled = As * self._r[:, None]
        self._H_scaled = self.H * self._d[:, None] * self._d[None, :]
        self._Ht_scaled = self.H_terminal * self._d[:, None] * self._d[None, :]
        self._Ft_scaled = self.F_terminal * self._d[:, None]
        self._H_half = 0.5 * self._H_scaled
        self._lo_scaled, self._hi_scaled = self._r * self.lo, self._r * self.hi
        # what a solve computes from x0, as one product y = G x0 (formed once, into a buffer
        # with fixed views, :meth:`_new_session_state`): the scaled linear term d F x0, the
        # shifts -r D x0 of both ends and Phi_N x0
        D_scaled = self.D_con * self._r[:, None]
        self._G = np.vstack([self.F * self._d[:, None], -D_scaled, -D_scaled, self.Phi_N])
        self._S_N_scaled = self.S_N * self._d[None, :]      # x_N = this w + Phi_N x0
        self._ends0 = np.concatenate([self._lo_scaled, self._hi_scaled])
        self._f0_scaled = self._d * self.f0

    @property
    def solver_description(self) -> str:
        """The QP solver in use (for settings records)."""
        return self._main_solver().description

    def _main_solver(self) -> Solver:
        """The solver of the QP without (3.9), set up at its first use in a session."""
        if self._model is None:
            self._model = self._new_solver(self._H_scaled)
        return self._model

    def _new_solver(self, H_scaled: Array) -> Solver:
        """The (scaled) QP with Hessian ``H_scaled`` and the linear constraints, set up in the
        chosen solver (the one place that builds a solver)."""
        nv = H_scaled.shape[0]
        return make_solver(QP(H_scaled, np.zeros(nv), self._A_scaled, self._lo_scaled,
                              self._hi_scaled), self.solver, self.solver_options)

    @property
    def num_variables(self) -> int:
        """Decision variables of the condensed QP (the inputs, and the slacks of soft rows)."""
        return self.N * self.m + self.num_slacks

    @property
    def num_sparse_variables(self) -> int:
        """Decision variables of the same problem written with states (one state and one input
        per step, as counted in Table 3.3): N_i (n + m)."""
        return self.N * (self.n + self.m)

    # ---- solving ---------------------------------------------------------------------------
    def _scaled_data(self, x0: Array) -> tuple[Array, Array, Array]:
        """(f, lo, hi) of the scaled QP at x0, in this QP's buffers: d (F x0 + f0),
        r (lo - D x0) and r (hi - D x0); also fills Phi_N x0."""
        f, shifts, lo, hi = self._views[:4]
        np.matmul(self._G, x0, out=self._y)
        if self.num_slacks:
            f += self._f0_scaled
        np.add(self._ends0, shifts, out=self._ends)
        return f, lo, hi

    def _objective(self, w: Array, f: Array, lam: Array | None = None) -> float:
        """1/2 v'Hv + f'v = w'(1/2 H_s w + f_s) in the scaled variables (J_i without its
        constant x0'C x0).  With the multipliers ``lam`` of a stationary solver's solution of
        the QP with Hessian H_s, H_s w = -f_s - A_s'lam gives it as 1/2 (f_s'w - lam'A_s w)
        over the active rows, without reading H_s (the largest array of a pattern, so the
        costliest in a decision over M of them).  It is evaluated here in either case: a
        solver's own objective can be far less accurate (DAQP's, from its factorisation, is
        2e-8 off relative for Example 3.2 at i = 29, where J_i is 1e-5 of x0'C x0 and the
        two nearly cancel)."""
        if lam is None:
            return float(w @ (self._H_half @ w + f))
        active = np.flatnonzero(lam)
        rows = float(lam[active] @ (self._A_scaled[active] @ w)) if active.size else 0.0
        return 0.5 * (float(f @ w) - rows)

    def _solve(self, solver: Solver, f: Array, lo: Array, hi: Array,
               H: Array | None = None) -> SolverResult:
        """The scaled QP with linear term f, ends lo <= A w <= hi and, when given, Hessian H
        (v = d w; the one place that calls a solver): the solver's result when optimal.  The
        ends only move by D x0, so they never cross (checked by the solver at set-up)."""
        res = solver.resolve(f, lo, hi, H)
        if res.status == INFEASIBLE:
            raise InfeasibleProblem(f"Problem 3.1 (pattern {self.pattern}) has no solution at "
                                    "this state within the input and state constraints")
        if res.status != OPTIMAL:
            raise SolverFailure(f"{res.solver} failed with exit code {res.code} "
                                f"({res.message}; pattern {self.pattern})")
        return res

    def solve(self, x0: ArrayLike, cost_cap: float = np.inf) -> QPSolution:
        """Solve Problem 3.1 at x(t_k) = x0.

        Parameters
        ----------
        x0 : array_like
            The state x(t_k).
        cost_cap : float, optional
            When the optimum without the terminal constraint (3.9) violates it and its cost
            already exceeds ``cost_cap``, that cost is returned as a lower bound of J_i*
            (``exact`` False) instead of solving with (3.9) active.  Used by Algorithm 3.1,
            whose conditions (3.17)-(3.18) are upper bounds on J_i*.

        Raises
        ------
        InfeasibleProblem
            If the constraints, or the terminal constraint, cannot be met from x0.
        SolverFailure
            If the solver fails otherwise.
        """
        x0 = np.asarray(x0, float)
        f, lo, hi = self._scaled_data(x0)
        model = self._main_solver()
        res = self._solve(model, f, lo, hi)
        w, lam = res.x, res.duals
        solves, mu = 1, 0.0
        level = self.terminal_level
        xN = self._views[4] + self._S_N_scaled @ w
        q = float(xN @ self.P @ xN)
        active = bool(level is not None and q > level * (1 + _TERMINAL_RTOL))
        exact = True
        constant = float(x0 @ self.C @ x0)
        cost = self._objective(w, f, lam if model.stationary else None) + constant
        if active and cost > cost_cap:
            exact = False
        elif active and level is not None:
            w, lam, mu, solves_mu = self._terminal_active(x0, f, lo, hi, level, q, w, lam)
            solves += solves_mu
            xN = self.Phi_N @ x0 + self.S_N @ (self._d * w)
            q = float(xN @ self.P @ xN)
            cost = self._objective(w, f) + constant
        return QPSolution(cost, q, active, float(mu), solves, x0, w, lam, self, exact)

    def _terminal_active(self, x0: Array, f: Array, lo: Array, hi: Array, level: float,
                         q0: float, w0: Array, lam0: Array) -> tuple[Array, Array, float, int]:
        """Find mu > 0 with x_N(mu)' P_f x_N(mu) = level (see the module docstring); f, lo,
        hi are the scaled data of :meth:`_scaled_data`, w0 and lam0 the scaled solution and
        duals of the first solve; returns those at mu, mu and the solves.

        The root is searched on psi(mu) = 1/sqrt(q(mu)) - 1/sqrt(level), which is increasing
        and nearly linear in mu (as in trust-region subproblems), starting from the multiplier
        of the previous solve; reachability is decided first by the smallest x_N'P_f x_N the
        linear constraints allow (one QP)."""
        if self._penalised is None:
            self._penalised = self._new_solver(self._H_scaled)
        model = self._penalised
        ft = self._Ft_scaled @ x0
        target = 1.0 / np.sqrt(level)
        memo: dict[float, tuple[float, Array, Array]] = {0.0: (1.0 / np.sqrt(q0) - target,
                                                               w0, lam0)}
        unreachable = InfeasibleProblem(
            f"the terminal set x'P_f x <= {level:g} cannot be reached within the horizon "
            f"T_p = {self.N_p * self.delta:g} from this state (pattern {self.pattern}); a "
            "longer horizon may help")
        solves = 0

        def psi(mu: float) -> float:
            nonlocal solves
            if mu not in memo:
                try:
                    res = self._solve(model, f + mu * ft, lo, hi,
                                      self._H_scaled + mu * self._Ht_scaled)
                except (InfeasibleProblem, SolverFailure):
                    raise unreachable from None
                solves += 1
                xN = self.Phi_N @ x0 + self.S_N @ (self._d * res.x)
                memo[mu] = (1.0 / np.sqrt(max(float(xN @ self.P @ xN), 1e-300)) - target,
                            res.x, res.duals)
            return memo[mu][0]

        scale = float(np.trace(self.H)) / max(float(np.trace(self.H_terminal)), 1e-300)
        mu = self._mu_hint if self._mu_hint > 0 else scale
        if self._min_terminal_value(x0, ft, lo, hi) > level * (1 + 1e-9):
            raise unreachable
        solves = 1
        if psi(mu) < 0:                      # below the root: the multiplier must grow
            mu_lo = mu
            while psi(mu) < 0:
                mu_lo, mu = mu, 4.0 * mu
                if mu > 1e14 * scale:
                    raise unreachable
            mu_hi = mu
        else:                                # above: shrink towards 0 (psi(0) < 0 is known)
            mu_hi = mu
            mu_lo = mu / 4.0
            while mu_lo > 1e-12 * scale and psi(mu_lo) >= 0:
                mu_hi, mu_lo = mu_lo, mu_lo / 4.0
            if psi(mu_lo) >= 0:
                mu_lo = 0.0
        mu = _illinois(psi, mu_lo, mu_hi, tol=_TERMINAL_RTOL * 0.5 * target)
        _, w, lam = memo[mu]
        # brentq stops within its tolerance of the root: accept only a (numerically) feasible end
        xN = self.Phi_N @ x0 + self.S_N @ (self._d * w)
        if float(xN @ self.P @ xN) > level * (1 + 1e-7):
            raise SolverFailure("the terminal multiplier search did not converge")
        self._mu_hint = mu
        return w, lam, mu, solves

    def _min_terminal_value(self, x0: Array, ft: Array, lo: Array, hi: Array) -> float:
        """min x_N' P_f x_N over the linear constraints (reachability of the terminal set);
        ft = d F_terminal x0 and the ends are scaled."""
        if self._reach is None:
            nv = self._Ht_scaled.shape[0]
            self._reach = self._new_solver(
                self._Ht_scaled + 1e-10 * max(float(np.trace(self._Ht_scaled)), 1.0) / nv
                * np.eye(nv))
        v = self._d * self._solve(self._reach, ft, lo, hi).x
        xN = self.Phi_N @ x0 + self.S_N @ v
        return float(xN @ self.P @ xN)


def _illinois(fun: Callable[[float], float], a: float, b: float, tol: float,
              maxiter: int = 100) -> float:
    """Root of an increasing ``fun`` with fun(a) < 0 <= fun(b), by regula falsi with the
    Illinois modification, stopping when |fun| <= tol; returns the last point with
    fun <= tol."""
    fa, fb = fun(a), fun(b)
    side = 0
    for _ in range(maxiter):
        c = b - fb * (b - a) / (fb - fa) if fb != fa else 0.5 * (a + b)
        if not a < c < b:
            c = 0.5 * (a + b)
        fc = fun(c)
        if abs(fc) <= tol:
            return c
        if fc < 0:
            a, fa = c, fc
            if side == -1:
                fb *= 0.5
            side = -1
        else:
            b, fb = c, fc
            if side == 1:
                fa *= 0.5
            side = 1
    return b


class SampledDataProblem:
    """The data Problem 3.1 shares across sampling patterns: plant, cost, constraints, terminal
    ingredients, delta and N_p; builds (once) and keeps the QP of each pattern.

    Parameters
    ----------
    sampled : SampledData
        Discretisation cache of (A, B, Q, R).
    terminal : TerminalIngredients
        P_f, K and epsilon of Assumption 3.1.
    delta : float
        Base interval.
    N_p : int
        Horizon in base intervals (T_p = N_p delta).
    constraints : Constraints, optional
    solver : str, optional
        The QP solver of every pattern (default "daqp"; see :mod:`apmpc.numerics.solvers`).
    solver_options : mapping, optional
        Its own settings.

    Raises
    ------
    InputError
        For an unknown or uninstalled solver (key ``solver``).
    """

    def __init__(self, sampled: SampledData, terminal: TerminalIngredients, delta: float,
                 N_p: int, constraints: Constraints | None = None, solver: str = DEFAULT_SOLVER,
                 solver_options: Mapping[str, Any] | None = None):
        self.sampled = sampled
        self.terminal = terminal
        self.delta = delta
        self.N_p = N_p
        self.constraints = constraints
        self.solver = backend(solver).name
        self.solver_options = dict(solver_options or {})
        # the QPs built, shared by every session, and this session's (the first session's
        # are the built ones themselves, a later session's their :meth:`SampledDataQP.session`)
        self._built: dict[int, SampledDataQP] = {}
        self._qps: dict[int, SampledDataQP] = self._built

    def session(self) -> SampledDataProblem:
        """This problem for another plant session: the same QPs' data (built once for all
        sessions, when a session first needs a pattern), each with this session's own
        buffers and solver workspaces (:meth:`SampledDataQP.session`)."""
        new = copy.copy(self)
        new._qps = {}
        return new

    def qp(self, pattern: int) -> SampledDataQP:
        """The (cached) QP of sampling pattern i."""
        qp = self._qps.get(pattern)
        if qp is None:
            built = self._built.get(pattern)
            if built is None:           # (setdefault: one QP even if two threads build it)
                K = self.terminal.K
                if K is None:
                    raise InputError("Problem 3.1 is pre-stabilised by the terminal gain K: "
                                     "give terminal ingredients with K", key="terminal")
                built = self._built.setdefault(pattern, SampledDataQP(
                    self.sampled, self.terminal.P, K, self.delta, self.N_p,
                    pattern, self.constraints, self.terminal.level, self.solver,
                    self.solver_options))
            qp = self._qps[pattern] = built if self._qps is self._built else built.session()
        return qp

    def stage_cost(self, x: ArrayLike, u: ArrayLike, pattern: int) -> float:
        """F(x, u, i delta) = [x; u]' Gamma(i delta) [x; u]."""
        return self.sampled.stage_cost(x, u, pattern * self.delta)
