"""Algorithm 3.1: self-triggered MPC by multiple discretizations (Section 3.1).

At every transmission time t_k the controller solves Problem 3.1 for sampling patterns
i = 1..M (first input held for i delta, the rest for delta; :mod:`apmpc.ocp.linear_qp`) and
sends only u*_{i_k}(t_k), to be held for i_k delta, with

    i_k = max i  subject to  J_i*(x_k) <= J_1*(x_k) + beta                          (3.16)-(3.17)
                              J_i*(x_k) <= J*_{i_{k-1}}(x_{k-1})
                                           - gamma F(x_{k-1}, u*_{i_{k-1}}(t_{k-1}), i_{k-1} delta)
                                           + L_v w_max                                 (3.18)

(the stage cost in (3.18) is taken at t_{k-1}, see docs/thesis-notes.md; L_v w_max is Remark 3.3's
term, zero without a disturbance bound).  At t_0 only pattern 1 is solved (i_0 = 1).

**Selection.**  By Lemma 3.1, J_1* <= J_2* <= ... and a feasible pattern makes every smaller
one feasible; both (3.17) and (3.18) bound J_i* from above, so the patterns that satisfy them
form a prefix {1, ..., i_max} and ``selection = "bisection"`` finds i_max with O(log M) QP
solves instead of M, giving the same i_k as ``selection = "scan"``, which solves all M (for
figures and cross-checks).  Theorem 3.1 (i): pattern 1 always satisfies both conditions.

**Delay (Remark 3.2).**  With a delay bound tau_d the controller sends the packet to start at
t_k + d delta, d = ceil(tau_d / delta), predicting x(t_k + d delta) with the model and the input
still held from the previous packet; the effective pattern is then i + d, so i is restricted to
i + d < N_p, i.e. i < (T_p - tau_d) / delta.  The plant reports at (start + i delta) and keeps
holding the input until the next packet starts d delta later.

**Disturbance (Remark 3.3).**  With ||w|| <= w_max the state at the next decision may differ
from its nominal prediction by at most w_max int_0^{(i+d) delta} ||e^{As}|| ds; J_1* is convex
(a parametric QP's value function), so J_1*(x) - J_1*(x_nominal) <= ||grad J_1*(x)|| ||x -
x_nominal||.  The controller computes L_v = ||grad J_1*(x_k)|| int ||e^{As}|| ds at each
decision from the QP's multipliers (a sound bound for the measured state), or uses a given
constant L_v.

**Estimated states (output feedback, Remark 3.3's "noise").**  When the reports are estimates
within e_max of the true states (:meth:`~apmpc.loop.strategy.Strategy.set_state_error`), a
report may also lie e_max (1 + max_{s <= tau} ||e^{As}||) from the nominal prediction made from
the previous report, and that distance enters the same term through ||grad J_1*||: (3.18)
then holds along the reported (estimated) states.  The true state keeps X: the QPs constrain
the predicted states to X shrunk by the ball of radius r = e_max max_{s <= (M + d) delta}
||e^{As}|| (:meth:`~apmpc.models.constraints.Constraints.tightened`, box rows inwards by r,
a row H_r x <= h_r by r ||H_r||; :attr:`tightened_constraints`), and the true state at the next
report is the predicted one plus e^{A tau} (x(t_k) - x^_k), ||.|| <= r; so with x(t_0) in X
every report's true state is in X (at the samples of the bound's kind: surely for a
deterministic bound, with its probability for an opted-in chance bound; a disturbance adds
w_max int_0^tau ||e^{As}|| ds to that distance, which the tightening does not cover).  The
default terminal set is recomputed inside the tightened set.

**The check of every decision.**  Each certificate carries ``theorem``
(:class:`~apmpc.loop.faults.TheoremCheck`): pattern 1's J_1*(x_k) against the bound of
(3.18), which Theorem 3.1 (i) says it never exceeds when the previous packet was applied as
planned (on time, nothing lost) and the disturbance and estimation error stay within their
bounds.  A decision whose report names a fault (:mod:`apmpc.loop.faults`) is outside those
assumptions, and a violation there is counted apart from one with no fault.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from functools import cached_property
from time import perf_counter
from typing import Any

import numpy as np
from numpy.typing import ArrayLike
from scipy.linalg import expm

from .._validation import Array, choice, in_interval, positive_int, positive_scalar
from ..errors import InfeasibleProblem, InputError, SolverFailure
from ..loop.faults import TheoremCheck
from ..loop.protocol import ControlPacket, ReportAt, SampleAndHold
from ..loop.strategy import DelayMixin
from ..models import Disturbance, LinearModel
from ..models.constraints import Constraints
from ..numerics._lazy import lazy
from ..numerics.discretization import zoh
from ..numerics.solvers import DEFAULT_SOLVER
from ..numerics.terminal import TerminalIngredients, discrete_terminal
from ..ocp.linear_qp import QPSolution, SampledDataProblem
from .periodic import LinearMPCBase

quad = lazy("scipy.integrate", "quad")

_TOL = 1e-9


class MultipleDiscretizations(DelayMixin, LinearMPCBase):
    """Algorithm 3.1 (self-triggered MPC via multiple discretizations).

    Parameters
    ----------
    model : LinearModel
    Q, R : array_like
        Stage-cost weights of (3.2).
    horizon, delta : float
        T_p and delta = T_p / N_p.
    M : int
        Number of sampling patterns.
    beta : float
        Performance margin of (3.17), beta >= 0.
    gamma : float
        Decrease factor of (3.18), 0 < gamma <= 1.
    selection : {"bisection", "scan"}
        How i_k is found (same result, see the module docstring).
    constraints : Constraints, optional
    terminal : TerminalIngredients, optional
        Assumption 3.1's P_f, K, epsilon (default:
        :func:`apmpc.numerics.terminal.discrete_terminal`).
    tau_d : float
        Delay bound of Remark 3.2 (0: no compensation).
    w_max : float
        Disturbance bound of Remark 3.3 (2-norm of w); 0 drops the term.
    L_v : float, optional
        A given constant of Remark 3.3 (default: computed at every decision).
    solver : str
        The QP solver of Problem 3.1 (default "daqp"; "osqp", "piqp", "highs", "clarabel"
        where installed: :mod:`apmpc.numerics.solvers`).
    solver_options : mapping, optional
        The solver's own settings.
    """

    name = "multiple-discretizations"
    shares_problem = True

    def __init__(self, model: LinearModel, Q: ArrayLike, R: ArrayLike, *, horizon: float,
                 delta: float, M: int, beta: float = 1.0, gamma: float = 0.5,
                 selection: str = "bisection", constraints: Constraints | None = None,
                 terminal: TerminalIngredients | None = None, tau_d: float = 0.0,
                 w_max: float = 0.0, L_v: float | None = None, solver: str = DEFAULT_SOLVER,
                 solver_options: Mapping[str, Any] | None = None):
        super().__init__(model, Q, R, horizon=horizon, delta=delta, constraints=constraints,
                         terminal=terminal, solver=solver, solver_options=solver_options)
        self.beta = positive_scalar(beta, "beta", allow_zero=True)
        self.gamma = in_interval(gamma, "gamma", 0.0, 1.0, closed="(]")
        self.selection = choice(selection, "selection", ("bisection", "scan"))
        self._take_delay(tau_d)
        self.d = self.delay_periods(self.delta)
        M = positive_int(M, "M")
        largest = self.N_p - 1 - self.d
        if largest < 1:
            raise InputError(f"no pattern satisfies i < (T_p - tau_d)/delta = "
                             f"{(self.horizon - self.tau_d) / self.delta:g} (Remark 3.2); "
                             "lengthen the horizon or shorten the delay bound", key="tau_d")
        if largest < M:
            raise InputError(f"M = {M} patterns do not fit the horizon: i + ceil(tau_d/delta) "
                             f"< N_p = {self.N_p} allows M <= {largest}", key="M")
        self.M = M
        self.w_max = positive_scalar(w_max, "w_max", allow_zero=True)
        self.L_v = None if L_v is None else positive_scalar(L_v, "L_v", allow_zero=True)
        self._growth = {i: self._deviation_gain((i + self.d) * self.delta)
                        for i in range(1, M + 1)} if self.w_max > 0 else {}
        self._A_d, self._B_d = zoh(model.A, model.B, self.d * self.delta)
        self._previous: tuple[float, float, float, int] | None = None   # t_next, J, F, i
        self._terminal_given = terminal is not None
        self.tightened_constraints: Constraints | None = None
        self.tightening = 0.0
        self._set_up_patterns()

    def set_state_error(self, bound: float, estimate: dict[str, Any] | None = None) -> None:
        """Remark 3.3's term takes e_max (the module docstring), and the QPs keep the
        predicted states in X shrunk by r = e_max max_{s <= (M + d) delta} ||e^{As}||
        (:attr:`tightened_constraints`; rebuilt when r changes).

        Raises
        ------
        InputError
            When the tightened state set is empty (key ``constraints``)."""
        super().set_state_error(bound, estimate)
        has_x = self.constraints.has_state_constraints
        radius = self.state_error * self._state_growth((self.M + self.d) * self.delta) \
            if has_x else 0.0
        if radius == self.tightening:
            return
        constraints = self.constraints
        if radius > 0:
            try:
                constraints = self.constraints.tightened(radius)
            except InputError as exc:
                raise InputError(f"[constraints]' state set shrunk by the estimation error "
                                 f"bound of [estimator] is empty: {exc.message}",
                                 key="constraints") from None
        self.tightened_constraints = constraints if radius > 0 else None
        self.tightening = radius
        old = self.problem
        terminal = old.terminal                 # the given terminal ingredients, kept
        if not self._terminal_given:
            terminal = self.terminal = discrete_terminal(self.model, self.Q, self.R,
                                                         self.delta, constraints)
        self.problem = SampledDataProblem(old.sampled, terminal, self.delta, self.N_p,
                                          constraints, solver=old.solver,
                                          solver_options=old.solver_options)
        self._set_up_patterns()

    def _deviation_gain(self, tau: float) -> float:
        """int_0^tau ||e^{A s}||_2 ds: ||x(tau) - x_nominal(tau)|| <= this * w_max."""
        A = self.model.A
        return float(quad(lambda s: np.linalg.norm(expm(A * s), 2), 0.0, tau, limit=200)[0])

    def _state_growth(self, tau: float) -> float:
        """A bound of max_{s <= tau} ||e^{A s}||_2: e^{max(mu(A), 0) tau} (mu: the logarithmic
        2-norm, :attr:`_log_norm`)."""
        return math.exp(max(self._log_norm, 0.0) * tau)

    @cached_property
    def _log_norm(self) -> float:
        """mu_2(A) = lambda_max((A + A') / 2)."""
        A = self.model.A
        return float(np.linalg.eigvalsh((A + A.T) / 2.0)[-1])

    def _disturbance_term(self, sol: QPSolution, i_prev: int) -> float:
        """Remark 3.3's term L_v w_max, with an estimation error: J_1* is convex, so
        J_1*(x^_k) - J_1*(x_nominal) <= ||grad J_1*(x^_k)|| ||x^_k - x_nominal||, and the
        reported x^_k lies within w_max int_0^tau ||e^{As}|| ds + e_max (1 + max_{s <= tau}
        ||e^{As}||) of the nominal prediction from x^_{k-1}, tau = (i_{k-1} + d) delta
        (e_max: :attr:`state_error`, the estimation error at both reports)."""
        tau = (i_prev + self.d) * self.delta
        gradient = None
        term = 0.0
        if self.w_max > 0:
            if self.L_v is not None:
                term = self.L_v * self.w_max
            else:
                gradient = float(np.linalg.norm(sol.value_gradient()))
                term = gradient * self._growth[i_prev] * self.w_max
        if self.state_error > 0:
            if gradient is None:
                gradient = float(np.linalg.norm(sol.value_gradient()))
            term += gradient * self.state_error * (1.0 + self._state_growth(tau))
        return term

    def reset(self) -> None:
        super().reset()
        self._previous = None

    def _new_session_state(self) -> None:
        """Also the last decision (t_{k+1}, J_{i_k}*, F, i_k) of (3.17)-(3.18) and the
        patterns' QPs of this session."""
        super()._new_session_state()
        self._previous = None
        self._set_up_patterns()

    # ---- the decision ------------------------------------------------------------------------
    def _qp(self, i: int) -> Any:
        return self.problem.qp(i + self.d)

    def _set_up_patterns(self) -> None:
        """Set every pattern's QP up once (index i: pattern i), for the decisions."""
        self._patterns: list[Any] = [None] + [self._qp(i) for i in range(1, self.M + 1)]

    def _decide(self, t: float, x: Array) -> ControlPacket:
        x_start = self._A_d @ x + self._B_d @ self.held_error_input() if self.d else x
        start = t + self.d * self.delta
        sols: dict[int, QPSolution | None] = {}
        unsolved: dict[str, str] = {}
        patterns, record = self._patterns, self.solves.record
        cap = math.inf

        def solve(i: int) -> QPSolution | None:
            """Pattern i's optimum; None when it is infeasible (or, for i > 1, when the solver
            fails: such a pattern is simply not admissible, pattern 1 is guaranteed).  With a
            cost cap (the tighter of the bounds (3.17)-(3.18)) the exact optimum with an active
            terminal constraint is computed only if its lower bound does not already exceed
            the cap."""
            if i in sols:
                return sols[i]
            t0 = perf_counter()
            try:
                sol = patterns[i].solve(x_start, cost_cap=cap)
            except (InfeasibleProblem, SolverFailure) as exc:
                record(perf_counter() - t0)
                if i == 1:
                    raise
                sol = None
                if isinstance(exc, SolverFailure):
                    unsolved[str(i)] = str(exc)
            else:
                record(perf_counter() - t0)
            sols[i] = sol
            return sol

        J1 = solve(1).cost  # type: ignore[union-attr]
        prev = self._previous
        initial = prev is None or abs(t - prev[0]) > 1e-9 * max(1.0, abs(t))
        bound = math.inf
        disturbance_term = 0.0
        gaps: list[int] = []
        if initial:
            i_k = 1
        else:
            _, J_prev, F_prev, i_prev = prev  # type: ignore[misc]
            if self.w_max > 0 or self.state_error > 0:
                disturbance_term = self._disturbance_term(sols[1], i_prev)  # type: ignore[arg-type]
            bound = J_prev - self.gamma * F_prev + disturbance_term
            tol = _TOL * max(1.0, abs(J1))
            cap = min(J1 + self.beta, bound) + tol

            def admissible(i: int) -> bool:
                sol = solve(i)
                return sol is not None and sol.exact and sol.cost <= J1 + self.beta + tol \
                    and sol.cost <= bound + tol

            i_k, gaps = self._select(admissible)
        sol = solve(i_k)
        assert sol is not None
        u = sol.u0
        F = self.problem.stage_cost(x_start, u, i_k + self.d)
        t_next = start + i_k * self.delta
        self._previous = (t_next, sol.cost, F, i_k)
        costs: dict[str, float] = {}
        lower: dict[str, float] = {}
        infeasible: list[int] = []
        for i in sorted(sols):
            s = sols[i]
            if s is None:
                infeasible.append(i)
            else:
                (costs if s.exact else lower)[str(i)] = s.cost
        cert = {"pattern": i_k, "costs": costs, "cost_lower_bounds": lower,
                "infeasible": infeasible, "cost": sol.cost, "stage_cost": F,
                "bound": None if initial else bound,
                "initial": initial, "selection": self.selection,
                "disturbance_term": disturbance_term,
                "terminal_active": sol.terminal_active}
        if self.tightening > 0:
            cert["state_tightening"] = self.tightening
        if unsolved:
            cert["solver_failures"] = unsolved
        if gaps:
            cert["non_prefix_admissible"] = gaps
        holds = None if initial else bool(bound - J1 >= -_TOL * max(1.0, abs(J1)))
        cert["theorem"] = TheoremCheck("Theorem 3.1 (3.18)", holds, J1,
                                       None if initial else bound).as_dict()
        if holds is False:
            cert["theorem_3_1_violation"] = J1 - bound
        hold = (i_k + self.d) * self.delta
        return ControlPacket(t=t, start=start if self.d else None,
                             schedule=SampleAndHold(self.coords.plant_input(u)[None, :],
                                                    np.array([hold])),
                             next_report=ReportAt(t_next), fallback=self.fallback(),
                             certificate=cert)

    def _select(self, admissible: Any) -> tuple[int, list[int]]:
        """(i_k, gaps): the largest i of the prefix {1..i} of admissible patterns (pattern 1 by
        Theorem 3.1 (i)).  ``scan`` evaluates every pattern and also returns the admissible
        patterns beyond the first inadmissible one (empty when Lemma 3.1's prefix structure
        holds numerically, as it must)."""
        if self.selection == "scan":
            ok = [admissible(i) for i in range(1, self.M + 1)]
            first_bad = ok.index(False) if False in ok else self.M
            gaps = [i + 1 for i in range(first_bad, self.M) if ok[i]]
            return max(first_bad, 1), gaps
        lo, hi = 1, self.M          # admissible(lo) is assumed (Theorem 3.1), hi may fail
        while lo < hi:
            mid = (lo + hi + 1) // 2
            if admissible(mid):
                lo = mid
            else:
                hi = mid - 1
        return lo, []

    def covers_disturbance(self, disturbance: Disturbance) -> bool:
        """Remark 3.3's term covers ||w||_2 <= w_max."""
        return disturbance.is_zero or disturbance.two_norm_bound() <= self.w_max * (1 + 1e-9)

    def settings(self) -> dict[str, Any]:
        return {**super().settings(), "M": self.M, "beta": self.beta, "gamma": self.gamma,
                "selection": self.selection, "tau_d": self.tau_d, "delay_steps": self.d,
                "w_max": self.w_max, "state_error": self.state_error,
                "state_tightening": self.tightening,
                "L_v": self.L_v if self.L_v is not None else
                "computed per decision: ||grad J_1*(x_k)|| int_0^{(i+d) delta} ||e^{As}|| ds"}
