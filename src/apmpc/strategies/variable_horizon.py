"""Algorithms 5.1 and 5.2: event- and self-triggered MPC with a shrinking horizon for nonlinear
plants under bounded disturbances (Chapter 5).

At t_k, outside Phi = {x : x'P_f x <= epsilon^2}, the controller solves Problem 5.1: the cost
(5.4) over the horizon

    T_k = T*_{k-1} - alpha Delta_{k-1}     (T_0 given at t_0),

without terminal cost, with the terminal constraint x(t_k + T_k) in Phi_f = {x'P_f x <=
epsilon_f^2} (5.11).  T_k* is the first time the optimal prediction reaches Phi_f (resolved on
the dense output of the prediction, :class:`apmpc.numerics.prediction.DensePrediction`).  The packet
carries u*(.) on [t_k, t_k + T_k*] and the rule for the next report:

* **Algorithm 5.2** (self-triggered): t_{k+1} = t_k + min(Delta_k^min, T_k*) (5.27), with
  Delta_k^min of (5.22).
* **Algorithm 5.1** (event-triggered with intermittent sampling): (a) if T_k* >= Delta_k^min,
  the plant measures x at t_k + m delta_k*, delta_k* = gamma Delta_k^min, and reports at the
  first check where (5.24) or (5.25) fails (the packet carries x*(t_k + m delta_k*) and the
  threshold of (5.24), :class:`apmpc.loop.protocol.PredictionErrorRule`); (b) otherwise t_{k+1} =
  t_k + T_k*.

Inside Phi the local controller takes over (:class:`apmpc.strategies.dual_mode.DualMode`).

Constants: L_phi in the P_f-norm (5.8); lambda_min(Q^_P), Q^_P = P_f^{-1/2} (Q + K'RK)
P_f^{-1/2} (the proof's lambda_min, see docs/thesis-notes.md; with a nonlinear local law, Q alone,
which only lowers it); w^_max = epsilon lambda_min / 4 (Lemma 5.1); w~_max of (5.16) with T_0*,
the T* of the first decision (:meth:`VariableHorizonMPC.calibrate`).  Theorem 5.2 bounds the
time to reach Phi by T_0*/alpha for ||w||_{P_f} <= min(w^_max, w~_max).

**Defaults, from Python as from a scenario file.**  Without ``terminal`` the ingredients are
Lemma 5.1's, certified (decrease 1/2, Phi = {x'Px <= epsilon^2}); alpha defaults to 0.8; an
L_phi not given is bounded soundly (:func:`~apmpc.numerics.lipschitz.chapter5_lipschitz`):
||A||_{P_f} for an LTI plant (on all of R^n, no region), else over the region R_x x U,
``region`` as given, else the state bounds, and on states without finite bounds a box around
x0 and the target (:func:`~apmpc.numerics.lipschitz.constants_region`), fixed by
:meth:`~VariableHorizonMPC.calibrate` (the scenario layer calls it with the scenario's x0) or
else at the first decision from its state.  Until then L_phi is pending, and so are what needs
it: the delay check below and the state tightening of an estimation error bound.
``constants()["how"]`` records whether L_phi was given, the computed bound with its box, and
where the box came from; a decision whose state lies outside the box is marked
``outside_constants_region`` (and the run warns once), since (5.8) holds only inside.

**Delay (tau_d; Remarks 3.2 and 4.4 carried to Chapter 5).**  With a delay bound tau_d the
packet answering the report of t_k starts at s_k = t_k + tau_d, when it has surely arrived.
The controller predicts x^_k = x(s_k) from x(t_k) with the nominal model under what the plant
applies meanwhile -- the rest of the previous packet's u* (:class:`~apmpc.strategies.delay.
SentInputs`; before the first packet, the input the plant holds) -- solves Problem 5.1 from
x^_k and sends u* on [s_k, s_k + T_k*].  The OCPs start s_k - s_{k-1} = t_k - t_{k-1} apart,
so T_k = T*_{k-1} - alpha Delta_{k-1} keeps its form.  The argument, in the chapter's bounds:

1. The true state leaves the nominal prediction from the report on, not from s_k: by the
   Gronwall bound (5.21), ||x(s_k) - x^_k||_{P_f} <= (w / L_phi)(e^{L_phi tau_d} - 1), and so
   ||x(s_k + theta) - x*_k(s_k + theta)||_{P_f} <= (w / L_phi)(e^{L_phi (theta + tau_d)} - 1).
2. A report at s_k + theta starts Problem 5.1 at s_{k+1} = s_k + theta + tau_d from x^_{k+1},
   the nominal prediction from x(s_k + theta) under the same u* as x*_k, so ||x^_{k+1} -
   x*_k(s_{k+1})|| <= e^{L_phi tau_d} ||x(s_k + theta) - x*_k(s_k + theta)||.  Theorem 5.1's
   (5.13)-(5.14) at s_{k+1} (what :class:`~apmpc.loop.faults.TheoremCheck` checks, at x^_{k+1})
   hold if the plant's error at its report obeys (5.19) with T_k* + tau_d,
   ||x - x*_k||_{P_f} <= (eps - eps_f) e^{-L_phi (T_k* + tau_d)}, and (5.20) with
   theta + tau_d <= T_k*.
3. Claim (iii) of Theorem 5.1's proof carries that deviation to s_k + T_k*: its bound gains
   the same factor e^{L_phi tau_d}, so (5.15) needs ||w||_{P_f} <= w~_max(tau_d), (5.16) with
   T_0* + tau_d: w~_max(tau_d) = w~_max e^{-L_phi tau_d}.

So the delayed scheme is the thesis's with the plant's error thresholds read at T_k* + tau_d
and T_0* read as T_0* + tau_d:

* (5.16): :attr:`~VariableHorizonMPC.w_tilde_max` is w~_max(tau_d) (and with it Theorem 5.2's
  bound min(w^_max, w~_max(tau_d)), :meth:`~VariableHorizonMPC.disturbance_bound`).
* (5.22) with T_0* + tau_d and T_k* + tau_d is (5.22) itself (only T_0* - T_k* enters, and
  w~_max(tau_d) e^{L_phi tau_d} = w~_max); Delta_k^min now bounds the interval between OCP
  starts, theta + tau_d.
* Algorithm 5.1: delta_k* = gamma (Delta_k^min - tau_d), so that the first check plus tau_d
  stays within Delta_k^min; (5.24) with T_k* + tau_d and w~_max(tau_d), i.e. e^{-L_phi tau_d}
  times the threshold without delay; (5.25) (m + 1) delta_k* + tau_d <= T_k*, M =
  floor((T_k* - tau_d) / delta_k*) checks (none: a report at s_k + T_k* - tau_d, whose OCP
  interval T_k* <= Delta_k^min is feasible).  The plant checks x(s_k + m delta_k*) against the
  packet's x*_k(s_k + m delta_k*), from the packet's start.
* Case (b) of Algorithm 5.1 becomes T_k* + tau_d < Delta_k^min; it and (5.27) keep their
  report at t_k + T_k* = s_k + T_k* - tau_d, so that the next packet starts when u* ends.
  There x*_k(s_k + T_k*) is on the boundary of Phi_f, and by 1. and 2. ||x^_{k+1} -
  x*_k(s_k + T_k*)|| + (w / L_phi)(e^{L_phi tau_d} - 1) <= (w / L_phi)(e^{L_phi (T_k* +
  tau_d)} - 1) <= (eps - eps_f) / 2 ((5.22) with T_k* + tau_d < Delta_k^min and w <=
  w~_max(tau_d)): the dual mode's test below passes and kappa takes over in Phi.  Only when
  T_k* < tau_d (no report can leave tau_d of u*; then T_k* + tau_d < 2 tau_d <= Delta_k^min)
  the report comes at the end of u*, s_k + T_k*, where the true state is in Phi by the same
  bound; the plant applies its fallback kappa until the local packet starts tau_d later, and
  Lemma 5.1 keeps x in Phi.
* The dual mode: kappa takes over at s_k, so the controller switches when x(s_k) is surely in
  Phi: the plant already runs kappa (its last schedule has ended) and x(t_k) is in Phi, or
  ||x^_k||_{P_f} <= max(eps_f, eps - (w / L_phi)(e^{L_phi tau_d} - 1)) with w Theorem 5.2's
  bound (w^_max alone before T_0* is known).  Problem 5.1 is then never posed inside Phi_f,
  and T_k* > 0 (Remark 5.2).  Over the network (``local_mode = "network"``) kappa(x^_k) is
  held from s_k until the next packet starts, delta_l + tau_d.
* Theorem 5.2: T_k* <= T_0* - alpha (t_k - t_0) as before, so the last MPC decision comes
  before t_0 + T_0*/alpha and x is in Phi by T_0*/alpha + tau_d (``convergence_bound``).

The constructor (or, with L_phi pending, :meth:`~VariableHorizonMPC.calibrate` or the first
decision) refuses (``InputError``, key ``tau_d``) tau_d >= T_0 and 2 tau_d > Delta^min at
T_k* = T_0*, (1 / L_phi) ln(1 + 2 L_phi (eps - eps_f) / (lambda_min (1 - alpha) eps_f)), the
smallest Delta_k^min of a run: in case (a) T_k* >= Delta_k^min - tau_d must leave tau_d of u*
after the last report, T_k* >= tau_d.  With tau_d = 0 every decision is the
thesis's, unchanged.

**Estimated states (output feedback).**  Problem 5.1 as printed has no state constraints; this
implementation imposes [constraints]' X at the OCP's nodes 1..N.  When the reports are
estimates within e_max (2-norm) of the true states (:meth:`~VariableHorizonMPC.
set_state_error`), those rows are X shrunk by the ball of radius

    r = e_max g(T_0 + tau_d),

g(tau) a bound of how far two solutions of the nominal model under the same input drift apart
over tau, relative to their start (:meth:`~VariableHorizonMPC.deviation_growth`: (5.8) with the
Gronwall-Bellman inequality, as in the proof of Theorem 5.1, gives sqrt(lambda_max(P_f) /
lambda_min(P_f)) e^{L_phi tau} in the 2-norm; an LTI plant has ||e^{As}|| <= e^{max(mu_2(A), 0)
s} too, and the smaller is used).  Why T_0 + tau_d: the true state x(t_k) and the estimate x^_k
receive the same inputs from t_k on, the plant follows u*_k from s_k = t_k + tau_d until the
next packet starts, at most T_k* later ((5.20), (5.25)), and T_k* <= T_k <= T_0 at every decision
(T_k = T*_{k-1} - alpha Delta_{k-1} < T*_{k-1}, and a restart uses T_0).  T_0* would be smaller,
but it is known only after the first OCP, which is solved on the tightened set, and a restart
may exceed it.  So with w = 0 and the error bound holding, the true state at every node of the
OCP that u*_k is applied over lies within r of a point of X - B(r): it is in X.  Phi and Phi_f
shrink by one factor, when needed, until Phi lies inside X - B(r) (the largest such level,
closed form per row): the estimate is then in X - B(r) when kappa takes over, so the true state
is in X (r >= e_max); w^_max, w~_max, Delta_k^min and the delay check follow the shrunk epsilon,
epsilon_f, and T_0* is recomputed on the tightened problem when the strategy was calibrated.
Not covered: a disturbance (it adds (w / L_phi)(e^{L_phi (theta + tau_d)} - 1) in the
P_f-norm, which r does not include), the instants between the OCP's nodes (not constrained
without noise either), kappa's phase after the switch (kappa acts on the estimate; Lemma 5.1
with the estimation error as a disturbance is not checked), and the runs in which an opted-in
chance bound fails (probability p over the run).  The conservatism is that of (5.8): with
L_phi T_0 = 4 the factor is e^4 = 55, and a tightening that empties X (or leaves the origin
out of it) is refused.
"""

