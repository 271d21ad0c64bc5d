"""Problem 4.1 (and the variable-horizon Problem 5.1): the continuous-time OCP of a nonlinear
plant, by direct multiple shooting in CasADi.

The horizon [0, T] is cut into N shooting intervals of length h = T / N.  The input is either

* ``"hold"`` -- constant on each interval (u_0..u_{N-1}), or
* ``"linear"`` -- linear between the node values u_0..u_N (first-order hold), so that its slope
  exists and the bound ||du/dt|| <= K_u of (4.7) is the constraint
  ||u_{j+1} - u_j|| <= K_u h on every interval (docs/thesis-notes.md, Chapter 4).

On each interval the state and the running cost int F(x, u) (F of (4.3)) are integrated by
``substeps`` steps of the classical Runge-Kutta method; the states at the nodes are decision
variables tied by continuity constraints.  The input bounds hold at the nodes and therefore on
the whole (piecewise linear) input; state bounds are imposed at the nodes 1..N (x_0 = x(t_k) is
given, never constrained).  State rows marked soft (``Constraints.soft_rows``) are relaxed to
H_s x_j <= h_s + s_j with slacks s_j >= 0 whose exact penalty sum c1 s + (c2 / 2) s^2
(``Constraints.soft_penalty_coefficients``) is added to the cost: with a large enough weight
the relaxed problem has the hard one's optimum whenever that is feasible, and it stays feasible
from a state outside the soft rows.  Input constraints, the slope bound (4.7) and the terminal
constraint V_f(x_N) = x_N' P x_N <= level_f ((4.6), (5.11)) are always hard.  Where each
variable and constraint row sits in the NLP: :mod:`apmpc.ocp.layout`.

How it is solved fast (``benchmarks/ocp_unicycle.py`` has the measurements):

* **Structured derivatives** (:mod:`apmpc.ocp.structured`).  The NLP is separable by interval,
  so its gradient, constraint Jacobian and Lagrangian Hessian are assembled from one interval's
  exact derivatives; the solver gets them as its ``grad_f``, ``jac_g`` and ``hess_lag`` (IPOPT
  and SQP, the backends that take them: :mod:`apmpc.numerics.nlp_solvers`).
* **Compiled and cached** (``jit=True``, :mod:`apmpc.ocp.codegen`).  These functions are
  compiled to C once and the library is cached on disk
  (:func:`~apmpc.ocp.codegen.default_cache_dir`).  Without a working compiler the same
  functions run in CasADi's virtual machine (SX, inlined).
* **Primal-dual warm start** (:mod:`apmpc.ocp.warm_start`).  :meth:`ContinuousOCP.warm_start`
  shifts the previous solution's states, inputs *and* multipliers by the elapsed time; the next
  solve starts IPOPT from that primal-dual point and typically needs 2-5 iterations instead of
  14.
* **Attempts.**  A solve without multipliers (the first of a loop, or after :meth:`reset`)
  starts with the backend's first-attempt options (IPOPT's adaptive barrier update: about half
  the iterations from a poor guess).  An attempt that does not succeed is repeated with the
  backend's defaults from the same primal guess -- the formulation's original behaviour -- so
  the faster settings never lose a solution the default ones find
  (``OCPSolution.raw["attempts"]``, ``counters``).

The solver is an NLP backend of :data:`apmpc.numerics.nlp_solvers.NLP_SOLVERS` (IPOPT by
default): its adapter carries the options, the warm start and the meaning of its return status,
so this module names no solver.  How the OCP is discretised and solved is an
:class:`OCPSettings`, validated once.
* The solver and the fine-grid function are called through CasADi's buffer interface on
  numpy arrays (:class:`apmpc.ocp.codegen.FastCall`).

The horizon T is a parameter, so Problem 5.1's shrinking horizon re-uses the same solver.  The
solution carries the state, input and cumulative cost on the fine grid of all RK sub-steps
(``OCPSolution``), so u*(t), x*(t) and int_0^t F(x*, u*) can be evaluated at any t.
"""

