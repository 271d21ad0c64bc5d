"""Bounds on the optimal cost J* that the self-triggered condition (4.26) of Chapter 4 needs,
and the check, after the fact, of the decrease they are meant to guarantee.

(4.16) bounds the change of J* between the realised state x(t_{k+1}) and the predicted
x*(t_{k+1}) by L_J ||x(t_{k+1}) - x*(t_{k+1})|| <= L_J E_x.  Only the Lipschitz constant of J*
on the ball of radius E_x around x*(t_{k+1}) matters there.  Lemma 4.2's global constant
(4.17) grows like e^{L_phi T_p} and makes every interval vanish; near the origin J* is close to
a quadratic form, so its local constant shrinks like ||x|| as the stage cost F shrinks like
||x||^2, and the intervals stay open (Remark 4.3).

**The local L_J** (:class:`LocalValueLipschitz`).  The multipliers of Problem 4.1 give, for
free, grad J*(x(t_k)) exactly (the multiplier of x_0 = x(t_k)) and the costates lambda_j, the
gradients of the optimal cost-to-go at the nodes of the optimal prediction
(:attr:`apmpc.ocp.nonlinear.OCPSolution.costates`).  The costates are close to grad J* along
the prediction but can be smaller: the cost-to-go from node j keeps its input tied to u_{j-1}
by the slope bound (4.7), while J*(x) chooses u(t_{k+1}) afresh.  Along a trajectory that the
optimal control drives towards the origin ||grad J*|| decreases, so the running maximum

    M(s) = max(||grad J*(x(t_k))||, max_{t_j <= s} ||lambda_j||, ||lambda(s)||)

bounds ||grad J*(x*(s))||; on the ball B(x*(s), E),

    ||grad J*(x)|| <= M(s) + H E,   H = 2 lambda_max(P),

H being the curvature of V_f = x'Px, which bounds that of J* near Phi_f (J* <= V_f there).
(4.26) is used with L_J(s, E) = gamma_k (M(s) + H E), gamma_k a safety factor.  Both steps are
estimates, not bounds: the decrease they are meant to give is checked after the fact.

**The check** (:class:`DecreaseCheck`).  Theorem 4.1 uses L_J only through the decrease

    J*(x(t_{k+1})) <= J*(x(t_k)) - (1 - sigma) int_{t_k}^{t_{k+1}} F(x*, u*) ds,

which Algorithm 4.2 evaluates before sending, at the state predicted under the samples it is
about to send (:meth:`DecreaseCheck.holds`; the interval of (4.26) is only its first
candidate), and checks again at the next report, with the realised state and the new optimum
(:meth:`DecreaseCheck.verify`), an independent monitor.  A violation at the report doubles
gamma for the next decisions (:class:`SafetyFactor`); gamma returns towards its initial value
only while the checks keep a margin.  The decrease is therefore verified at every decision
before its input is applied, rather than assumed.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from .._validation import Array, positive_scalar

L_J_METHODS = ("local", "estimate", "sound")
"""How (4.26)'s L_J is obtained: locally per decision (default), one global estimate along the
first prediction, or Lemma 4.2's bound (4.17); a number is also accepted."""


@dataclass
class SafetyFactor:
    """gamma_k, the factor applied to an *estimated* L_J, adapted by the decrease check.

    Parameters
    ----------
    initial : float
        gamma_0, also the smallest value gamma returns to (default 1).
    increase : float
        Factor applied after a violated check (default 2: doubling).
    relax : float
        Factor applied, down to ``initial``, after a check that holds with a margin
        (default 1 / sqrt 2).
    margin : float
        A check "keeps a margin" when the realised decrease is at least ``margin`` times the
        required one (default 2).
    """

    initial: float = 1.0
    increase: float = 2.0
    relax: float = 2.0 ** -0.5
    margin: float = 2.0

    def __post_init__(self) -> None:
        self.initial = positive_scalar(self.initial, "L_J_factor")
        self.value = self.initial

    def reset(self) -> None:
        self.value = self.initial

    def update(self, check: dict[str, Any]) -> None:
        """Adapt gamma after a check record of :meth:`DecreaseCheck.verify`."""
        if check.get("holds") is False:
            self.value *= self.increase
        elif check.get("holds") and check["ratio"] >= self.margin:
            self.value = max(self.initial, self.value * self.relax)