from __future__ import annotations

import dataclasses
import math
from abc import abstractmethod
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, cast

import numpy as np
import scipy.linalg
from numpy.typing import ArrayLike

from .._validation import (
    Array,
    as_vector,
    choice,
    in_interval,
    positive_scalar,
)
from ..errors import InfeasibleProblem, InputError
from ..loop.faults import TheoremCheck
from ..loop.protocol import (
    ControlPacket,
    GridTrajectory,
    PredictionErrorRule,
    ReportAt,
    SampleAndHold,
)
from ..loop.strategy import DelayMixin, FloorMixin, Problem
from ..models import LinearModel, NonlinearModel
from ..models.constraints import Constraints
from ..numerics.estimation import _log_norm
from ..numerics.feasibility_thresholds import delta_min, w_tilde_max
from ..numerics.lipschitz import chapter5_lipschitz, constants_region
from ..numerics.prediction import DensePrediction
from ..numerics.terminal import (
    TerminalIngredients,
    _level_for_constraints,
    continuous_terminal,
)
from ..ocp.nonlinear import ContinuousOCP, OCPSolution, Parametrization
from .delay import Prediction, SentInputs
from .dual_mode import DualMode, DualModeStrategy

THEOREM_5_1 = ("Theorem 5.1 (5.13)-(5.14): ||x_k - x*_(k-1)(t_k)||_(P_f) <= (eps - eps_f) "
               "e^(-L_phi T*_(k-1)), Delta_(k-1) <= T*_(k-1)")