from __future__ import annotations

import os
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field, replace
from typing import Any, Literal

import casadi as ca
import numpy as np
from numpy.typing import ArrayLike

from .._validation import Array, choice, positive_int, positive_scalar
from ..errors import InfeasibleProblem, InputError, SolverFailure
from ..models.constraints import Constraints
from ..numerics.nlp_solvers import DEFAULT_NLP_SOLVER, NLPBackend, nlp_backend
from .codegen import CodegenOptions, FastCalls, compile_functions
from .layout import ShootingLayout
from .structured import ShootingInterval, nlp_functions
from .warm_start import WarmStart

__all__ = ["ContinuousOCP", "Derivatives", "OCPSettings", "OCPSolution", "Parametrization"]

Parametrization = Literal["hold", "linear"]
Derivatives = Literal["structured", "ad"]


@dataclass(frozen=True)
class OCPSettings:
    """How Problem 4.1 is discretised and solved, validated once when made (as do-mpc's settings
    and acados's options are); :class:`ContinuousOCP` takes one, or its fields as keywords.

    Attributes
    ----------
    horizon : float
        Default horizon T (a different one may be passed to :meth:`ContinuousOCP.solve`).
    intervals : int
        Number N of shooting intervals.
    parametrization : {"hold", "linear"}
        Piecewise-constant or piecewise-linear input ("linear" is required by du_max).
    substeps : int
        RK4 steps per shooting interval.
    solver : str
        The NLP backend, a name of :data:`apmpc.numerics.nlp_solvers.NLP_SOLVERS` ("ipopt",
        the default, "sqp", a plug-in's) or any other CasADi nlpsol plugin (the generic
        adapter: CasADi's own derivatives, a primal warm start only).  The structured
        derivatives and the compiled code are used with a backend that takes them
        (``structured``), the primal-dual warm start with one that takes multipliers.
    solver_options : mapping
        Options passed to ``casadi.nlpsol`` over the backend's quiet defaults; they apply to
        every attempt (an ``ipopt.mu_strategy`` given here replaces IPOPT's adaptive first
        attempt).  With soft state rows IPOPT's defaults include ``bound_relax_factor = 0`` and
        ``nlp_scaling_max_gradient = s_max = 100 max(1, soft_weight)``
        (:meth:`apmpc.numerics.nlp_solvers.IpoptBackend.options`).
    derivatives : {"structured", "ad"}
        "structured" (default): the interval-wise exact derivatives of
        :mod:`apmpc.ocp.structured`; "ad": CasADi's AD of the whole inlined NLP (the original
        formulation, slower).  A backend that takes no derivative functions always gets "ad".
    jit : bool
        Compile the structured NLP functions to C (default True; cached, see
        :func:`~apmpc.ocp.codegen.default_cache_dir`).  Falls back silently to CasADi's
        virtual machine when no compiler is available or compilation fails.
    jit_flags : tuple of str
        Compiler flags (default ``("-O2",)``).
    jit_cache : str or Path, optional
        Directory of the compiled libraries (default
        :func:`~apmpc.ocp.codegen.default_cache_dir`).
    warm_start_duals : bool
        Warm-start the multipliers too (default True, for a backend that takes them).
    warm_start_options : mapping
        Options of warm-started solves, over ``solver_options`` and the backend's (IPOPT's
        :data:`apmpc.numerics.nlp_solvers.IPOPT_WARM`: warm_start_init_point, adaptive mu,
        mu_init 1e-6, bound pushes 1e-9).

    Raises
    ------
    InputError
        For a value out of range or an unknown NLP solver (key: the field's name).
    """

    horizon: float
    intervals: int
    parametrization: Parametrization = "hold"
    substeps: int = 4
    solver: str = DEFAULT_NLP_SOLVER
    solver_options: Mapping[str, Any] = field(default_factory=dict)
    derivatives: Derivatives = "structured"
    jit: bool = True
    jit_flags: Sequence[str] = ("-O2",)
    jit_cache: str | os.PathLike[str] | None = None
    warm_start_duals: bool = True
    warm_start_options: Mapping[str, Any] = field(default_factory=dict)
    backend: NLPBackend = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        backend = nlp_backend(self.solver, "solver")
        derivatives = choice(self.derivatives, "derivatives", ("structured", "ad"))
        for name, value in (
                ("horizon", positive_scalar(self.horizon, "horizon")),
                ("intervals", positive_int(self.intervals, "intervals")),
                ("parametrization", choice(self.parametrization, "parametrization",
                                           ("hold", "linear"))),
                ("substeps", positive_int(self.substeps, "substeps")),
                ("solver", backend.name), ("backend", backend),
                ("solver_options", dict(self.solver_options or {})),
                ("derivatives", derivatives if backend.structured else "ad"),
                ("jit", bool(self.jit)), ("jit_flags", tuple(self.jit_flags)),
                ("warm_start_duals", bool(self.warm_start_duals) and backend.warm is not None),
                ("warm_start_options", dict(self.warm_start_options or {}))):
            object.__setattr__(self, name, value)