class LocalValueLipschitz:
    """L_J(s, E) = gamma (M(s) + H E) along one optimal prediction (module docstring).

    Parameters
    ----------
    P : array_like
        The terminal weight of V_f = x'Px; H = 2 lambda_max(P).
    """

    def __init__(self, P: Array):
        P = np.asarray(P, float)
        self.curvature = 2.0 * float(np.max(np.linalg.eigvalsh(0.5 * (P + P.T))))

    @staticmethod
    def running_max(nodes: Array, costates: Array) -> Callable[[Array], Array]:
        """s -> M(s), the running maximum of ||lambda|| (piecewise linear between the nodes)
        from s = 0, where lambda_0 = grad J*(x(t_k))."""
        norms = np.linalg.norm(costates, axis=1)
        peak = np.maximum.accumulate(norms)

        def M(s: Array) -> Array:
            s = np.asarray(s, float)
            j = np.clip(np.searchsorted(nodes, s, side="right") - 1, 0, len(nodes) - 1)
            return np.maximum(peak[j], np.interp(s, nodes, norms))

        return M

    def along(self, nodes: Array, costates: Array, gamma: float
              ) -> Callable[[Array, Array], Array]:
        """L_J(s, E) over the prediction (s relative to t_k)."""
        M = self.running_max(nodes, costates)
        H = self.curvature

        def L_J(s: Array, E: Array) -> Array:
            return gamma * (M(s) + H * np.asarray(E, float))

        return L_J


class DecreaseCheck:
    """Theorem 4.1's decrease, checked at the report that follows each decision.

    Parameters
    ----------
    sigma : float
        The margin of (4.26).
    rtol, atol : float
        Numerical tolerance of the comparison, rtol J*(x(t_k)) + atol (the OCP is solved to a
        tolerance, and J* of a discretised problem shifts slightly with the grid).
    """

    def __init__(self, sigma: float, rtol: float = 1e-6, atol: float = 1e-9):
        self.sigma = sigma
        self.rtol, self.atol = rtol, atol
        self._pending: dict[str, float] | None = None

    def reset(self) -> None:
        self._pending = None

    def required(self, cost_k: float, stage_integral: float) -> float:
        """J*(x(t_k)) - (1 - sigma) int F: the bound J*(x(t_{k+1})) must not exceed."""
        return cost_k - (1.0 - self.sigma) * stage_integral

    def holds(self, cost_k: float, cost: float, stage_integral: float) -> bool:
        """Theorem 4.1's decrease from J*(x(t_k)) = ``cost_k`` to ``cost`` over a decision whose
        int F is ``stage_integral``, to the tolerance rtol |J*(x(t_k))| + atol (the comparison
        of :meth:`verify`, and of Algorithm 4.2's check before sending)."""
        slack = self.rtol * abs(cost_k) + self.atol
        return bool(cost <= self.required(cost_k, stage_integral) + slack)

    @property
    def pending(self) -> bool:
        return self._pending is not None

    def expect(self, t: float, cost: float, stage_integral: float, next_report: float) -> None:
        """Record a decision at ``t`` with J* = ``cost`` and int F(x*, u*) over the interval up
        to ``next_report``, to be checked there."""
        self._pending = {"t_k": t, "cost": cost, "integral": stage_integral,
                         "next_report": next_report}

    def verify(self, t: float, cost: float) -> dict[str, Any] | None:
        """The check of the pending decision against J*(x(t)) = ``cost`` at the report of
        ``t`` (None when nothing is pending).  A report at another time than the one planned
        (a retry after a loss) is recorded as not checked."""
        p, self._pending = self._pending, None
        if p is None:
            return None
        required = (1.0 - self.sigma) * p["integral"]
        rec: dict[str, Any] = {"t_k": p["t_k"], "cost_k": p["cost"], "cost": cost,
                               "required_decrease": required}
        if not math.isclose(t, p["next_report"], rel_tol=1e-9, abs_tol=1e-9):
            return {**rec, "holds": None,
                    "reason": f"report at t = {t:g}, not at the planned {p['next_report']:g}"}
        decrease = p["cost"] - cost
        rec["decrease"] = decrease
        rec["ratio"] = decrease / required if required > 0 else math.inf
        rec["holds"] = self.holds(p["cost"], cost, p["integral"])
        return rec