"""The name of every MPC decision's theorem check."""

# the tolerance of the check (5.13): the OCP's prediction and the NLP's solution are accurate to
# a tolerance (those of :class:`apmpc.numerics.value_bounds.DecreaseCheck`)
_RTOL, _ATOL = 1e-6, 1e-9


@dataclass
class _Decision:
    """What the next decision needs from this one."""

    t: float
    T_star: float
    prediction: DensePrediction
    solution: OCPSolution


class VariableHorizonMPC(DelayMixin, DualModeStrategy):
    """What Algorithms 5.1 and 5.2 share: Problem 5.1 with the shrinking horizon, T_k*,
    Delta_k^min (5.22) and the constants of Theorem 5.2.  The algorithms differ only in the
    rule for the next report (:meth:`_next_report`): use :class:`IntermittentEventMPC`
    (Algorithm 5.1) or :class:`SelfTriggeredVariableHorizonMPC` (Algorithm 5.2).

    Parameters
    ----------
    model : LinearModel, NonlinearModel or control.StateSpace
        The plant phi(x, u) of (5.1) (not necessarily input-affine; a continuous-time
        python-control ``StateSpace``, :func:`apmpc.from_control`).
    Q, R : array_like
        Stage cost of (5.4).
    T0 : float
        The initial horizon T_0 (x(t_0) must be able to reach Phi_f within it).
    delta : float
        The OCP grid at t_0: the horizon T_k is split into N = round(T_0 / delta) intervals,
        so the grid refines as T_k shrinks.
    constraints : Constraints
        Input bounds U (5.10) (and state bounds at the nodes).
    terminal : TerminalIngredients, optional
        P_f, K and Phi = {x'P_f x <= epsilon^2} (``level`` = epsilon^2), Phi_f (``level_f`` =
        epsilon_f^2), Lemma 5.1.  Default: Lemma 5.1's, certified
        (:func:`~apmpc.numerics.terminal.continuous_terminal` with its defaults, decrease 1/2
        and Phi = {x'Px <= epsilon^2}, the largest certified epsilon, epsilon_f = epsilon / 2).
    alpha : float
        Horizon shrinking factor, 0 < alpha < 1 (default 0.8).
    L_phi : float, optional
        Lipschitz constant of phi in the P_f-norm (5.8).  Default: bounded soundly
        (:func:`~apmpc.numerics.lipschitz.chapter5_lipschitz`), ||A||_{P_f} for an LTI plant,
        else over ``region`` x U, as a scenario file does.
    region : dict or (x_min, x_max), optional
        The state box R_x of the bounded L_phi (error coordinates; not needed for an LTI
        plant).  Default (:func:`~apmpc.numerics.lipschitz.constants_region`): the state
        bounds, and on states without finite bounds a box around x0 and the target, fixed by
        :meth:`calibrate` or else at the first decision from its state (the delay check waits
        for it too).  ``constants()["how"]`` states the box and where it came from; a
        decision whose state lies outside it is marked ``outside_constants_region``.
    lambda_min : float, optional
        lambda_min(Q^_P), computed from Q, R, K and P_f when not given.
    local_mode, delta_l, local_law
        The dual mode (Remark 4.1's two options; see :class:`DualMode`).
    parametrization : {"linear", "hold"}
        The OCP's input between grid points; the plant applies exactly that trajectory.
    tau_d : float
        Delay bound compensated by prediction (0: none; see the module docstring), with
        tau_d < T_0 and 2 tau_d <= Delta^min at T_k* = T_0*.
    ocp_options : dict
        Passed to :class:`ContinuousOCP` (substeps, solver, solver_options).
    progress : callable, optional
        ``progress(message)`` before L_phi is bounded (interval branch and bound).

    Raises
    ------
    InputError
        Key ``region`` for a region that is malformed or does not hold x0, ``tau_d`` for a
        delay bound the scheme does not keep its guarantee under (at construction, or once
        L_phi is bounded over the default box).
    """

    def __init__(self, model: LinearModel | NonlinearModel | Any, Q: ArrayLike, R: ArrayLike,
                 *, T0: float, delta: float, constraints: Constraints,
                 terminal: TerminalIngredients | None = None, alpha: float = 0.8,
                 L_phi: float | None = None, region: Any = None,
                 lambda_min: float | None = None, local_mode: str = "plant",
                 delta_l: float | None = None, local_law: Any = None,
                 parametrization: str = "linear", tau_d: float = 0.0,
                 ocp_options: dict[str, Any] | None = None,
                 progress: Callable[[str], None] | None = None):
        super().__init__()
        problem = self._adopt(Problem.build(model, Q, R, constraints, terminal, Q_definite=True,
                                            who="Algorithms 5.1 and 5.2"))
        model = self.model
        self.T0 = positive_scalar(T0, "T0")
        self.delta = positive_scalar(delta, "delta")
        if self.delta > self.T0:
            raise InputError("must not exceed T0", key="delta")
        self.base_interval = self.delta
        self.alpha = in_interval(alpha, "alpha", 0.0, 1.0, closed="()")
        given_L = None if L_phi is None else positive_scalar(L_phi, "L_phi", allow_zero=True)
        constraints = self.constraints
        # Lemma 5.1's by default (decrease 1/2, x'Px <= eps^2)
        terminal = (problem.terminal or continuous_terminal(model, self.Q, self.R, constraints)
                    ).with_phi_f()
        self._set_terminal(terminal, DualMode(terminal, local_mode,
                                              delta_l if delta_l is not None else self.delta,
                                              local_law))
        self.lambda_min = (self._lambda_min() if lambda_min is None else
                           positive_scalar(lambda_min, "lambda_min"))
        self._take_delay(tau_d)
        self.parametrization = cast(Parametrization, choice(parametrization, "parametrization",
                                                            ("linear", "hold")))
        self.intervals = max(1, round(self.T0 / self.delta))
        self._ocp_options = dict(ocp_options or {})
        self._untightened = terminal             # Phi before any tightening (set_state_error)
        self.tightening = 0.0
        self.ocp = self._build_ocp(constraints, terminal)
        self._f = model.casadi_function
        self._prev: _Decision | None = None
        self._calibration: tuple[Array, OCPSolution] | None = None
        self._calibrated_at: Array | None = None      # the error x0 - x_s calibrated at
        self.T0_star: float | None = None
        self._restarting = False
        self._sent = SentInputs()
        self._predict = Prediction(model)
        self._kappa = False                # the last packet handed the plant to kappa
        # L_phi (5.8): given, or bounded over the region (pending while the region waits for x0)
        self.progress = progress
        self.region_given = region
        self.region = None
        self.L_phi: float | None = None
        self.constants_record: dict[str, Any] = {"given": [] if given_L is None else ["L_phi"]}
        box = constants_region(constraints, terminal, region=region)   # None: waits for x0
        if given_L is not None:
            self._settle(given_L)
        elif isinstance(model, LinearModel):
            self._bound(None)
        elif box is not None:
            self._bound(box)
        else:
            self.constants_record["region"] = (
                "pending: a box around x0 and the target, fixed by calibrate(x0) or the first "
                "decision")

    # ---- constants -------------------------------------------------------------------------
    @property
    def pending(self) -> bool:
        """L_phi waits for the initial state: a box around it is its region
        (:meth:`calibrate`)."""
        return self.L_phi is None

    @property
    def _L(self) -> float:
        """L_phi, for the conditions that are evaluated once it is settled."""
        assert self.L_phi is not None, "L_phi is pending"
        return self.L_phi

    @property
    def _T0(self) -> float:
        """T_0*, for the conditions that are evaluated once it is known."""
        assert self.T0_star is not None, "T_0* is not known yet"
        return self.T0_star

    def _bound(self, box: dict[str, Any] | None) -> None:
        """Bound L_phi over the state box R_x (``box``, from :func:`constants_region`; None for
        an LTI plant, whose ||A||_{P_f} holds on R^n) and settle it."""
        if self.progress is not None and box is not None:
            self.progress("bounding L_phi of (5.8) over the region (interval branch and bound)")
        computed = chapter5_lipschitz(self.model, self._untightened.P, self.constraints, box)
        self.region = box
        self.constants_record |= {
            "computed": computed,
            "region": "not needed: an LTI plant, ||A||_(P_f) bounds phi on R^n" if box is None
            else box["source"]}
        self._settle(computed["L_phi"])

    def _settle(self, L_phi: float) -> None:
        """Fix L_phi; then the checks and the tightening that need it: the delay check, and X
        shrunk by a state error bound set while L_phi was pending."""
        self.L_phi = L_phi
        self._check_delay(self.tau_d)
        if self.state_error > 0:
            self._tighten()

    def _settle_at(self, e: Array) -> None:
        """At the initial error state e: bound a pending L_phi over the box around e and the
        target, or check that a given region holds e."""
        if self.pending:
            self._bound(constants_region(self.constraints, self._untightened, x0=e))
        elif self.region_given is not None:
            constants_region(self.constraints, self._untightened, region=self.region_given,
                             x0=e)

    def _lambda_min(self) -> float:
        """lambda_min(P_f^{-1/2} (Q + K'RK) P_f^{-1/2}) (Q alone without a gain K)."""
        K = self.terminal.K
        M = self.Q if K is None or self.dual.local_law is not None else self.Q + K.T @ self.R @ K
        return float(scipy.linalg.eigh(M, self.terminal.P, eigvals_only=True)[0])

    @property
    def w_hat_max(self) -> float:
        """Lemma 5.1: Phi is invariant under kappa for ||w||_{P_f} <= epsilon lambda_min / 4."""
        return self.eps * self.lambda_min / 4.0

    @property
    def w_tilde_max(self) -> float | None:
        """(5.16) with T_0* + tau_d (w~_max(tau_d), see the module docstring), known once T_0*
        is (after :meth:`calibrate` or the first decision)."""
        if self.T0_star is None:
            return None
        return w_tilde_max(self.lambda_min, self._L, self.T0_star + self.tau_d, self.alpha,
                           self.eps_f)

    @property
    def _w_tilde(self) -> float:
        """:attr:`w_tilde_max`, for the conditions that are evaluated once T_0* is known."""
        return w_tilde_max(self.lambda_min, self._L, self._T0 + self.tau_d, self.alpha,
                           self.eps_f)

    def _check_delay(self, tau_d: float) -> float:
        """tau_d if the scheme keeps its guarantee under it (the module docstring's refusal)."""
        if tau_d == 0:
            return tau_d
        # (5.22) at T_k* = T_0*, the smallest Delta_k^min of a run (independent of T_0*)
        smallest = delta_min(self._L, self.eps, self.eps_f, self.lambda_min, self.alpha,
                             0.0, 0.0)
        largest = min(smallest / 2.0, self.T0)
        if tau_d >= self.T0 or 2.0 * tau_d > smallest:
            why = (f"needs tau_d < T0 = {self.T0:g}" if tau_d >= self.T0 else
                   f"needs 2 tau_d <= Delta^min(T_0*) = {smallest:.4g} of (5.22) (the last "
                   "report must leave tau_d of u* for the next packet)")
            raise InputError(f"tau_d = {tau_d:g} {why}; the largest tau_d it takes is "
                             f"{largest:.4g}" + (" (exclusive)" if largest == self.T0 else ""),
                             key="tau_d")
        return tau_d

    def _growth(self, tau: float) -> float:
        """(5.21) over tau from a known state, (w / L_phi)(e^{L_phi tau} - 1), with w Theorem
        5.2's disturbance bound min(w^_max, w~_max(tau_d)) (w^_max before T_0* is known)."""
        w = self.w_hat_max if self.T0_star is None else min(self.w_hat_max, self._w_tilde)
        L = self._L
        return w * math.expm1(L * tau) / L if L > 0 else w * tau

    def calibrate(self, x0: ArrayLike) -> float:
        """Solve Problem 5.1 at t_0 from the plant state x0 (its error x0 - x_s about a target;
        with a delay bound, from its prediction x(t_0 + tau_d)) and return T_0* (which fixes
        w~_max (5.16) and the convergence-time bound T_0*/alpha of Theorem 5.2).  First, when
        neither L_phi, ``region`` nor finite state bounds give it, L_phi is bounded over a box
        around x0 and the target (:func:`~apmpc.numerics.lipschitz.constants_region`; then the
        delay check); a given region is checked to hold x0.  Without this call the first
        decision does it from its own state.  The scenario layer calls it while building.

        Raises
        ------
        InputError
            Key ``region`` when a given region does not hold x0, ``tau_d`` when the delay
            check fails with the L_phi bounded here."""
        e = as_vector(x0, "x0", self.model.n) - self.coords.x_s
        self._settle_at(e)
        return self._calibrate(e)

    def _calibrate(self, error: Array) -> float:
        """:meth:`calibrate` from the error x0 - x_s."""
        self._calibrated_at = error.copy()
        x0 = self._predicted(0.0, error)
        self.ocp.reset()
        sol = self.ocp.solve(x0, horizon=self.T0)
        self.ocp.reset()
        self.T0_star = DensePrediction(sol, self._f).first_entry(self.terminal.P,
                                                                 self._level_f)
        self._calibration = (x0.copy(), sol)
        return self.T0_star

    # ---- output feedback: X tightened by the estimation error -------------------------------
    def _set_terminal(self, terminal: TerminalIngredients, dual: DualMode) -> None:
        """Phi, Phi_f (epsilon, epsilon_f) and the dual mode on them."""
        assert terminal.level_f is not None          # with_phi_f()
        self.terminal, self.dual, self._level_f = terminal, dual, terminal.level_f
        self.eps, self.eps_f = math.sqrt(terminal.level), math.sqrt(terminal.level_f)

    def _build_ocp(self, constraints: Constraints, terminal: TerminalIngredients
                   ) -> ContinuousOCP:
        """Problem 5.1 with the state rows of ``constraints`` and the terminal set Phi_f of
        ``terminal``."""
        return ContinuousOCP(self.model, self.Q, self.R, None, horizon=self.T0,
                             intervals=self.intervals, constraints=constraints,
                             terminal_level=terminal.level_f, terminal_weight=terminal.P,
                             parametrization=self.parametrization, **self._ocp_options)

    def deviation_growth(self, tau: float) -> float:
        """g(tau) >= ||x(s) - x'(s)||_2 / ||x(0) - x'(0)||_2 for s <= tau, two solutions of the
        nominal model under the same input: (5.8) and the Gronwall-Bellman inequality in the
        P_f-norm give sqrt(lambda_max(P_f) / lambda_min(P_f)) e^{L_phi tau} in the 2-norm; an
        LTI plant also has ||e^{A s}||_2 <= e^{max(mu_2(A), 0) s} (mu_2 the logarithmic 2-norm),
        and the smaller of the two is used."""
        lam = np.linalg.eigvalsh(self.terminal.P)
        growth = math.sqrt(lam[-1] / lam[0]) * math.exp(self._L * tau)
        if isinstance(self.model, LinearModel):
            growth = min(growth, math.exp(max(_log_norm(self.model.A), 0.0) * tau))
        return growth

    def set_state_error(self, bound: float, estimate: dict[str, Any] | None = None) -> None:
        """Output feedback (the module docstring's "Estimated states"): Problem 5.1's state
        rows become X shrunk by the ball of radius r = e_max g(T_0 + tau_d)
        (:meth:`deviation_growth`, :meth:`~apmpc.models.constraints.Constraints.tightened`;
        :attr:`tightened_constraints`, :attr:`tightening`), Phi and Phi_f shrink by one
        factor until Phi lies inside that set, and T_0* is recomputed on the new problem when
        the strategy was calibrated.  Rebuilt only when r changes.

        Raises
        ------
        InputError
            When the shrunk state set is empty or leaves the origin out (key
            ``constraints``, as Algorithm 3.1's; the message names the estimator's bound, which
            with the noise and ``initial_error`` sets e_max), or Problem 5.1 on it is
            infeasible at the calibrated x0 (key ``T0``).  While L_phi is pending
            (:attr:`pending`) the tightening waits for it."""
        super().set_state_error(bound, estimate)
        if not self.pending:
            self._tighten()

    def _tighten(self) -> None:
        """:meth:`set_state_error`'s tightening for :attr:`state_error`, with L_phi known."""
        X, terminal = self.constraints, self._untightened
        radius = (self.state_error * self.deviation_growth(self.T0 + self.tau_d)
                  if X.has_state_constraints else 0.0)
        if radius == self.tightening:
            return
        what = (f"[constraints]' state set shrunk by r = {radius:.4g} (the estimation error "
                f"bound e_max = {self.state_error:.4g} of [estimator], grown over T_0 + tau_d)")
        tightened = X
        if radius > 0:
            try:
                tightened = X.tightened(radius)
                cap, _ = _level_for_constraints(None, terminal.P, tightened)
            except InputError as exc:
                raise InputError(f"{what} is empty or leaves the origin out: {exc.message}",
                                 key="constraints") from None
            if cap < terminal.level:
                assert terminal.level_f is not None      # with_phi_f()
                factor = cap / terminal.level
                terminal = dataclasses.replace(
                    terminal, level=cap, level_f=terminal.level_f * factor,
                    certificate={**terminal.certificate, "shrunk_for_estimation": {
                        "level": terminal.level, "level_f": terminal.level_f,
                        "factor": factor, "state_tightening": radius}})
        self.tightened_constraints = tightened if radius > 0 else None
        self.tightening = radius
        d = self.dual
        self._set_terminal(terminal, DualMode(terminal, d.local_mode, d.delta_l, d.local_law))
        self._check_delay(self.tau_d)
        self.ocp = self._build_ocp(tightened, terminal)
        self._prev, self._calibration = None, None
        if self._calibrated_at is None:
            self.T0_star = None
            return
        try:
            self._calibrate(self._calibrated_at)
        except InfeasibleProblem as exc:
            raise InputError(f"Problem 5.1 is infeasible at x0 on {what} ({exc}); x0 must "
                             "reach Phi_f within T0 inside it: try a longer T0, or a smaller "
                             "estimation error bound", key="T0") from None

    def disturbance_bound(self, norm: str) -> float:
        """min(w^_max, w~_max) of Theorem 5.2, as a bound in ``norm`` ("P", "2" or "inf")
        that implies ||w||_{P_f} <= min(w^_max, w~_max)."""
        if self.T0_star is None:
            raise InputError("needs T_0*: calibrate the strategy at x0 first (calibrate(x0))",
                             key="x0")
        b = min(self.w_hat_max, self._w_tilde)
        if norm == "P":
            return b
        lam_max = float(np.linalg.eigvalsh(self.terminal.P)[-1])
        b2 = b / math.sqrt(lam_max)            # ||w||_P <= sqrt(lam_max) ||w||_2
        return b2 if norm == "2" else b2 / math.sqrt(self.model.n)

    def Delta_min(self, T_star: float) -> float:
        """Delta_k^min of (5.22) for T_k* = T_star."""
        return delta_min(self._L, self.eps, self.eps_f, self.lambda_min, self.alpha,
                         self._T0, T_star)

    def feasibility_threshold(self, T_star: float) -> float:
        """The right-hand side of (5.13), (epsilon - epsilon_f) e^{-L_phi T_k*}."""
        return (self.eps - self.eps_f) * math.exp(-self._L * T_star)

    def _predicted(self, t: float, x: Array) -> Array:
        """x^ = x(t + tau_d) from the error x = x(t) under the inputs the plant applies
        meanwhile (the module docstring); x itself without a delay bound."""
        if not self.tau_d:
            return x
        held = self.held_error_input()
        return self._predict(x, self._sent.pieces(t, t + self.tau_d, held))

    # ---- the loop --------------------------------------------------------------------------
    def reset(self) -> None:
        super().reset()
        self.ocp.reset()
        self._prev = None
        self._restarting = False
        self._sent.reset()
        self._kappa = False

    def restart(self) -> None:
        """After a failure: Problem 5.1 again with T_0 from the current state; the run's T_0*
        (and with it w~_max and the bound T_0*/alpha) stays that of t_0, and the decision
        records its own bound t + T*/alpha (Theorem 5.2 applied from the restart)."""
        self.reset()
        self._restarting = True

    def _decide(self, t: float, x: Array) -> ControlPacket:
        if self.pending:
            self._settle_at(x)
        x_hat = self._predicted(t, x)
        local = self._local(t, x, x_hat)
        if local is not None:
            self._kappa = True
            return local
        cert: dict[str, Any] = {}
        prev = self._prev
        if prev is None:
            T_k = self.T0
            cert["initial"] = True
            cert["theorem"] = TheoremCheck(THEOREM_5_1, None).as_dict()
            cal = self._calibration
            if cal is not None and np.array_equal(cal[0], x_hat):   # solved there by calibrate
                self.ocp.warm_start(cal[1], 0.0, horizon=T_k)
        else:
            Delta = t - prev.t                    # = s_k - s_(k-1), the OCPs' starts
            T_k = prev.T_star - self.alpha * Delta
            e = x_hat - prev.prediction.at(Delta)
            error = math.sqrt(max(float(e @ self.terminal.P @ e), 0.0))
            bound = self.feasibility_threshold(prev.T_star)
            holds = bool(error <= bound * (1 + _RTOL) + _ATOL
                         and Delta <= prev.T_star * (1 + 1e-12))
            cert["theorem_5_1"] = {"error": error, "bound": bound, "interval": Delta,
                                   "previous_T_star": prev.T_star, "holds": holds}
            cert["theorem"] = TheoremCheck(THEOREM_5_1, holds, error, bound).as_dict()
            if T_k <= 0:
                raise InfeasibleProblem(f"the horizon T_k = {T_k:.4g} is not positive "
                                        "(Delta_(k-1) > T*_(k-1) / alpha)")
            self.ocp.warm_start(prev.solution, Delta, horizon=T_k)
        with self.solves.timed():
            sol = self.ocp.solve(x_hat, horizon=T_k)
        pred = DensePrediction(sol, self._f)
        T_star = pred.first_entry(self.terminal.P, self._level_f)
        if prev is None and self._restarting and self.T0_star is not None:
            cert |= {"restart": True,
                     "restart_bound": t + self.tau_d + T_star / self.alpha}
            self._restarting = False
        elif prev is None and (self._calibration is None
                               or not np.array_equal(self._calibration[0], x_hat)):
            self.T0_star = T_star
            self._calibration = (np.asarray(x_hat, float).copy(), sol)
        Dmin = self.Delta_min(T_star)
        self._prev = _Decision(t, T_star, pred, sol)
        cert |= {"horizon": T_k, "time_to_terminal": T_star, "delta_min": Dmin,
                 "cost": sol.cost, "status": sol.status, "iterations": sol.iterations}
        if self.tightening > 0:
            cert["state_tightening"] = self.tightening
        if self.outside_constants_region(t, x, "L_phi of (5.8)"):
            cert["outside_constants_region"] = True
        rule = self._next_report(t, T_star, Dmin, pred, cert)
        schedule = self._schedule(sol, T_star)
        start = None
        if self.tau_d:
            start = t + self.tau_d
            cert |= {"start": start, "predicted_state": self.coords.plant_state(x_hat).tolist()}
            self._sent.sent(start, self._error_schedule(schedule), self.held_error_input())
        self._kappa = False
        return ControlPacket(t=t, start=start, schedule=schedule, next_report=rule,
                             fallback=self.fallback(), certificate=cert)

    def _local(self, t: float, x: Array, x_hat: Array) -> ControlPacket | None:
        """The dual mode's packet when kappa may take over at t_k + tau_d (the module
        docstring; without a delay bound, when x(t_k) is in Phi), else None."""
        if not self.tau_d:
            return self.local_packet(t, x)
        prev = self._prev
        under_kappa = self._kappa or (prev is not None
                                      and t >= prev.t + self.tau_d + prev.T_star - 1e-9)
        if under_kappa and self.dual.contains(x):
            state = x                            # Lemma 5.1: kappa keeps x in Phi
        else:
            radius = max(self.eps_f, self.eps - self._growth(self.tau_d))
            if float(x_hat @ self.terminal.P @ x_hat) > radius * radius:
                return None
            state = x_hat
        local = self.dual.packet(t, state, self)
        local.certificate["start"] = t + self.tau_d
        sched, rule = local.schedule, local.next_report
        if isinstance(sched, SampleAndHold):     # kappa over the network: report delta_l after
            # the start, hold until the next packet starts tau_d later
            sched = SampleAndHold(sched.values, np.array([self.dual.delta_l + self.tau_d]))
            rule = ReportAt(t + self.tau_d + self.dual.delta_l)
        return dataclasses.replace(local, start=t + self.tau_d, schedule=sched,
                                   next_report=rule)

    def _error_schedule(self, schedule: GridTrajectory) -> GridTrajectory:
        """A packet's schedule in the error coordinates of the prediction."""
        return GridTrajectory(schedule.times, self.coords.error_input(schedule.values),
                              schedule.interpolation)

    @abstractmethod
    def _next_report(self, t: float, T_star: float, Dmin: float, pred: DensePrediction,
                     cert: dict[str, Any]) -> ReportAt | PredictionErrorRule:
        """The rule for the next report after the decision at ``t`` with T_k* = ``T_star``,
        Delta_k^min = ``Dmin`` and the optimal prediction ``pred`` (what it records goes into
        the decision's certificate ``cert``)."""

    @abstractmethod
    def _rule_settings(self) -> dict[str, Any]:
        """The parameters of the next-report rule, for :meth:`settings`."""

    def _schedule(self, sol: OCPSolution, T_star: float) -> GridTrajectory:
        """u*(.) on [0, T_k*] (the OCP's nodes up to T_k* and T_k* itself)."""
        nodes = sol.nodes[sol.nodes < T_star - 1e-12]
        times = np.append(nodes, T_star)
        return GridTrajectory(times, self.coords.plant_input(np.atleast_2d(sol.input_at(times))),
                              "linear" if self.parametrization == "linear" else "hold")

    # ---- reporting -------------------------------------------------------------------------
    def settings(self) -> dict[str, Any]:
        return {"name": self.name, "T0": self.T0, "delta": self.delta,
                "intervals": self.intervals, "alpha": self.alpha, "tau_d": self.tau_d,
                **self._rule_settings(),
                "parametrization": self.parametrization, **self.dual.settings(),
                "solver": self.ocp.solver_name, "constraints": self.constraints.as_dict(),
                "state_error": self.state_error, "state_tightening": self.tightening}

    def constants(self) -> dict[str, Any]:
        """L_phi, lambda_min, w^_max, w~_max (with tau_d), T_0* and the bound T_0*/alpha
        (+ tau_d) of Theorem 5.2, and how L_phi was obtained (``how``: ``given``, the
        ``computed`` bound with its box, and ``region``, where the box came from)."""
        return {"L_phi": self.L_phi, "lambda_min": self.lambda_min, "epsilon": self.eps,
                "epsilon_f": self.eps_f, "w_hat_max": self.w_hat_max,
                "w_tilde_max": self.w_tilde_max, "T0_star": self.T0_star, "tau_d": self.tau_d,
                "convergence_bound": (None if self.T0_star is None
                                      else self.T0_star / self.alpha + self.tau_d),
                "how": self.constants_record}

    def infeasible_start_hint(self) -> tuple[str, str]:
        return "T0", "x0 must reach Phi_f within T0: try a longer T0"