@dataclass
class OCPSolution:
    """Optimum of the continuous-time OCP from time 0 (relative to t_k).

    Attributes
    ----------
    cost : float
        J* = int_0^T F(x*, u*) + V_f(x*(T)) + ell(s*): the optimum of the relaxed problem,
        with the exact penalty ell(s) = sum c1 s + (c2 / 2) s^2 of the soft state rows'
        slacks (``Constraints.soft_penalty``; 0 when nothing is soft, or when no soft row is
        violated).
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
        Solver iterations (of every attempt, when a warm solve was repeated cold).
    solve_time : float
        Wall time of the solver call(s).
    raw : dict
        ``w`` (the NLP variables), ``lam_g``, ``lam_x`` (multipliers), ``attempts`` (the
        solver attempts: "warm", "cold") and ``warm_duals`` (whether the first attempt started
        from shifted multipliers).
    costates : ndarray, shape (N + 1, n), optional
        lambda_j = dJ/dx_j, the sensitivity of the optimal cost-to-go to the state at node j:
        minus the multipliers of x_0 = x(t_k) (node 0, :attr:`value_gradient`) and of the
        shooting constraints x_{j+1} = phi_h(x_j, u_j) (nodes 1..N).
    slacks : ndarray, shape (N, k)
        s*_j at the nodes j = 1..N (row j - 1): by how much x*_j violates each of the k soft
        state rows H_s x <= h_s (``Constraints.soft_state_polytope``), so that
        s*_j = max(0, H_s x*_j - h_s) at the optimum; shape (N, 0) when nothing is soft.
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
    costates: Array | None = field(default=None, repr=False)
    slacks: Array = field(default_factory=lambda: np.zeros((0, 0)), repr=False)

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

    @property
    def value_gradient(self) -> Array:
        """grad J*(x0): the sensitivity of the optimal cost to the initial state, from the
        multiplier of the constraint x(0) = x0 (the first n rows of g, X_0 - x0 = 0)."""
        n = self.x.shape[1]
        return -np.asarray(self.raw["lam_g"][:n], float)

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
    constraints : Constraints, optional
        Input bounds, state bounds (at the nodes 1..N) and the slope bound du_max (K_u) of
        (4.7).  The state rows named in ``constraints.soft_rows`` are soft: they are relaxed
        with one slack s_j >= 0 per row and node j = 1..N, H_s x_j <= h_s + s_j, and the exact
        penalty sum c1 s + (c2 / 2) s^2 of the slacks (``soft_penalty_coefficients``, weight
        ``soft_weight``) is added to the cost.  With a weight above the multipliers of those
        rows the optimum is the hard problem's when that is feasible; from a state outside
        them the relaxed problem stays feasible.  Input rows, the slope bound and the terminal
        constraint ((4.6), (5.11)) are always hard.
    terminal_weight, terminal_level : array_like, float, optional
        Terminal constraint x_N' W x_N <= level (W defaults to P).
    settings : OCPSettings, optional
        How the OCP is discretised and solved (:class:`OCPSettings`).
    **keywords
        The fields of :class:`OCPSettings` (``horizon``, ``intervals``, ``parametrization``,
        ``substeps``, ``solver``, ``solver_options``, ``derivatives``, ``jit``, ``jit_flags``,
        ``jit_cache``, ``warm_start_duals``, ``warm_start_options``), making the settings or
        replacing those of ``settings``.

    Attributes
    ----------
    codegen : CodegenOptions
        The ``jit*`` keywords (:class:`apmpc.ocp.codegen.CodegenOptions`).
    settings : OCPSettings
        The settings, validated.
    backend : NLPBackend
        The NLP solver's adapter (:mod:`apmpc.numerics.nlp_solvers`).
    warm_start_policy : WarmStart
        The shift of a solution into the next initial guess and the options of the solve
        started from it (:class:`apmpc.ocp.warm_start.WarmStart`; its ``duals`` is False for a
        backend that takes no multipliers).
    jit_active : bool
        Whether compiled code is in use.
    jit_info : dict
        The library, compiler, flags, whether it came from the cache, compile time, or the
        reason compilation was skipped.
    build_time : float
        Wall time of the construction (including a compilation).
    counters : dict
        Solves, solves started from shifted multipliers ("warm") and attempts repeated with
        the backend's defaults ("fallbacks").
    """

    def __init__(self, model: Any, Q: ArrayLike, R: ArrayLike, P: ArrayLike | None,
                 settings: OCPSettings | None = None, *, constraints: Constraints | None = None,
                 terminal_weight: ArrayLike | None = None, terminal_level: float | None = None,
                 **keywords: Any):
        t_build = time.perf_counter()
        if settings is None:
            settings = OCPSettings(**keywords)
        elif keywords:
            settings = replace(settings, **keywords)
        self.settings = settings
        if not model.is_linear:
            model.require_equilibrium()
        self.model = model
        self.n, self.m = model.n, model.m
        self.Q = np.asarray(Q, float)
        self.R = np.asarray(R, float)
        self.P = None if P is None else np.asarray(P, float)
        self.horizon = float(settings.horizon)
        self.N = int(settings.intervals)
        self.constraints = constraints or Constraints(self.n, self.m)
        if self.constraints.du_max is not None and settings.parametrization != "linear":
            raise InputError("a slope bound du_max needs the piecewise-linear parametrization",
                             key="parametrization", source="argument")
        self.parametrization: Parametrization = settings.parametrization
        self.substeps = int(settings.substeps)
        self.W = (self.P if terminal_weight is None else np.asarray(terminal_weight, float))
        self.terminal_level = terminal_level
        if terminal_level is not None and self.W is None:
            raise InputError("a terminal constraint needs a terminal weight",
                             key="terminal_weight", source="argument")
        self.backend = backend = settings.backend
        self.solver_name = settings.solver
        self.derivatives: Derivatives = settings.derivatives
        self._user_options = dict(settings.solver_options)
        self._defaults = backend.options(self.constraints)
        self.solver_options = {**self._defaults, **self._user_options}
        self.codegen = CodegenOptions(enabled=settings.jit, flags=tuple(settings.jit_flags),
                                      cache=settings.jit_cache)
        self.jit_active = False
        self.jit_info: dict[str, Any] = {}
        self.counters = {"solves": 0, "warm": 0, "fallbacks": 0}
        self._fast_calls = FastCalls()
        self._layout = ShootingLayout.build(self.n, self.m, self.N,
                                            self.parametrization == "linear", self.constraints,
                                            terminal_level)
        self.warm_start_policy = WarmStart(self._layout, duals=settings.warm_start_duals,
                                           base=backend.warm or {},
                                           options=settings.warm_start_options)
        self._build()
        self._warm: dict[str, Any] | None = None
        self.build_time = time.perf_counter() - t_build

    # ---- construction ----------------------------------------------------------------------
    def _interval(self) -> ShootingInterval:
        """One shooting interval in SX: RK4 on [x; cost] with u(s) = ua + (ub - ua) s / h."""
        n, m, S = self.n, self.m, self.substeps
        linear = self.parametrization == "linear"
        f = self.model.casadi_function
        Q, R = ca.DM(self.Q), ca.DM(self.R)
        z = ca.SX.sym("z", self._layout.nz)
        hs = ca.SX.sym("h")
        xs, ua = z[:n], z[n:n + m]
        ub = z[n + m:] if linear else ua
        dts = hs / S

        def u_at(s: Any) -> Any:
            return ua + (ub - ua) * s / hs

        def rhs(x: Any, u: Any) -> tuple[Any, Any]:
            return f(x, u), ca.bilin(Q, x, x) + ca.bilin(R, u, u)

        xk, qk = xs, ca.SX(0)
        traj_x, traj_q = [xs], [ca.SX(0)]
        for i in range(S):
            s0, s1 = i * dts, (i + 1) * dts
            sm = 0.5 * (s0 + s1)
            k1, l1 = rhs(xk, u_at(s0))
            k2, l2 = rhs(xk + 0.5 * dts * k1, u_at(sm))
            k3, l3 = rhs(xk + 0.5 * dts * k2, u_at(sm))
            k4, l4 = rhs(xk + dts * k3, u_at(s1))
            xk = xk + dts / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
            qk = qk + dts / 6 * (l1 + 2 * l2 + 2 * l3 + l4)
            traj_x.append(xk)
            traj_q.append(qk)
        return ShootingInterval(z=z, h=hs, xe=xk, qe=qk, traj_x=ca.horzcat(*traj_x),
                                traj_q=ca.horzcat(*traj_q))

    def _functions(self, sym: Any) -> dict[str, Any]:
        """nlp (w, p) -> (f, g), grad_f, jac_g, hess_lag (IPOPT's signatures) and fine, from the
        interval's exact derivatives (:func:`apmpc.ocp.structured.nlp_functions`).  ``sym`` is
        ca.MX (a loop over the intervals, for code generation) or ca.SX (everything inlined,
        for CasADi's virtual machine)."""
        return nlp_functions(self._interval(), self._layout, self.constraints, self.P, self.W,
                             self.substeps, sym)

    def _build(self) -> None:
        fns: dict[str, Any] | None = None
        if self.derivatives == "structured" and self.codegen.enabled:
            try:
                names = ("nlp", "grad_f", "jac_g", "hess_lag", "fine")
                mx = self._functions(ca.MX)
                compiled, info = compile_functions([mx[k] for k in names], self.codegen)
                fns = dict(zip(names, compiled, strict=True))
                self.jit_active, self.jit_info = True, info
            except Exception as exc:   # no compiler, unwritable cache, ...: run uncompiled
                self.jit_info = {"error": f"{type(exc).__name__}: {exc}"}
        elif self.codegen.enabled:
            self.jit_info = {"error": "compiled code needs derivatives='structured' and a "
                                      "backend that takes them"}
        if fns is None:
            fns = self._functions(ca.SX)
        self._fine_fn = fns["fine"]
        backend = self.backend
        with backend.quiet():
            if self.derivatives == "ad":
                w, p, f, g = fns["_sx"]
                oracle: Any = {"x": w, "p": p, "f": f, "g": g}
                self._solver = backend.nlpsol("ocp", oracle, self.solver_options)
                # the other attempts share the derivative functions CasADi generated once
                derivs = backend.shared_derivatives(self._solver)
            else:
                oracle = fns["nlp"]
                derivs = backend.derivative_options(
                    {"grad_f": fns["grad_f"], "jac_g": fns["jac_g"], "hess_lag": fns["hess_lag"]})
                self._solver = backend.nlpsol("ocp", oracle, {**self.solver_options, **derivs})
            first = (None if backend.first_attempt is None else
                     {**self._defaults, **backend.first_attempt, **self._user_options})
            self._solver_first = (backend.nlpsol("ocp_first", oracle, {**first, **derivs})
                                  if first is not None and first != self.solver_options else None)
            policy = self.warm_start_policy
            warm = {**self.solver_options, **policy.options}
            self._solver_warm = (None if not policy.duals else self._solver
                                 if warm == self.solver_options else
                                 backend.nlpsol("ocp_warm", oracle, {**warm, **derivs}))
            for solver in (self._solver, self._solver_first, self._solver_warm):
                if solver is not None:      # their buffer interfaces, made where it is quiet
                    self._fast_calls.get(solver)

    @property
    def num_variables(self) -> int:
        return self._layout.num_variables

    # ---- solving ---------------------------------------------------------------------------
    def _unpack(self, w: Array) -> tuple[Array, Array, Array]:
        """The node states (N + 1, n), input node values (nu_nodes, m) and slacks (N, k) of
        w = [vec(X); vec(U); vec(S)]."""
        lay = self._layout
        nx, nu = lay.nx, lay.nu
        X = w[:nx].reshape(self.N + 1, self.n)
        U = w[nx:nx + nu].reshape(lay.nu_nodes, self.m)
        S = w[nx + nu:].reshape(self.N, lay.soft_h.size)
        return X, U, S

    def _initial_guess(self, x0: Array) -> tuple[Array, Array, Array]:
        """x0 at every node, u = 0 clipped to the input bounds, and the slacks that make x0
        satisfy the relaxed soft rows, max(0, H_s x0 - h_s), at every node."""
        lay = self._layout
        X = np.tile(x0, (self.N + 1, 1))
        U = np.zeros((lay.nu_nodes, self.m))
        U = np.clip(U, self.constraints.u_min, self.constraints.u_max)
        S = np.tile(np.maximum(0.0, lay.soft_H @ x0 - lay.soft_h), (self.N, 1))
        return X, U, S

    def warm_start(self, solution: OCPSolution, elapsed: float,
                   horizon: float | None = None) -> None:
        """Use ``solution`` shifted by ``elapsed`` as the next initial guess (the tail is held
        at its last value); with ``warm_start_duals`` its multipliers are shifted too.  With a
        ``horizon`` different from the solution's (the shrinking horizon of Chapter 5) the
        guess is resampled onto the new grid (:meth:`apmpc.ocp.warm_start.WarmStart.guess`).
        The slacks of soft state rows are guessed from the shifted states."""
        self._warm = self.warm_start_policy.guess(solution, elapsed, horizon)

    def reset(self) -> None:
        """Forget the warm start."""
        self._warm = None

    def _call(self, solver: ca.Function, args: dict[str, Any]
              ) -> tuple[dict[str, Any], dict[str, Any], float]:
        fast = self._fast_calls.get(solver)
        t0 = time.perf_counter()
        if fast is not None:
            out = fast(**args)
            elapsed = time.perf_counter() - t0
            return out, fast.stats(), elapsed
        out = solver(**args)
        elapsed = time.perf_counter() - t0
        return out, solver.stats(), elapsed

    def solve(self, x0: ArrayLike, horizon: float | None = None) -> OCPSolution:
        """Solve from x(t_k) = x0 over the horizon T (default the constructor's).

        x0 itself is never constrained, and soft state rows are relaxed by their slacks, so an
        x0 outside a soft row is feasible (the slacks of the first nodes take up what cannot be
        avoided, at the price of their penalty in ``cost``; see ``OCPSolution.slacks``).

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
        warm = self._warm
        if warm is not None:
            X, U, S = warm["X"].copy(), warm["U"].copy(), warm["S"]
            X[0] = x0
        else:
            X, U, S = self._initial_guess(x0)
        w0 = np.concatenate([X.ravel(), U.ravel(), S.ravel()])
        lay = self._layout
        ubg = lay.ubg
        if "slope" in lay.rows:
            ubg = ubg.copy()
            c = self.constraints
            K = np.tile(c.du_bounds, self.N) if c.du_bounds is not None else float(c.du_max or 0)
            ubg[lay.rows["slope"]] = (K * T / self.N) ** 2
        args = {"x0": w0, "p": np.concatenate([x0, [T]]), "lbx": lay.lbx, "ubx": lay.ubx,
                "lbg": lay.lbg, "ubg": ubg}
        self.counters["solves"] += 1
        plan: list[tuple[str, ca.Function, dict[str, Any]]] = []
        if warm is not None and "lam_g" in warm and self._solver_warm is not None:
            self.counters["warm"] += 1
            plan.append(("warm", self._solver_warm,
                         {**args, "lam_g0": warm["lam_g"], "lam_x0": warm["lam_x"]}))
        elif self._solver_first is not None:
            plan.append(("adaptive", self._solver_first, args))
        plan.append(("cold" if warm is None else "primal-warm", self._solver, args))
        attempts: list[str] = []
        iterations, solve_time = 0, 0.0
        for k, (name, solver, solver_args) in enumerate(plan):
            out, stats, dt = self._call(solver, solver_args)
            attempts.append(name)
            iterations += int(stats.get("iter_count", 0))
            solve_time += dt
            status = str(stats.get("return_status", "unknown"))
            outcome = self.backend.outcome(stats)
            if outcome == "success":
                break
            if k + 1 < len(plan):
                self.counters["fallbacks"] += 1
        if outcome == "infeasible":
            raise InfeasibleProblem(f"the OCP has no solution at this state ({status}): the "
                                    f"terminal set may not be reachable within T = {T:g}")
        if outcome != "success":
            raise SolverFailure(f"{self.solver_name} returned '{status}'")
        w = np.asarray(out["x"], float).ravel()
        X, U, S = self._unpack(w)
        # IPOPT relaxes every bound by bound_relax_factor (1e-8 relative) before it starts:
        # the inputs it returns may lie that far outside U, which the plant must never get
        U = np.clip(U, self.constraints.u_min, self.constraints.u_max)
        t_fine, x_fine, c_fine = self._fine(w, x0, T)
        lam_g = np.asarray(out["lam_g"], float).ravel()
        costates = -np.concatenate([lam_g[lay.rows["x0"]],
                                    lam_g[lay.rows["gap"]]]).reshape(self.N + 1, self.n)
        return OCPSolution(cost=float(np.ravel(out["f"])[0]), horizon=T,
                           nodes=np.linspace(0.0, T, self.N + 1), x=X, u=U, t_fine=t_fine,
                           x_fine=x_fine, cost_fine=c_fine,
                           parametrization=self.parametrization, status=status,
                           iterations=iterations, solve_time=solve_time,
                           raw={"w": w, "lam_g": lam_g,
                                "lam_x": np.asarray(out["lam_x"], float).ravel(),
                                "attempts": attempts, "warm_duals": attempts[0] == "warm"},
                           costates=costates, slacks=S)

    def _fine(self, w: Array, x0: Array, T: float) -> tuple[Array, Array, Array]:
        fast = self._fast_calls.get(self._fine_fn)
        p = np.concatenate([x0, [T]])
        if fast is not None:
            out = fast(i0=w, i1=p)
            xf, cf = out["o0"].reshape(-1, self.n), out["o1"]
        else:
            res = self._fine_fn(w, p)
            xf, cf = np.asarray(res[0]).T, np.asarray(res[1]).ravel()
        t_fine = np.linspace(0.0, T, self.N * self.substeps + 1)
        return t_fine, xf, cf

