"""Chapter 2: event-triggered and self-triggered state feedback for an LTI plant (2.1).

The controller applies ``u = K x(t_k)`` held until the next transmission (2.2); with
V(x) = x'Px, (A + BK)'P + P(A + BK) = -Q_V, the transmissions are triggered by

* :class:`EventTriggeredFeedback` -- the plant checks (2.3) ``||x(t) - x(t_k)|| <=
  sigma ||x(t_k)||`` at its check times and reports when it fails;
* :class:`SelfTriggeredFeedback` -- the controller sets t_{k+1} = t_k + Gamma(x(t_k)) (2.4),
  with Gamma(x) the first time at which (2.3) would fail along the exact prediction
  x(t_k + s) = (A_s + B_s K) x(t_k).

**Which sigma gives a decrease of V.**  With e = x(t_k) - x(t), u = K(x + e) and
dV/dt = -x'Q_V x + 2 x'PBK e <= -lambda_min(Q_V)|x|^2 + 2|PBK| |x| |e|.  (2.3) and
|x(t_k)| <= |x| + |e| give |e| <= sigma/(1 - sigma) |x|, so

    dV/dt <= -(lambda_min(Q_V) - 2 |PBK| sigma/(1 - sigma)) |x|^2 < 0

whenever sigma < sigma_max = s/(1 + s), s = lambda_min(Q_V) / (2 |PBK|) (the argument of
Tabuada, 2007, cited as [9]).  The strategies refuse a sigma >= sigma_max.  The guarantee is for
continuous monitoring; the event-triggered plant checks every ``check_period``, which the tests
show to keep V decreasing for the thesis's plants at the default period.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from .._validation import Array, in_interval, positive_scalar, symmetric_psd
from ..errors import InputError
from ..loop.protocol import ControlPacket, RelativeErrorRule, ReportAt, SampleAndHold
from ..loop.strategy import Strategy
from ..models import LinearModel
from ..numerics.discretization import zoh
from ..numerics.lqr import lqr, lyap


def sigma_bound(A: ArrayLike, B: ArrayLike, K: ArrayLike, P: ArrayLike, Q_V: ArrayLike) -> float:
    """sigma_max of the module docstring: any 0 < sigma < sigma_max makes V decrease."""
    A, B, K, P = (np.atleast_2d(np.asarray(a, float)) for a in (A, B, K, P))
    s = float(np.linalg.eigvalsh(np.asarray(Q_V, float))[0]) / (2.0 * np.linalg.norm(P @ B @ K, 2))
    return s / (1.0 + s)


class _FeedbackTrigger(Strategy):
    """Shared set-up: K (LQR by default), P from the Lyapunov equation, sigma checked."""

    def __init__(self, model: LinearModel, Q: ArrayLike, R: ArrayLike, *,
                 K: ArrayLike | None = None, Q_V: ArrayLike | None = None,
                 sigma: float | None = None, check_period: float = 0.01,
                 max_interval: float = 10.0):
        super().__init__()
        if not isinstance(model, LinearModel):
            raise InputError(f"the {self.name} strategy is defined for a linear plant (2.1)",
                             key="model")
        self.model = model
        self.Q = symmetric_psd(Q, "Q", model.n, definite=False)
        self.R = symmetric_psd(R, "R", model.m, definite=True)
        self.K = lqr(model.A, model.B, self.Q, self.R)[0] if K is None else np.atleast_2d(
            np.asarray(K, float))
        if self.K.shape != (model.m, model.n):
            raise InputError(f"expected shape {model.m}x{model.n}", key="K")
        self.Q_V = np.eye(model.n) if Q_V is None else symmetric_psd(Q_V, "Q_V", model.n,
                                                                       definite=True)
        self.P = lyap(model.A + model.B @ self.K, self.Q_V)
        self.sigma_max = sigma_bound(model.A, model.B, self.K, self.P, self.Q_V)
        if sigma is None:
            self.sigma = 0.9 * self.sigma_max
        else:
            self.sigma = in_interval(sigma, "sigma", 0.0, 1.0, closed="()")
            if self.sigma >= self.sigma_max:
                raise InputError(f"sigma = {self.sigma:g} does not guarantee that V decreases: "
                                 f"it must be below sigma_max = {self.sigma_max:.4g} for this "
                                 "K and P", key="sigma")
        self.check_period = positive_scalar(check_period, "check_period")
        self.max_interval = positive_scalar(max_interval, "max_interval")
        self.base_interval = self.check_period
        self.constraints = self.own_constraints(model, None)     # none: (2.1) is unconstrained

    def lyapunov(self, x: ArrayLike) -> Array:
        """V(x) = x'Px for one state or many."""
        x = np.asarray(x, float)
        return np.einsum("...i,ij,...j->...", x, self.P, x)

    def settings(self) -> dict[str, Any]:
        return {"name": self.name, "K": self.K.tolist(), "sigma": self.sigma,
                "sigma_max": self.sigma_max, "check_period": self.check_period,
                "max_interval": self.max_interval}

    def constants(self) -> dict[str, Any]:
        return {"P": self.P.tolist(), "sigma_max": self.sigma_max}