class IntermittentEventMPC(VariableHorizonMPC):
    """Algorithm 5.1 (event-triggered strategy via intermittent sampling).

    Parameters
    ----------
    gamma : float
        delta_k* = gamma Delta_k^min, 0 < gamma <= 1: the period of the plant's checks of
        (5.24)-(5.25).
    **shared
        The parameters of :class:`VariableHorizonMPC`.
    """

    name = "intermittent-event"

    def __init__(self, *args: Any, gamma: float = 0.5, **shared: Any):
        self.gamma = in_interval(gamma, "gamma", 0.0, 1.0, closed="(]")
        super().__init__(*args, **shared)

    def event_threshold(self, T_star: float, check: float) -> float:
        """The right-hand side of (5.24) for T_k* and delta_k*.

        (5.23) bounds the disturbance's contribution over one check by w~_max / L_phi
        (e^{L_phi delta_k*} - 1); (5.24) as printed drops the 1 / L_phi, which is sound only
        for L_phi >= 1.  The term used is w~_max max(1, 1/L_phi) (1 - e^{-L_phi delta_k*}):
        the printed one for L_phi >= 1, the one (5.23) gives below (w~_max delta_k* as
        L_phi -> 0).  With a delay bound both terms are read at T_k* + tau_d and T_0* + tau_d
        (the module docstring): the threshold is e^{-L_phi tau_d} times the one without
        delay.  With estimated reports (:attr:`state_error` e_max > 0) the threshold is
        lowered by sqrt(lambda_max(P_f)) e_max, so that a check that passes on the estimate also
        passes on the true state.
        """
        L = self._L
        w_tilde = self._w_tilde                          # (5.16) with the run's T_0* + tau_d
        decay = -math.expm1(-L * check)                  # 1 - e^{-L delta}
        w_term = w_tilde * (decay if L >= 1.0 else (decay / L if L > 0.0 else check))
        threshold = self.feasibility_threshold(T_star + self.tau_d + check) - w_term
        if self.state_error > 0:
            # the plant checks its estimate: the true deviation may exceed the checked one by
            # the estimation error in the P_f-norm, ||e||_P <= sqrt(lambda_max(P_f)) ||e||_2
            e_P = math.sqrt(float(np.linalg.eigvalsh(self.terminal.P)[-1])) * self.state_error
            threshold -= e_P
            if threshold <= 0:
                self.warn_once("estimation", f"the estimation error bound ({e_P:.3g} in the "
                               "P_f-norm) exceeds the threshold of (5.24): the plant reports at "
                               "every check, and Theorem 5.2 does not cover the true state")
                threshold = 0.0
        return threshold

    def _next_report(self, t: float, T_star: float, Dmin: float, pred: DensePrediction,
                     cert: dict[str, Any]) -> ReportAt | PredictionErrorRule:
        """Algorithm 5.1 (ii): (a) if T_k* >= Delta_k^min, check (5.24)-(5.25) at
        t_k + m delta_k*, m = 1..M; (b) otherwise report at t_k + T_k*.  With a delay bound
        (the module docstring): (a) if T_k* + tau_d >= Delta_k^min, delta_k* = gamma
        (Delta_k^min - tau_d) and the checks at s_k + m delta_k*, m <= (T_k* - tau_d) /
        delta_k* (none: report at t_k + T_k*); (b) report at t_k + T_k*, or at the end of u*,
        t_k + tau_d + T_k*, if T_k* < tau_d."""
        tau = self.tau_d
        if T_star + tau >= Dmin:                          # Algorithm 5.1 (ii)(a)
            check = self.gamma * (Dmin - tau)
            M = math.floor((T_star - tau) / check + 1e-9) if check > 0 else 0
            if M < 1:                                     # no check fits before s_k + T* - tau
                cert |= {"case": "a", "checks": 0}
                return ReportAt(t + T_star)
            threshold = self.event_threshold(T_star, check)
            cert |= {"case": "a", "check_period": check, "checks": M, "threshold": threshold}
            predicted = pred.at(check * np.arange(1, M + 1))
            return PredictionErrorRule(check, self.coords.plant_state(predicted),
                                       self.terminal.P, threshold)
        cert["case"] = "b"                                # Algorithm 5.1 (ii)(b)
        return ReportAt(t + T_star if T_star >= tau else t + tau + T_star)

    def _rule_settings(self) -> dict[str, Any]:
        return {"gamma": self.gamma}


