"""Problem 4.1 (and the variable-horizon Problem 5.1): the continuous-time OCP of a nonlinear
plant, by direct multiple shooting in CasADi.

The horizon [0, T] is cut into N shooting intervals of length h = T / N.  The input is either

* ``"hold"`` -- constant on each interval (u_0..u_{N-1}), or
* ``"linear"`` -- linear between the node values u_0..u_N (first-order hold), so that its slope
  exists and the bound ||du/dt|| <= K_u of (4.7) is the constraint
  ||u_{j+1} - u_j|| <= K_u h on every interval (thesis-notes, Chapter 4).

On each interval the state and the running cost int F(x, u) (F of (4.3)) are integrated by
``substeps`` steps of the classical Runge-Kutta method; the states at the nodes are decision
variables tied by continuity constraints.  The input bounds hold at the nodes and therefore on
the whole (piecewise linear) input; state bounds are imposed at the nodes.  The terminal
constraint is V_f(x_N) = x_N' P x_N <= level_f ((4.6), (5.11)).

The NLP is written in CasADi SX and solved by IPOPT (or another CasADi ``nlpsol`` plugin),
built once per problem and warm-started from the previous solution shifted by the time that
has elapsed.  The horizon T is a parameter, so Problem 5.1's shrinking horizon re-uses the same
solver.  The solution carries the state, input and cumulative cost on the fine grid of all RK
sub-steps (``OCPSolution``), so u*(t), x*(t) and int_0^t F(x*, u*) can be evaluated at any t.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Any, Literal

import casadi as ca
import numpy as np
from numpy.typing import ArrayLike

from .._validation import Array
from ..constraints import Constraints
from ..errors import InfeasibleProblem, SolverFailure

Parametrization = Literal["hold", "linear"]

_IPOPT_DEFAULTS: dict[str, Any] = {
    "ipopt.print_level": 0,
    "ipopt.sb": "yes",
    "print_time": False,
    "ipopt.tol": 1e-8,
    "ipopt.max_iter": 500,
}
_SUCCESS = {"Solve_Succeeded", "Solved_To_Acceptable_Level"}
_INFEASIBLE = {"Infeasible_Problem_Detected", "Restoration_Failed"}


@dataclass
class OCPSolution:
    """Optimum of the continuous-time OCP from time 0 (relative to t_k).

    Attributes
    ----------
    cost : float
        J* = int_0^T F(x*, u*) + V_f(x*(T)).
    horizon : float
        T.
    nodes : ndarray, shape (N + 1,)
        Shooting-node times.
    x : ndarray, shape (N + 1, n)
        x* at the nodes.
    u : ndarray, shape (N + 1, m) ("linear") or (N, m) ("hold")
        The input's node values.
    t_fine, x_fine, cost_fine : ndarray
        Every RK sub-step: times, states and int_0^t F(x*, u*).
    parametrization : str
    status : str
        The solver's return status.
    iterations : int
    solve_time : float
        Wall time of the solver call.
    """

    cost: float
    horizon: float
    nodes: Array
    x: Array
    u: Array
    t_fine: Array
    x_fine: Array
    cost_fine: Array
    parametrization: Parametrization
    status: str
    iterations: int
    solve_time: float
    raw: dict[str, Any] = field(default_factory=dict, repr=False)

    def input_at(self, t: float | ArrayLike) -> Array:
        """u*(t) (t relative to the start of the horizon)."""
        t = np.clip(np.asarray(t, float), 0.0, self.horizon)
        if self.parametrization == "linear":
            return np.stack([np.interp(t, self.nodes, self.u[:, j])
                             for j in range(self.u.shape[1])], axis=-1)
        idx = np.clip(np.searchsorted(self.nodes, t, side="right") - 1, 0, self.u.shape[0] - 1)
        return self.u[idx]

    def state_at(self, t: float | ArrayLike) -> Array:
        """x*(t), linearly interpolated between the RK sub-steps."""
        t = np.clip(np.asarray(t, float), 0.0, self.horizon)
        return np.stack([np.interp(t, self.t_fine, self.x_fine[:, i])
                         for i in range(self.x_fine.shape[1])], axis=-1)

    def running_cost(self, t: float | ArrayLike) -> Array:
        """int_0^t F(x*(s), u*(s)) ds."""
        return np.interp(np.clip(np.asarray(t, float), 0.0, self.horizon), self.t_fine,
                         self.cost_fine)


class ContinuousOCP:
    """The OCP of Problem 4.1 built once and solved repeatedly from different states.

    Parameters
    ----------
    model : LinearModel or NonlinearModel
        Provides ``casadi_function`` f(x, u).
    Q, R : array_like
        Stage cost F = x'Qx + u'Ru (4.3).
    P : array_like or None
        Terminal cost V_f = x'Px (None: no terminal cost, as in (5.4)).
    horizon : float
        Default horizon T (a different one may be passed to :meth:`solve`).
    intervals : int
        Number N of shooting intervals.
    constraints : Constraints, optional
        Input bounds, state bounds (at the nodes) and the slope bound du_max (K_u).
    terminal_weight, terminal_level : array_like, float, optional
        Terminal constraint x_N' W x_N <= level (W defaults to P).
    parametrization : {"hold", "linear"}
        Piecewise-constant or piecewise-linear input ("linear" is required by du_max).
    substeps : int
        RK4 steps per shooting interval.
    solver : str
        CasADi nlpsol plugin (default "ipopt").
    solver_options : dict, optional
        Options passed to ``casadi.nlpsol`` (merged with quiet IPOPT defaults).
    """

    def __init__(self, model: Any, Q: ArrayLike, R: ArrayLike, P: ArrayLike | None, *,
                 horizon: float, intervals: int, constraints: Constraints | None = None,
                 terminal_weight: ArrayLike | None = None, terminal_level: float | None = None,
                 parametrization: Parametrization = "hold", substeps: int = 4,
                 solver: str = "ipopt", solver_options: dict[str, Any] | None = None):
        self.model = model
        self.n, self.m = model.n, model.m
        self.Q = np.asarray(Q, float)
        self.R = np.asarray(R, float)
        self.P = None if P is None else np.asarray(P, float)
        self.horizon = float(horizon)
        self.N = int(intervals)
        self.constraints = constraints or Constraints(self.n, self.m)
        if self.constraints.du_max is not None and parametrization != "linear":
            raise ValueError("a slope bound du_max needs the piecewise-linear parametrization")
        self.parametrization = parametrization
        self.substeps = int(substeps)
        self.W = (self.P if terminal_weight is None else np.asarray(terminal_weight, float))
        self.terminal_level = terminal_level
        if terminal_level is not None and self.W is None:
            raise ValueError("a terminal constraint needs a terminal weight")
        self.solver_name = solver
        opts = dict(_IPOPT_DEFAULTS) if solver == "ipopt" else {}
        opts.update(solver_options or {})
        self.solver_options = opts
        self._build()
        self._warm: dict[str, Array] | None = None

    # ---- construction ----------------------------------------------------------------------
    def _build(self) -> None:
        n, m, N, S = self.n, self.m, self.N, self.substeps
        f = self.model.casadi_function
        Q, R = ca.DM(self.Q), ca.DM(self.R)
        nu = N + 1 if self.parametrization == "linear" else N
        X = ca.SX.sym("X", n, N + 1)
        U = ca.SX.sym("U", m, nu)
        x0 = ca.SX.sym("x0", n)
        T = ca.SX.sym("T")
        h = T / N

        # one shooting interval: RK4 on [x; cost] with u(s) = ua + (ub - ua) s / h
        xs, ua, ub, hs = ca.SX.sym("x", n), ca.SX.sym("ua", m), ca.SX.sym("ub", m), ca.SX.sym("h")
        dts = hs / S

        def rhs(x: ca.SX, u: ca.SX) -> tuple[ca.SX, ca.SX]:
            return f(x, u), ca.bilin(Q, x, x) + ca.bilin(R, u, u)

        xk, qk = xs, ca.SX(0)
        traj_x, traj_q = [xs], [ca.SX(0)]
        for i in range(S):
            s0, s1 = i * dts, (i + 1) * dts
            sm = 0.5 * (s0 + s1)

            def u_at(s: ca.SX) -> ca.SX:
                return ua + (ub - ua) * s / hs

            k1, l1 = rhs(xk, u_at(s0))
            k2, l2 = rhs(xk + 0.5 * dts * k1, u_at(sm))
            k3, l3 = rhs(xk + 0.5 * dts * k2, u_at(sm))
            k4, l4 = rhs(xk + dts * k3, u_at(s1))
            xk = xk + dts / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
            qk = qk + dts / 6 * (l1 + 2 * l2 + 2 * l3 + l4)
            traj_x.append(xk)
            traj_q.append(qk)
        self._interval = ca.Function("interval", [xs, ua, ub, hs], [xk, qk])
        traj = ca.Function("interval_traj", [xs, ua, ub, hs],
                           [ca.horzcat(*traj_x), ca.horzcat(*traj_q)])
        self._fine_map = traj.map(self.N, "serial")

        cost = ca.SX(0)
        g, lbg, ubg = [X[:, 0] - x0], [np.zeros(n)], [np.zeros(n)]
        for j in range(N):
            ua_j = U[:, j]
            ub_j = U[:, j + 1] if self.parametrization == "linear" else U[:, j]
            xe, qe = self._interval(X[:, j], ua_j, ub_j, h)
            cost += qe
            g.append(X[:, j + 1] - xe)
            lbg.append(np.zeros(n))
            ubg.append(np.zeros(n))
        if self.P is not None:
            cost += ca.bilin(ca.DM(self.P), X[:, N], X[:, N])
        c = self.constraints
        if c.du_max is not None:
            for j in range(N):
                d = U[:, j + 1] - U[:, j]
                g.append(ca.dot(d, d) - (c.du_max * h) ** 2)
                lbg.append([-np.inf])
                ubg.append([0.0])
        if c.U is not None:
            H, hv = c.U
            for j in range(nu):
                g.append(ca.mtimes(ca.DM(H), U[:, j]))
                lbg.append(np.full(hv.size, -np.inf))
                ubg.append(hv)
        if c.X is not None:
            H, hv = c.X
            for j in range(1, N + 1):
                g.append(ca.mtimes(ca.DM(H), X[:, j]))
                lbg.append(np.full(hv.size, -np.inf))
                ubg.append(hv)
        if self.terminal_level is not None:
            g.append(ca.bilin(ca.DM(self.W), X[:, N], X[:, N]))
            lbg.append([-np.inf])
            ubg.append([self.terminal_level])
        w = ca.vertcat(ca.vec(X), ca.vec(U))
        self._nx, self._nu = n * (N + 1), m * nu
        lbx = np.concatenate([np.tile(c.x_min, N + 1), np.tile(c.u_min, nu)])
        ubx = np.concatenate([np.tile(c.x_max, N + 1), np.tile(c.u_max, nu)])
        lbx[:n], ubx[:n] = -np.inf, np.inf          # x_0 is fixed by the equality
        self._lbx, self._ubx = lbx, ubx
        self._lbg = np.concatenate([np.atleast_1d(a) for a in lbg])
        self._ubg = np.concatenate([np.atleast_1d(a) for a in ubg])
        nlp = {"x": w, "p": ca.vertcat(x0, T), "f": cost, "g": ca.vertcat(*g)}
        self._solver = ca.nlpsol("ocp", self.solver_name, nlp, self.solver_options)
        self._nu_nodes = nu

    @property
    def num_variables(self) -> int:
        return self._nx + self._nu

    # ---- solving ---------------------------------------------------------------------------
    def _unpack(self, w: Array) -> tuple[Array, Array]:
        X = w[:self._nx].reshape(self.N + 1, self.n)
        U = w[self._nx:].reshape(self._nu_nodes, self.m)
        return X, U

    def _initial_guess(self, x0: Array) -> tuple[Array, Array]:
        X = np.tile(x0, (self.N + 1, 1))
        U = np.zeros((self._nu_nodes, self.m))
        U = np.clip(U, self.constraints.u_min, self.constraints.u_max)
        return X, U

    def warm_start(self, solution: OCPSolution, elapsed: float) -> None:
        """Use ``solution`` shifted by ``elapsed`` as the next initial guess (the tail is held
        at its last value)."""
        T = solution.horizon
        h = T / self.N
        tn = np.minimum(np.arange(self.N + 1) * h + elapsed, T)
        X = solution.state_at(tn)
        if self.parametrization == "linear":
            U = solution.input_at(tn)
        else:
            U = solution.input_at(np.minimum(np.arange(self.N) * h + elapsed, T))
        self._warm = {"X": X, "U": U}

    def reset(self) -> None:
        """Forget the warm start."""
        self._warm = None

    def solve(self, x0: ArrayLike, horizon: float | None = None) -> OCPSolution:
        """Solve from x(t_k) = x0 over the horizon T (default the constructor's).

        Raises
        ------
        InfeasibleProblem
            When the solver reports the problem infeasible (for example, the terminal set
            cannot be reached within T).
        SolverFailure
            On any other unsuccessful return.
        """
        x0 = np.asarray(x0, float)
        T = self.horizon if horizon is None else float(horizon)
        if self._warm is not None:
            X, U = self._warm["X"].copy(), self._warm["U"].copy()
            X[0] = x0
        else:
            X, U = self._initial_guess(x0)
        w0 = np.concatenate([X.ravel(), U.ravel()])
        t0 = time.perf_counter()
        out = self._solver(x0=w0, p=np.concatenate([x0, [T]]), lbx=self._lbx, ubx=self._ubx,
                           lbg=self._lbg, ubg=self._ubg)
        elapsed = time.perf_counter() - t0
        stats = self._solver.stats()
        status = str(stats.get("return_status", "unknown"))
        if status in _INFEASIBLE:
            raise InfeasibleProblem(f"the OCP has no solution at this state ({status}): the "
                                    f"terminal set may not be reachable within T = {T:g}")
        if not stats.get("success", False) and status not in _SUCCESS:
            raise SolverFailure(f"{self.solver_name} returned '{status}'")
        w = np.asarray(out["x"]).ravel()
        X, U = self._unpack(w)
        t_fine, x_fine, c_fine = self._fine(X, U, T)
        return OCPSolution(cost=float(out["f"]), horizon=T, nodes=np.linspace(0.0, T, self.N + 1),
                           x=X, u=U, t_fine=t_fine, x_fine=x_fine, cost_fine=c_fine,
                           parametrization=self.parametrization, status=status,
                           iterations=int(stats.get("iter_count", -1)), solve_time=elapsed,
                           raw={"w": w, "lam_g": np.asarray(out["lam_g"]).ravel(),
                                "lam_x": np.asarray(out["lam_x"]).ravel()})

    def _fine(self, X: Array, U: Array, T: float) -> tuple[Array, Array, Array]:
        N, S, n = self.N, self.substeps, self.n
        h = T / N
        UB = U[1:] if self.parametrization == "linear" else U
        tx, tq = self._fine_map(X[:-1].T, U[:N].T, UB.T, h)
        tx = np.asarray(tx).reshape(n, N, S + 1)     # (state, interval, sub-step)
        tq = np.asarray(tq).reshape(N, S + 1)
        x_fine = np.vstack([X[:1], tx[:, :, 1:].transpose(1, 2, 0).reshape(N * S, n)])
        acc = np.concatenate([[0.0], np.cumsum(tq[:, -1])[:-1]])
        c_fine = np.concatenate([[0.0], (acc[:, None] + tq[:, 1:]).ravel()])
        t_fine = np.linspace(0.0, T, N * S + 1)
        return t_fine, x_fine, c_fine