class EventTriggeredFeedback(_FeedbackTrigger):
    """Event-triggered state feedback with the plant-side rule (2.3).

    Parameters
    ----------
    model : LinearModel
    Q, R : array_like
        LQR weights for the default K (and the recorded cost).
    K : array_like, optional
        Feedback gain, u = K x (default LQR).
    Q_V : array_like, optional
        Right-hand side of the Lyapunov equation of V (default I).
    sigma : float, optional
        Threshold of (2.3), 0 < sigma < sigma_max (default 0.9 sigma_max).
    check_period : float
        How often the plant measures and checks (2.3).
    max_interval : float
        Longest time between two reports.
    epsilon : float, optional
        The absolute term of the mixed rule ||x(t) - x(t_k)|| > sigma ||x(t_k)|| + epsilon
        (:class:`~apmpc.loop.protocol.RelativeErrorRule`).  Default: 0 (the thesis's (2.3))
        when the plant measures its state; twice the estimation error bound
        (:attr:`state_error`) when it reports estimates -- the most two estimates within the
        bound of the same state can differ, so that noise alone cannot fire the rule.
    """

    name = "event-triggered-feedback"

    def __init__(self, model: LinearModel, Q: ArrayLike, R: ArrayLike, *,
                 K: ArrayLike | None = None, Q_V: ArrayLike | None = None,
                 sigma: float | None = None, check_period: float = 0.01,
                 max_interval: float = 10.0, epsilon: float | None = None):
        super().__init__(model, Q, R, K=K, Q_V=Q_V, sigma=sigma, check_period=check_period,
                         max_interval=max_interval)
        self.epsilon = None if epsilon is None else positive_scalar(epsilon, "epsilon",
                                                                    allow_zero=True)

    @property
    def absolute_term(self) -> float:
        """The epsilon of the rule: given, or 2 :attr:`state_error`."""
        return 2.0 * self.state_error if self.epsilon is None else self.epsilon

    def _decide(self, t: float, x: Array) -> ControlPacket:
        u = self.plant_input(self.K @ x)
        # (2.3) on e = x - x_s: ||x(t) - x(t_k)|| > sigma ||x(t_k) - x_s|| + epsilon
        rule = RelativeErrorRule(self.plant_state(x), self.sigma, self.check_period,
                                 self.max_interval, epsilon=self.absolute_term,
                                 origin=None if self.target is None else self.target.x)
        return ControlPacket(t=t, schedule=SampleAndHold(u[None, :], [self.max_interval]),
                             next_report=rule, certificate={"V": float(self.lyapunov(x)),
                                                            "sigma": self.sigma,
                                                            "epsilon": self.absolute_term})

    def settings(self) -> dict[str, Any]:
        return {**super().settings(), "epsilon": self.epsilon if self.epsilon is not None
                else "2 state_error"}


class SelfTriggeredFeedback(_FeedbackTrigger):
    """Self-triggered state feedback: t_{k+1} = t_k + Gamma(x(t_k)) (2.4), Gamma(x) being the
    first time at which (2.3) fails along the exact prediction (found on a grid of step
    ``check_period`` and refined by bisection to 1e-9)."""

    name = "self-triggered-feedback"

    def __init__(self, *args: Any, min_interval: float | None = None, **kwargs: Any):
        super().__init__(*args, **kwargs)
        self.min_interval = (self.check_period if min_interval is None else
                             positive_scalar(min_interval, "min_interval", allow_zero=True))
        steps = math.ceil(self.max_interval / self.check_period)
        self._grid = np.minimum(np.arange(1, steps + 1) * self.check_period, self.max_interval)
        n = self.model.n
        self._M = np.empty((steps, n, n))
        for j, s in enumerate(self._grid):
            As, Bs = zoh(self.model.A, self.model.B, s)
            self._M[j] = As + Bs @ self.K - np.eye(n)

    def settings(self) -> dict[str, Any]:
        return {**super().settings(), "min_interval": self.min_interval}

    def interval(self, x: ArrayLike) -> float:
        """Gamma(x) of (2.4)."""
        x = np.asarray(x, float)
        bound = self.sigma * np.linalg.norm(x)
        if bound == 0.0:
            return self.max_interval
        err = np.linalg.norm(self._M @ x, axis=1)
        over = np.nonzero(err > bound)[0]
        if over.size == 0:
            return self.max_interval
        j = int(over[0])
        lo = self._grid[j - 1] if j > 0 else 0.0
        hi = self._grid[j]
        n = self.model.n
        while hi - lo > 1e-9:
            mid = 0.5 * (lo + hi)
            As, Bs = zoh(self.model.A, self.model.B, mid)
            if np.linalg.norm((As + Bs @ self.K - np.eye(n)) @ x) > bound:
                hi = mid
            else:
                lo = mid
        return lo

    def _decide(self, t: float, x: Array) -> ControlPacket:
        u = self.plant_input(self.K @ x)
        gamma, floor = self.apply_floor(t, self.interval(x))
        cert: dict[str, Any] = {"V": float(self.lyapunov(x)), "interval": gamma}
        if floor is not None:
            cert["floor"] = floor
        return ControlPacket(t=t, schedule=SampleAndHold(u[None, :], [gamma]),
                             next_report=ReportAt(t + gamma), certificate=cert)