class SelfTriggeredVariableHorizonMPC(FloorMixin, VariableHorizonMPC):
    """Algorithm 5.2 (self-triggered strategy).

    Parameters
    ----------
    period : float, optional
        A fixed interval in place of Delta_k^min in (5.27), t_{k+1} = t_k + min(period, T_k*):
        Problem 5.1 solved periodically (the thesis's periodic baselines of Chapter 5;
        feasibility is then not guaranteed by Theorem 5.1).
    min_interval : float, optional
        The floor of t_{k+1} - t_k (default ``delta``; 0: none).
    **shared
        The parameters of :class:`VariableHorizonMPC`.
    """

    name = "variable-horizon"

    def __init__(self, *args: Any, period: float | None = None,
                 min_interval: float | None = None, **shared: Any):
        floor = (None if min_interval is None else
                 positive_scalar(min_interval, "min_interval", allow_zero=True))
        self.period = None if period is None else positive_scalar(period, "period")
        super().__init__(*args, **shared)
        if self.period is not None and self.period <= self.tau_d:
            raise InputError(f"tau_d = {self.tau_d:g} needs tau_d < period = {self.period:g} "
                             "(a report before its packet starts); the largest tau_d it takes "
                             f"is {self.period:g} (exclusive)", key="tau_d")
        self.min_interval = self.delta if floor is None else floor

    def _next_report(self, t: float, T_star: float, Dmin: float, pred: DensePrediction,
                     cert: dict[str, Any]) -> ReportAt | PredictionErrorRule:
        """(5.27): t_{k+1} = t_k + min(Delta_k^min, T_k*) (Delta_k^min replaced by ``period``
        when given), after the floor :attr:`min_interval`.  With a delay bound (the module
        docstring), t_k + tau_d + T_k* (the end of u*) if T_k* < tau_d."""
        limit = Dmin if self.period is None else self.period
        interval, floor = self.apply_floor(
            t, min(limit, T_star) if T_star >= self.tau_d else self.tau_d + T_star)
        if floor is not None:
            cert["floor"] = floor
        return ReportAt(t + interval)

    def _rule_settings(self) -> dict[str, Any]:
        return {**({"period": self.period} if self.period is not None else {}),
                "min_interval": self.min_interval}
