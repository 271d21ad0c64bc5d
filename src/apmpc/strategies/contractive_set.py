"""Algorithm 3.2: self-triggered MPC via a lambda-contractive set (Section 3.2).

With S a (verified) lambda-contractive polytope of X and Psi_S its gauge, the controller solves,
for every candidate interval i delta, i = 1..M, the one-step LP of Problem 3.2

    min_{u, eps} eps   s.t.  A_{i delta} x + B_{i delta} u in eps Psi_S(x) S          (3.36)
                             A_{j delta} x + B_{j delta} u in X,  j = 1..i             (3.37)
                             u in U,  eps in [0, lambda]                               (3.38)

and picks i_k = max {i in I(x) : eps_i <= beta2 (eps_1)^i  (3.43),  eps_i <= gamma2  (3.44)}.

**The LP.**  :class:`apmpc.ocp.one_step_lp.OneStepLP` is Problem 3.2 for one interval, in
normalised variables x~ = x / Psi_S(x), u~ = u / Psi_S(x); each of the M LPs is set up once (in
the chosen solver, DAQP's proximal-point LP mode by default) and updated per decision.  For a
single input, (3.37)-(3.38) are intervals of u~ computed for all intervals at once
(:class:`apmpc.ocp.one_step_lp.InputIntervals`) and the LPs keep only the rows of S.

**(3.44).**  As printed, (3.44) reads eps_i <= gamma2 Psi_S(x), which compares a relative
contraction with the absolute gauge; near the origin no pattern would satisfy it, contradicting
Theorem 3.2 (i).  The proof of Theorem 3.2 uses Psi_S(x_{k+1}) <= eps_i Psi_S(x_k) <= gamma2
Psi_S(x_k), i.e. eps_i <= gamma2, which is the reading implemented (with lambda <= gamma2 it is
implied by (3.38)).  Theorem 3.2 (ii): Psi_S decreases by gamma2 at every transmission.

**Delay (Remark 3.2 applied to Problem 3.2).**  With a delay bound tau_d, d = ceil(tau_d /
delta), the controller answering the report x(t_k) predicts the state at the packet's start
t_k + d delta under the input the plant still holds, x_s,k = A_{d delta} x(t_k) + B_{d delta}
u_held, and solves Problem 3.2 there.  The plant holds the chosen input from x_s,k until the
next packet starts, (i + d) delta later (it reports at t_k + (i + d) delta, the next packet
starts d delta after that), so pattern i is Problem 3.2 for the hold (i + d) delta: (3.36)
bounds Psi_S at the next start, x_s,k+1 = A_{(i+d) delta} x_s,k + B_{(i+d) delta} u, and (3.37)
keeps X at every delta up to it, which also covers [t_{k+1}, t_{k+1} + d delta] under the then
held input.  The candidate range stays {1..M} delta: i + d <= M (the transmission interval is
(i + d) delta, as without delay), so the LPs of Problem 3.2 for 1..M serve every tau_d < M delta
and the patterns are i = 1..M - d.  (3.43) compares contraction rates over the same time:
eps_{i+d} <= beta2 (eps_{1+d})^((i+d)/(1+d)), i.e. (eps_1)^i for d = 0.  Theorem 3.2 then
carries over with these changes:

* (i) needs Problem 3.2 for the shortest hold (1 + d) delta to be feasible everywhere in S
  (Lemma 3.4, which holds by definition for delta).  Problem 3.2 is homogeneous and S convex,
  so it suffices that it is feasible at every vertex of S; the constructor checks this and
  refuses a tau_d for which it fails (``key = "tau_d"``, naming the largest tau_d it could
  take).
* x_s,k stays in S: x_s,k+1 lies in eps Psi_S(x_s,k) S by (3.36), with eps <= lambda < 1.  That
  S is lambda-contractive does not make the held input admissible at the first decision (the
  plant rests at u_s there, an input S promises nothing about), so there the prediction is
  checked: outside S, or leaving X at j delta, j = 1..d, the decision raises
  InfeasibleProblem (x0 is refused).  Later, outside S also raises; a step outside X (possible
  only after a fault) is marked in the certificate as ``held_input_leaves_X``.
* (ii) is the decrease (3.39) between the predicted starts, Psi_S(x_s,k+1) <= eps*_{i_k+d}
  Psi_S(x_s,k), hence <= gamma2 Psi_S(x_s,k) by (3.44): the LP imposes (3.36) there, not at
  the reported state x(t_{k+1}), which (3.37) keeps in X only.  For d = 0 both are the
  reported states and this is (3.39) itself.

**Theorem check.**  Every decision's certificate carries ``theorem``
(:class:`~apmpc.loop.faults.TheoremCheck`, :data:`THEOREM`): the value Psi_S(x_s,k) against the
bound eps*_{i_{k-1}+d} Psi_S(x_s,k-1) left by the previous decision, to 1e-8 Psi_S(x_s,k-1)
(DAQP's LPs meet (3.36) to ~3e-10 of it), whenever the report came (a retry after a loss is
checked too: its certificate names the fault); nothing to check (holds None) at the first
decision, after a restart and after a decision at the origin.  The bound is (3.39), sharper
than (3.45) and also valid when gamma2 < lambda leaves only pattern 1.

**Certificate.**  ``pattern`` i_k, ``gauge`` Psi_S(x(t_k)) of the report, ``epsilons``
{i: eps*_{i+d}} and ``infeasible`` (patterns i), ``no_admissible_interval`` when (3.43)-(3.44)
exclude every pattern, ``theorem``; with d > 0 also ``delay_steps`` d, ``gauge_start``
Psi_S(x_s,k) and, after a fault, ``held_input_leaves_X`` (the steps j).

**Fallback.**  Algorithm 3.2 has no local controller: nothing is certified once a hold has
run out.  When a packet is lost or late the plant applies u = K x, K the LQR gain of (A, B)
for the recorded cost's Q and R, sampled every delta and clipped to U (the actuator's limits,
:class:`~apmpc.loop.plant_node.PlantNode`'s ``input_box``): it stabilises near the origin, it
keeps u in U, and the decision that follows names the fault ("fallback") -- Theorem 3.2 says
nothing about it.
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from .._validation import Array, in_interval, positive_int, positive_scalar
from ..errors import InfeasibleProblem, InputError, SolverFailure
from ..loop.faults import TheoremCheck
from ..loop.protocol import ControlPacket, ReportAt, SampleAndHold
from ..loop.strategy import DelayMixin, Problem, Strategy
from ..models import LinearModel
from ..models.constraints import Constraints
from ..numerics.discretization import zoh
from ..numerics.lqr import lqr
from ..numerics.solvers import DEFAULT_SOLVER, solver_class
from ..ocp.one_step_lp import InputIntervals, OneStepLP
from ..sets import Polytope
from ..sets.contractive import ContractiveSet, lambda_contractive_set

#: The name of every decision's theorem check.
THEOREM = "Theorem 3.2 (ii): Psi_S decreases"
#: Tolerance of the check, relative to Psi_S(x_s,k-1): DAQP's LPs meet (3.36) to ~3e-10 of it.
_TOL = 1e-8


class ContractiveSetMPC(DelayMixin, Strategy):
    """Algorithm 3.2 (self-triggered MPC via a lambda-contractive set).

    Parameters
    ----------
    model : LinearModel
    Q, R : array_like
        Weights of the recorded cost (Problem 3.2 itself has no quadratic cost).
    delta : float
        Sampling interval of the discretisation and of the candidate intervals i delta.
    M : int
        Number of candidate intervals.
    lam : float
        The lambda of the contractive set, 0 <= lambda < 1.
    beta2 : float
        Weight of (3.43), beta2 >= 1.
    gamma2 : float
        Decrease factor of (3.44), lambda_bar <= gamma2 < 1.
    constraints : Constraints
        X (bounds or H-polytope; compact, 0 inside) and U.
    contractive : ContractiveSet, optional
        A precomputed set (default: :func:`apmpc.sets.contractive.lambda_contractive_set`,
        cached on disk).
    max_iterations, max_facets : int
        Budgets of the set iteration.
    set_method : {"outside-in", "inside-out"}
        The iteration (3.31) from X, or from a lambda-contractive seed (see
        :mod:`apmpc.sets.contractive`).
    progress : callable, optional
        Called as ``progress(iteration, facets)`` during the set iteration.
    solver : str
        The LP solver of Problem 3.2 (default "daqp"; see :mod:`apmpc.numerics.solvers`).
    solver_options : mapping, optional
        Its own settings.
    tau_d : float
        Delay bound of Remark 3.2 (0: no compensation; see the module docstring): the packet
        starts d delta after the report, d = ceil(tau_d / delta), and the patterns are
        i = 1..M - d.

    Raises
    ------
    InputError
        For a bad parameter; ``key`` names it (``tau_d`` when no pattern fits, or when S does
        not contract under the shortest hold (1 + d) delta).
    """

    name = "contractive-set"
    model: LinearModel
    shares_problem = True

    def __init__(self, model: LinearModel, Q: ArrayLike, R: ArrayLike, *, delta: float,
                 M: int, lam: float, beta2: float = 1.0, gamma2: float = 0.9,
                 constraints: Constraints, contractive: ContractiveSet | None = None,
                 max_iterations: int = 200, max_facets: int = 4000,
                 set_method: str = "outside-in", progress: Any = None,
                 solver: str = DEFAULT_SOLVER, solver_options: Mapping[str, Any] | None = None,
                 tau_d: float = 0.0):
        super().__init__()
        self._adopt(Problem.build(model, Q, R, constraints, who="the contractive-set strategy",
                                  linear="the contractive-set strategy needs a linear plant"))
        model = self.model
        self.delta = positive_scalar(delta, "delta")
        self.base_interval = self.delta
        self.M = positive_int(M, "M")
        self._take_delay(tau_d)
        self.d = self.delay_periods(self.delta)
        if self.d >= self.M:
            raise InputError(f"no pattern satisfies i + ceil(tau_d/delta) <= M = {self.M} "
                             f"(Remark 3.2): tau_d <= {(self.M - 1) * self.delta:g} fits, or "
                             "lengthen M or shorten delta", key="tau_d")
        self.lam = in_interval(lam, "lam", 0.0, 1.0, closed="[)")
        self.K_fallback = lqr(model.A, model.B, self.Q, self.R)[0]
        self.beta2 = positive_scalar(beta2, "beta2")
        if self.beta2 < 1.0:
            raise InputError(f"must be >= 1, got {self.beta2:g}", key="beta2")
        solver_class(solver)
        constraints = self.constraints
        Hx, hx = constraints.state_polytope()
        Hu, hu = constraints.input_polytope()
        if hx.size == 0:
            raise InputError("the contractive-set strategy needs a compact state constraint "
                             "set X (bounds or an H-polytope)", key="constraints")
        if constraints.soft_rows:
            raise InputError(f"names {list(constraints.soft_rows)}, but Algorithm 3.2 keeps "
                             "the state in its lambda-contractive set S, a subset of X, so its "
                             "state constraints stay hard (soft rows need the optimal control "
                             "problem of periodic MPC or Algorithm 3.1)", key="soft")
        self.X = Polytope(Hx, hx)
        self.U = Polytope(Hu, hu)
        A, B = zoh(model.A, model.B, self.delta)
        self.cset = contractive or lambda_contractive_set(
            A, B, self.X, self.U, self.lam, delta=self.delta, max_iterations=max_iterations,
            max_facets=max_facets, method=set_method, progress=progress)
        self.S = self.cset.S
        self.lam_eff = self.lam if self.cset.converged else self.cset.lam_bar
        self.gamma2 = in_interval(gamma2, "gamma2", 0.0, 1.0, closed="[)")
        # Theorem 3.2 asks lambda <= gamma2 < 1; with gamma2 < lambda (as printed in Example
        # 3.4) (3.44) can exclude every interval, and pattern 1 is then used: it still gives
        # Psi_S(x_{k+1}) <= lambda Psi_S(x_k) by (3.38).
        self.gamma2_below_lambda = self.gamma2 < self.lam_eff - 1e-12
        steps = [zoh(model.A, model.B, j * self.delta) for j in range(1, self.M + 1)]
        self._single_input = model.m == 1
        self._steps, self._solver = steps, (solver, solver_options)
        self.lps = self._one_step_lps()
        if self._single_input:
            self._intervals = InputIntervals(self.X, self.U, steps)
            # the S rows of every interval, stacked: one product gives all their bounds
            self._S_offsets = np.vstack([lp.offset for lp in self.lps])
        if self.d:
            # the prediction x_s = A_{d delta} x + B_{d delta} u_held and its steps j = 1..d
            self._A_d, self._B_d = steps[self.d - 1]
            self._A_held = np.vstack([A for A, _ in steps[:self.d]])
            self._B_held = np.vstack([B for _, B in steps[:self.d]])
            fits = next(j for j in range(self.d, -1, -1) if j == 0 or self._contracts(j + 1))
            if fits < self.d:
                raise InputError(
                    f"Problem 3.2 for the shortest hold (1 + d) delta = "
                    f"{(self.d + 1) * self.delta:g} is infeasible at a vertex of S (Lemma 3.4 "
                    f"fails under the delay compensation of Remark 3.2): tau_d <= "
                    f"{fits * self.delta:g} keeps it", key="tau_d")
        self._decided = False
        self._previous: tuple[float, float] | None = None   # eps* Psi_S(x_s), Psi_S(x_s)

    def reset(self) -> None:
        super().reset()
        self._decided = False
        self._previous = None

    def _one_step_lps(self) -> list[OneStepLP]:
        """The LPs of Problem 3.2, i = 1..M, set up in the solver."""
        solver, options = self._solver
        lps = []
        for i in range(1, self.M + 1):
            try:
                lps.append(OneStepLP(i, self.S, self.X, self.U, self._steps,
                                     rows_x=not self._single_input, solver=solver,
                                     solver_options=options))
            except SolverFailure as exc:
                raise InputError(f"the LP of Problem 3.2 (i = {i}) could not be set up: {exc}",
                                 key="M") from None
        return lps

    def _new_session_state(self) -> None:
        """Also the last decision and the LPs of Problem 3.2: S, X, U and the steps are
        shared, each LP is set up again (its solver's state carries over between solves:
        DAQP's proximal-point LP answers differently, in the last bits, after other
        solves)."""
        super()._new_session_state()
        self._decided = False
        self._previous = None
        self.lps = self._one_step_lps()

    def _contracts(self, i: int) -> bool:
        """Lemma 3.4 for the hold i delta: Problem 3.2 for i is feasible at every vertex of S
        (hence, the problem being homogeneous and S convex, everywhere in S)."""
        return all(i in self.problem_3_2(v, None, (i,))[1] for v in self.S.vertices)

    def gauge(self, x: ArrayLike) -> float | np.ndarray:
        """Psi_S(x)."""
        return self.S.gauge(x)

    def _decide(self, t: float, x: Array) -> ControlPacket:
        d = self.d
        x_s = self._A_d @ x + self._B_d @ self.held_error_input() if d else x
        gx = float(self.S.gauge(x_s))
        first = not self._decided
        if gx > 1.0 + 1e-9:
            if not d:
                what = ("x0 lies outside the lambda-contractive set S (Assumption 3.2)"
                        if first else "the state left the lambda-contractive set S")
            else:
                what = (f"the state predicted at the first packet's start, t_0 + {d} delta "
                        "under the input held until then (Remark 3.2), lies outside the "
                        "lambda-contractive set S" if first else
                        f"the state predicted at the packet's start (t_k + {d} delta) left "
                        "the lambda-contractive set S")
            raise InfeasibleProblem(f"{what}: Psi_S(x) = {gx:.4g} > 1")
        outside = self._held_steps_outside_X(x) if d else []
        if outside and first:
            raise InfeasibleProblem(f"x0 leaves X at t_0 + j delta, j = {outside}, under the "
                                    "input held until the first packet starts (Remark 3.2)")
        self._decided = True
        extra: dict[str, Any] = {"theorem": self._theorem_check(gx).as_dict()}
        if d:
            extra.update({"gauge_start": gx, "delay_steps": d})
            if outside:
                extra["held_input_leaves_X"] = outside
        gauge = float(self.S.gauge(x)) if d else gx
        if gx <= 1e-300:
            self._previous = None
            return self._packet(t, np.zeros(self.model.m), self.M - d,
                                {"pattern": self.M - d, "gauge": gauge, "epsilons": {}, **extra})
        holds = range(d + 1, self.M + 1)
        inputs, eps = self.problem_3_2(x_s, gx, holds)
        if d + 1 not in eps:
            raise InfeasibleProblem(f"Problem 3.2 is infeasible for i = {d + 1} at Psi_S(x) = "
                                    f"{gx:.4g} (Lemma 3.4 fails: S is not contractive here)")
        e1 = eps[d + 1]
        admissible = [i - d for i, e in eps.items()
                      if e <= self.beta2 * e1 ** (i / (d + 1)) + 1e-9 and e <= self.gamma2 + 1e-12]
        i_k = max(admissible) if admissible else 1
        self._previous = (eps[i_k + d] * gx, gx)
        cert = {"pattern": i_k, "gauge": gauge,
                "epsilons": {str(i - d): e for i, e in eps.items()},
                "infeasible": [i - d for i in holds if i not in eps], **extra}
        if not admissible:
            cert["no_admissible_interval"] = True
        return self._packet(t, inputs[i_k + d], i_k, cert)

    def _theorem_check(self, gx: float) -> TheoremCheck:
        """Theorem 3.2 (ii) at this decision: Psi_S(x_s,k) <= eps*_{i_{k-1}+d} Psi_S(x_s,k-1)
        (3.39), to _TOL Psi_S(x_s,k-1); nothing to check without a previous decision."""
        if self._previous is None:
            return TheoremCheck(THEOREM, None, gx)
        bound, scale = self._previous
        return TheoremCheck(THEOREM, gx <= bound + _TOL * scale, gx, bound)

    def _held_steps_outside_X(self, x: Array) -> list[np.signedinteger[Any]]:
        """The steps j in 1..d at which A_{j delta} x + B_{j delta} u_held leaves X."""
        n = self.model.n
        states = (self._A_held @ x + self._B_held @ self.held_error_input()).reshape(-1, n)
        return [j + 1 for j in np.flatnonzero(~self.X.contains(states))]

    def _packet(self, t: float, u: Array, i: int, cert: dict[str, Any]) -> ControlPacket:
        """Hold u (error coordinates) from t + d delta for (i + d) delta (until the next
        packet's start); report at t + (i + d) delta."""
        start = t + self.d * self.delta
        return ControlPacket(t=t, start=start if self.d else None,
                             schedule=SampleAndHold(self.coords.plant_input(u)[None, :],
                                                    np.array([(i + self.d) * self.delta])),
                             next_report=ReportAt(start + i * self.delta),
                             fallback=self.fallback(), certificate=cert)

    def problem_3_2(self, x: Array, gx: float | None = None, intervals: Iterable[int] | None = None
                    ) -> tuple[dict[int, Array], dict[int, float]]:
        """Problem 3.2 for i = 1..M (or the given ``intervals``, increasing) at x:
        ({i: u_i*}, {i: eps_i*}) over the feasible i."""
        gx = float(self.S.gauge(x)) if gx is None else gx
        eps: dict[int, float] = {}
        inputs: dict[int, Array] = {}
        xt, scale = x / gx, 1.0 / gx
        bounds = self._intervals(xt, scale) if self._single_input else None
        all_rows = -(self._S_offsets @ xt) if self._single_input else None
        F = self.S.n_facets
        for i in range(1, self.M + 1) if intervals is None else intervals:
            k, lp = i - 1, self.lps[i - 1]
            ub = rb = None
            if bounds is not None:
                ub = (bounds[0][k:k + 1], bounds[1][k:k + 1])
                if ub[0][0] > ub[1][0]:
                    continue                        # (3.37)-(3.38) infeasible for this i
                rb = all_rows[k * F:(k + 1) * F]  # type: ignore[index]
            with self.solves.timed():
                sol = lp.solve(xt, scale, self.lam_eff, ub, rb)
            if sol is not None:
                inputs[lp.i], eps[lp.i] = gx * sol[0], sol[1]
        return inputs, eps

    @property
    def fallback_gain(self) -> Array:
        """The plant's fallback u = K x, K the LQR gain of (A, B, Q, R), sampled every delta
        and clipped to U by the plant (module docstring: not certified by Theorem 3.2)."""
        return self.K_fallback

    def infeasible_start_hint(self) -> tuple[str, str]:
        delayed = (", where the input held until the first packet starts (tau_d) keeps the "
                   "state in S and X" if self.d else "")
        return "[simulation] x0", (f"start inside S (Assumption 3.2){delayed}, or enlarge X or "
                                   "lambda; `apmpc contractive-set` exports S")

    def settings(self) -> dict[str, Any]:
        return {"name": self.name, "delta": self.delta, "M": self.M, "lambda": self.lam,
                "lambda_bar": self.cset.lam_bar, "lambda_used": self.lam_eff,
                "beta2": self.beta2, "gamma2": self.gamma2, "tau_d": self.tau_d,
                "delay_steps": self.d,
                "gamma2_below_lambda": self.gamma2_below_lambda,
                "contractive_set": {"facets": int(self.S.n_facets),
                                    "iterations": self.cset.iterations,
                                    "converged": self.cset.converged,
                                    "seconds": self.cset.seconds,
                                    "from_cache": self.cset.from_cache},
                "solver": self.lps[0].solver_description,
                "fallback": {"K": self.K_fallback.tolist(), "period": self.delta,
                             "law": "LQR of (A, B, Q, R), clipped to U; not certified"},
                "constraints": self.constraints.as_dict()}

    def constants(self) -> dict[str, Any]:
        return {"S": {"H": self.S.H.tolist(), "h": self.S.h.tolist()},
                "lambda_bar": self.cset.lam_bar}
