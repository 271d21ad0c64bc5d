"""Chapter 2: event-triggered and self-triggered state feedback for an LTI plant (2.1).

The controller applies ``u = sat_U(K x(t_k))`` held until the next transmission (2.2); with
V(x) = x'Px, (A + BK)'P + P(A + BK) = -Q_V, the transmissions are triggered by

* :class:`EventTriggeredFeedback` -- the plant checks (2.3) ``||x(t) - x(t_k)|| <=
  sigma ||x(t_k)||`` at its check times and reports when it fails;
* :class:`SelfTriggeredFeedback` -- the controller sets t_{k+1} = t_k + Gamma(x(t_k)) (2.4),
  with Gamma(x) the first time at which (2.3) would fail along the exact prediction
  x(t_k + s) = A_s x(t_k) + B_s sat_U(K x(t_k)) under the input the plant really applies.

**Which sigma gives a decrease of V.**  With e = x(t_k) - x(t), u = K(x + e) and
dV/dt = -x'Q_V x + 2 x'PBK e <= -lambda_min(Q_V)|x|^2 + 2|PBK| |x| |e|.  (2.3) and
|x(t_k)| <= |x| + |e| give |e| <= sigma/(1 - sigma) |x|, so

    dV/dt <= -(lambda_min(Q_V) - 2 |PBK| sigma/(1 - sigma)) |x|^2 < 0

whenever sigma < sigma_max = s/(1 + s), s = lambda_min(Q_V) / (2 |PBK|) (the argument of
Tabuada, 2007, cited as [9]).  The strategies refuse a sigma >= sigma_max.  The guarantee is for
continuous monitoring; the event-triggered plant checks every ``check_period``, which the tests
show to keep V decreasing for the thesis's plants at the default period.

**Input limits: the region.**  (2.1) has no constraints; with an input box U (and state
constraints X) the plant gets u = sat_U(K x(t_k)), each input clipped to [u_min, u_max] (in the
error coordinates of a setpoint: U - u_s, which need not be symmetric about 0).  The argument
above holds while K x(t_k) lies in U, i.e. on the largest level set Omega_c = {x : V(x) <= c}
on which K x stays in U - u_s (and x in X - x_s): for each row g_j of G = [C_U K; C_X] with
bounds lo_j <= 0 <= hi_j, max_{V(x) <= c} g_j x = sqrt(c g_j P^-1 g_j'), so

    c = min_j  min(lo_j^2, hi_j^2) / (g_j P^-1 g_j').

Omega_c is invariant (V decreases in it), so a state in it stays in it, with an unsaturated
input and in X.  **Outside Omega_c nothing is claimed**: the input stays in U (it is clipped),
the triggers are computed for the clipped input, and V may grow; every such decision is marked
``outside_region`` in its certificate (a fault of :mod:`apmpc.loop.faults`).

**Delay (Remark 3.2's mechanism).**  With a delay bound tau_d (the round trip of report and
packet) the controller answering x(t_k) predicts x_p = x(t_k + tau_d) = A_tau x(t_k) + B_tau v_held
under the input the plant still holds (:meth:`~apmpc.loop.strategy.Strategy.held_error_input`),
sends u = sat_U(K x_p) with ``start = t_k + tau_d``, and (2.3) is taken about x_p:
||x(t) - x_p|| <= sigma ||x_p||.  The input K x_p is then applied from t_k + tau_d until the
next packet starts, tau_d after the next report; (2.3) must hold over that whole interval,
delay included, for the decrease argument (which applies from x_p as it did from x(t_k)):

* self-triggered: Gamma(x_p) is counted from the start, the packet holds its input for
  Gamma(x_p) and the plant reports at t_k + Gamma(x_p) = start + Gamma(x_p) - tau_d, so that
  the next packet starts exactly when (2.3) would fail;
* event-triggered: the plant cannot know the future, so it reports early, at the first check
  where ||x - x_p|| exceeds sigma_c ||x_p||.  From the last check t_c that passed, the input
  K x_p is held at most check_period + tau_d longer (to the check that fires, then the delay),
  x(t_c + s) - x_p = M(s) x_p + A_s (x(t_c) - x_p) with M(s) = A_s + B_s K - I, and

      sigma_c = min_{0 <= s <= tau_d + check_period} (sigma - ||M(s)||) / ||A_s||

  keeps (2.3) with sigma until the next packet starts, for the sampled checks themselves.
  Without delay the rule is the thesis's (2.3) with sigma (sigma_c = sigma), exact for
  continuous monitoring (see above).

The self-triggered scheme needs ||M(s)|| <= sigma on [0, tau_d], the event-triggered one on
[0, tau_d + check_period]: tau_d < tau_min (resp. tau_min - check_period), tau_min = min_x
Gamma(x) = inf{s : ||M(s)||_2 > sigma} (capped by max_interval); the constructors refuse a
larger tau_d.

**What survives.**  Between t_0 and the first start the plant holds its initial input (the
prediction assumes u_s), and between a report and the start of its answer it holds the previous
input: the prediction accounts for both.  So with every delay at most tau_d, no loss, and x_p in
Omega_c, V decreases continuously from the first start on, and

    V(x(t_{k+1})) <= V(x_p,k) = V(x(t_k + tau_d))                          (the theorem check)

which is V(x(t_{k+1})) <= V(x(t_k)) at tau_d = 0.  Every decision's certificate carries it as
``theorem`` (:class:`~apmpc.loop.faults.TheoremCheck`, relative tolerance 1e-9).  With tau_d > 0
the bound V(x_p,k) is the model's prediction; it is checked only when the next report agrees
with the model's trajectory from x_p,k (to 1e-6 relative, ``prediction_error``): after a lost
or late packet the plant held another input than the one predicted with, and the check is
``None`` (nothing claimed), as it is after a floored self-triggered interval.
"""

from __future__ import annotations

import math
from abc import abstractmethod
from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from .._validation import Array, in_interval, positive_scalar, symmetric_psd
from ..errors import InputError
from ..loop.faults import TheoremCheck
from ..loop.protocol import ControlPacket, RelativeErrorRule, ReportAt, SampleAndHold
from ..loop.strategy import DelayMixin, FloorMixin, Problem, Strategy
from ..models import LinearModel
from ..models.constraints import Constraints
from ..numerics._lazy import lazy
from ..numerics.discretization import zoh
from ..numerics.lqr import lqr, lyap

brentq = lazy("scipy.optimize", "brentq")

#: The name of every decision's theorem check.
THEOREM = "Chapter 2: V decreases (2.3)"
#: Relative tolerance of the decrease check V(x_{k+1}) <= V(x_p,k).
_DECREASE_TOL = 1e-9
#: Relative distance between a report and the model's trajectory from the last prediction
#: below which the prediction is taken to have been right (the plant held the input predicted
#: with; rounding of the exact propagation is ~1e-14, a wrong input moves it by far more).
_PREDICTION_TOL = 1e-6
#: Resolution of a first crossing (Gamma(x), tau_min).
_CROSSING_TOL = 1e-10
#: Points of (0, tau_d + check_period] on which sigma_c is minimised.
_SIGMA_C_POINTS = 201


def sigma_bound(A: ArrayLike, B: ArrayLike, K: ArrayLike, P: ArrayLike, Q_V: ArrayLike) -> float:
    """sigma_max of the module docstring: any 0 < sigma < sigma_max makes V decrease."""
    A, B, K, P = (np.atleast_2d(np.asarray(a, float)) for a in (A, B, K, P))
    s = float(np.linalg.eigvalsh(np.asarray(Q_V, float))[0]) / (2.0 * np.linalg.norm(P @ B @ K, 2))
    return s / (1.0 + s)


def region_level(K: ArrayLike, P: ArrayLike, constraints: Constraints) -> float:
    """c of the module docstring: the largest c with K x in U and x in X on {x'Px <= c} (inf
    without constraints).

    Raises
    ------
    InputError
        When the origin (the steady state) violates a row of U or X (key ``constraints``).
    """
    K, P = np.atleast_2d(np.asarray(K, float)), np.atleast_2d(np.asarray(P, float))
    C_u, lo_u, hi_u = constraints.input_rows()
    C_x, lo_x, hi_x = constraints.state_rows()
    G = np.vstack([C_u @ K, C_x])
    lo, hi = np.concatenate([lo_u, lo_x]), np.concatenate([hi_u, hi_x])
    if np.any((lo > 0) | (hi < 0)):
        raise InputError("the steady state (the origin of the error coordinates) violates "
                         "the constraints, so no level set of V keeps K x in U and x in X",
                         key="constraints")
    spread = np.einsum("ij,jk,ik->i", G, np.linalg.inv(P), G)
    room = np.minimum(lo * lo, hi * hi)
    levels = np.where(spread > 0, room / np.where(spread > 0, spread, 1.0), np.inf)
    return float(levels.min()) if levels.size else math.inf


def _zoh_grid(model: LinearModel, step: float, count: int) -> tuple[Array, Array]:
    """(A_s, B_s) of (3.5)-(3.6) at s = step, 2 step, ..., count step, by the semigroup
    A_{s+h} = A_h A_s, B_{s+h} = A_h B_s + B_h (one matrix exponential)."""
    A_h, B_h = zoh(model.A, model.B, step)
    A_s, B_s = np.empty((count, model.n, model.n)), np.empty((count, model.n, model.m))
    A_s[0], B_s[0] = A_h, B_h
    for j in range(1, count):
        A_s[j], B_s[j] = A_h @ A_s[j - 1], A_h @ B_s[j - 1] + B_h
    return A_s, B_s


class _FeedbackTrigger(DelayMixin, Strategy):
    """Shared set-up: K (LQR by default), P from the Lyapunov equation, sigma checked, the
    region Omega_c, the delay compensation and the theorem check."""

    model: LinearModel

    shares_problem = True

    def __init__(self, model: LinearModel | Any, Q: ArrayLike, R: ArrayLike, *,
                 K: ArrayLike | None = None, Q_V: ArrayLike | None = None,
                 sigma: float | None = None, check_period: float = 0.01,
                 max_interval: float = 10.0, constraints: Constraints | None = None,
                 tau_d: float = 0.0):
        super().__init__()
        self._adopt(Problem.build(
            model, Q, R, constraints, who=f"the {self.name} strategy",
            linear=f"the {self.name} strategy is defined for a linear plant (2.1)"))
        model = self.model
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
        if self.constraints.U is not None:
            raise InputError("sat_U clips each input to [u_min, u_max]: give U as a box "
                             "(u_min, u_max), not as a polytope", key="U")
        self.region = region_level(self.K, self.P, self.constraints)
        # the exact prediction on the grid s = check_period, 2 check_period, ..., max_interval
        steps = math.ceil(self.max_interval / self.check_period)
        self._grid = np.minimum(np.arange(1, steps + 1) * self.check_period, self.max_interval)
        self._A_s, self._B_s = _zoh_grid(model, self.check_period, steps)
        if self._grid[-1] < steps * self.check_period:
            self._A_s[-1], self._B_s[-1] = zoh(model.A, model.B, self._grid[-1])
        closed = self._A_s + self._B_s @ self.K - np.eye(model.n)
        self.tau_min = self._crossing(np.linalg.norm(closed, 2, axis=(1, 2)) - self.sigma,
                                      lambda s: self._closed_norm(s) - self.sigma)
        self._take_delay(tau_d)
        if self.tau_d >= self.tau_min:
            raise InputError(f"tau_d = {self.tau_d:g} s is not below tau_min = "
                             f"{self.tau_min:.4g} s, the shortest Gamma(x) (capped by "
                             "max_interval): the input K x(t_k + tau_d), still held tau_d "
                             "after the next report, would outlast (2.3) for some states; "
                             f"take tau_d < {self.tau_min:.4g}, or a gentler K or a larger "
                             "sigma", key="tau_d")
        self._A_d, self._B_d = zoh(model.A, model.B, self.tau_d)
        # the last decision: (start, x_p, v, V(x_p) or None when it claims nothing)
        self._previous: tuple[float, Array, Array, float | None] | None = None

    def _closed_norm(self, s: float) -> float:
        """||M(s)||_2 = ||A_s + B_s K - I||_2."""
        A_s, B_s = zoh(self.model.A, self.model.B, s)
        return float(np.linalg.norm(A_s + B_s @ self.K - np.eye(self.model.n), 2))

    def _crossing(self, excess: Array, at: Callable[[float], float]) -> float:
        """The first s at which a quantity exceeds its bound: ``excess`` is quantity - bound on
        the grid, ``at(s)`` the same at any s; the crossing in the first grid step where it is
        positive is found by Brent's method to 1e-10, on its near side (max_interval if the
        quantity never exceeds the bound)."""
        hits = np.nonzero(excess > 0)[0]
        if hits.size == 0:
            return self.max_interval
        j = int(hits[0])
        lo, hi = (float(self._grid[j - 1]) if j > 0 else 0.0), float(self._grid[j])
        # the grid (a product of exponentials) and ``at`` (one exponential) differ by rounding
        if at(lo) >= 0:
            return lo
        if at(hi) <= 0:
            return hi
        # on the near side, on the lattice lo + i 1e-10: a state that differs by rounding (a
        # setpoint's e = x - x_s) gets the same interval
        steps = math.floor((brentq(at, lo, hi, xtol=_CROSSING_TOL) - lo) / _CROSSING_TOL) - 1
        return lo + max(steps, 0) * _CROSSING_TOL

    def reset(self) -> None:
        super().reset()
        self._previous = None

    def _new_session_state(self) -> None:
        """Also the last decision (its start, predicted state, input and V)."""
        super()._new_session_state()
        self._previous = None

    @property
    def fallback_gain(self) -> Array:
        """The plant's fallback when a packet is lost or late: the scheme's own law
        u = u_s + K (x - x_s), sampled every ``check_period`` and clipped to U by the plant,
        sat_U(K x) as the packets apply it (in Omega_c, with check_period <= tau_min, the
        decrease argument of the module docstring covers it: each sample is held for less
        than the shortest Gamma)."""
        return self.K

    def lyapunov(self, x: ArrayLike) -> Array:
        """V(x) = x'Px for one state or many."""
        x = np.asarray(x, float)
        return np.einsum("...i,ij,...j->...", x, self.P, x)

    def saturate(self, v: ArrayLike) -> Array:
        """sat_U(v): each input (error coordinates, U - u_s) clipped to [u_min, u_max]."""
        return np.clip(np.asarray(v, float), self.constraints.u_min, self.constraints.u_max)

    def _decide(self, t: float, x: Array) -> ControlPacket:
        # x_p = x(t_k + tau_d) under the input the plant holds until the packet starts
        x_p = self._A_d @ x + self._B_d @ self.held_error_input() if self.tau_d > 0 else x
        v_lin = self.K @ x_p
        v = self.saturate(v_lin)
        V, V_p = float(self.lyapunov(x)), float(self.lyapunov(x_p))
        cert: dict[str, Any] = {"V": V, "saturated": bool(np.any(v != v_lin)),
                                "outside_region": max(V, V_p) > self.region}
        cert["theorem"] = self._theorem(t, x, V, cert).as_dict()
        start = t + self.tau_d
        if self.tau_d > 0:
            cert["V_start"] = V_p
            cert["x_start"] = self.coords.plant_state(x_p).tolist()
        packet, claims = self._packet(t, start, x_p, v, cert)
        self._previous = (start, x_p, v, V_p if claims else None)
        return packet

    def _theorem(self, t: float, x: Array, value: float, cert: dict[str, Any]) -> TheoremCheck:
        """The check V(x(t_k)) <= V(x_p,{k-1}) of the module docstring (``value``: V(x(t_k)))."""
        if self._previous is None:
            return TheoremCheck(THEOREM, None)
        start, x_p, v, bound = self._previous
        if self.tau_d > 0:
            # the model's trajectory from the predicted start: a report off it means the plant
            # held another input than the one predicted with (a lost or late packet)
            elapsed = t - start
            if elapsed < 0:
                mismatch = math.inf
            else:
                A_s, B_s = zoh(self.model.A, self.model.B, elapsed)
                mismatch = float(np.linalg.norm(x - (A_s @ x_p + B_s @ v)))
            cert["prediction_error"] = mismatch
            if mismatch > _PREDICTION_TOL * max(float(np.linalg.norm(x)), 1e-300):
                bound = None
        if bound is None:
            return TheoremCheck(THEOREM, None, value, None)
        return TheoremCheck(THEOREM, value <= bound + _DECREASE_TOL * bound, value, bound)

    @abstractmethod
    def _packet(self, t: float, start: float, x_p: Array, v: Array,
                cert: dict[str, Any]) -> tuple[ControlPacket, bool]:
        """The packet applying v from ``start`` (x_p: the state there), and whether the
        decision claims the decrease up to the next report."""

    def settings(self) -> dict[str, Any]:
        return {"name": self.name, "K": self.K.tolist(), "sigma": self.sigma,
                "sigma_max": self.sigma_max, "check_period": self.check_period,
                "max_interval": self.max_interval, "tau_d": self.tau_d,
                "constraints": self.constraints.as_dict()}

    def constants(self) -> dict[str, Any]:
        """P, sigma_max, the region Omega_c = {x : x'Px <= level} (error coordinates) and
        tau_min (every tau_d must be below it)."""
        return {"P": self.P.tolist(), "sigma_max": self.sigma_max,
                "region": {"level": self.region, "P": self.P.tolist()},
                "tau_min": self.tau_min}


class EventTriggeredFeedback(_FeedbackTrigger):
    """Event-triggered state feedback with the plant-side rule (2.3).

    Parameters
    ----------
    model : LinearModel or control.StateSpace
        The plant (2.1) (a continuous-time python-control ``StateSpace`` is converted by
        :func:`apmpc.from_control`, names kept).
    Q, R : array_like
        LQR weights for the default K (and the recorded cost).
    K : array_like, optional
        Feedback gain, u = sat_U(K x) (default LQR).
    Q_V : array_like, optional
        Right-hand side of the Lyapunov equation of V (default I).
    sigma : float, optional
        Threshold of (2.3), 0 < sigma < sigma_max (default 0.9 sigma_max).
    check_period : float
        How often the plant measures and checks (2.3).
    max_interval : float
        Longest time between the start of a packet and the next report.
    epsilon : float, optional
        The absolute term of the mixed rule ||x(t) - x(t_k)|| > sigma ||x(t_k)|| + epsilon
        (:class:`~apmpc.loop.protocol.RelativeErrorRule`).  Default: 0 (the thesis's (2.3))
        when the plant measures its state; twice the estimation error bound
        (:attr:`state_error`) when it reports estimates -- the most two estimates within the
        bound of the same state can differ, so that noise alone cannot fire the rule.
    constraints : Constraints, optional
        The input box U (the input is clipped to it) and state constraints X (kept from
        inside the region Omega_c, see the module docstring).
    tau_d : float
        Delay bound compensated by prediction (0: none); below :attr:`tau_min` less
        ``check_period``.  The plant checks the rule with the threshold :attr:`sigma_check`
        about x(t_k + tau_d).

    Attributes
    ----------
    region : float
        The level c of Omega_c = {x : x'Px <= c} (error coordinates; inf without constraints).
    tau_min : float
        min_x Gamma(x), the shortest interval of (2.3) (capped by max_interval).
    sigma_check : float
        The threshold the plant checks, sigma_c (sigma without delay).
    """

    name = "event-triggered-feedback"

    def __init__(self, model: LinearModel | Any, Q: ArrayLike, R: ArrayLike, *,
                 K: ArrayLike | None = None, Q_V: ArrayLike | None = None,
                 sigma: float | None = None, check_period: float = 0.01,
                 max_interval: float = 10.0, epsilon: float | None = None,
                 constraints: Constraints | None = None, tau_d: float = 0.0):
        super().__init__(model, Q, R, K=K, Q_V=Q_V, sigma=sigma, check_period=check_period,
                         max_interval=max_interval, constraints=constraints, tau_d=tau_d)
        self.epsilon = None if epsilon is None else positive_scalar(epsilon, "epsilon",
                                                                    allow_zero=True)
        self.sigma_check = self._sigma_check()

    def _sigma_check(self) -> float:
        """sigma_c = min_{0 <= s <= tau_d + check_period} (sigma - ||M(s)||) / ||A_s|| (module
        docstring); sigma, the thesis's (2.3), without delay."""
        if self.tau_d == 0:
            return self.sigma
        span = self.tau_d + self.check_period
        worst = 0.0
        if span < self.tau_min:
            A_s, B_s = _zoh_grid(self.model, span / _SIGMA_C_POINTS, _SIGMA_C_POINTS)
            closed = np.linalg.norm(A_s + B_s @ self.K - np.eye(self.model.n), 2, axis=(1, 2))
            worst = float(np.min((self.sigma - closed) / np.linalg.norm(A_s, 2, axis=(1, 2))))
        if worst <= 0:
            raise InputError(f"tau_d + check_period = {span:g} s is not below tau_min = "
                             f"{self.tau_min:.4g} s: the plant checks (2.3) every "
                             "check_period and holds the input tau_d after the check that "
                             "fires, so no threshold keeps (2.3) until the next packet starts; "
                             f"take tau_d < {self.tau_min - self.check_period:.4g}",
                             key="tau_d")
        return float(worst)

    @property
    def absolute_term(self) -> float:
        """The epsilon of the rule: given, or 2 :attr:`state_error`."""
        return 2.0 * self.state_error if self.epsilon is None else self.epsilon

    def _packet(self, t: float, start: float, x_p: Array, v: Array,
                cert: dict[str, Any]) -> tuple[ControlPacket, bool]:
        # (2.3) on e = x - x_s about the predicted start: ||x(t) - x_p|| > sigma_c ||x_p - x_s||
        # + epsilon; the plant checks from the start on
        rule = RelativeErrorRule(self.coords.plant_state(x_p), self.sigma_check, self.check_period,
                                 self.max_interval, epsilon=self.absolute_term,
                                 origin=None if self.target is None else self.target.x)
        cert.update({"sigma": self.sigma, "sigma_check": self.sigma_check,
                     "epsilon": self.absolute_term})
        # the rule fires at the latest at the first check after max_interval; the input lasts
        # until the packet answering that report starts, tau_d later
        hold = self.max_interval + self.check_period + self.tau_d
        u = self.coords.plant_input(v)
        return ControlPacket(t=t, start=start if self.tau_d else None,
                             schedule=SampleAndHold(u[None, :], np.array([hold])), next_report=rule,
                             fallback=self.fallback(), certificate=cert), True

    def settings(self) -> dict[str, Any]:
        return {**super().settings(), "sigma_check": self.sigma_check,
                "epsilon": self.epsilon if self.epsilon is not None else "2 state_error"}


class SelfTriggeredFeedback(FloorMixin, _FeedbackTrigger):
    """Self-triggered state feedback: t_{k+1} = t_k + Gamma(x_p) (2.4), Gamma(x) being the
    first time at which (2.3) fails along the exact prediction under the clipped input (found
    on a grid of step ``check_period`` and refined by Brent's method to 1e-10); x_p = x(t_k) without
    delay, x(t_k + tau_d) with (module docstring).

    Takes the parameters of :class:`EventTriggeredFeedback` but ``epsilon`` (with tau_d below
    :attr:`tau_min` itself), and ``min_interval``: the floor of Gamma (default
    ``check_period``; raised to tau_d, since a report cannot come before the packet it answers
    starts).  A floored interval claims no decrease (its next theorem check is None).  The
    attributes :attr:`region` and :attr:`tau_min` are those of the event-triggered scheme.
    """

    name = "self-triggered-feedback"

    def __init__(self, *args: Any, min_interval: float | None = None, **kwargs: Any):
        super().__init__(*args, **kwargs)
        floor = (self.check_period if min_interval is None else
                 positive_scalar(min_interval, "min_interval", allow_zero=True))
        self.min_interval = max(floor, self.tau_d)

    def settings(self) -> dict[str, Any]:
        return {**super().settings(), "min_interval": self.min_interval}

    def interval(self, x: ArrayLike, v: ArrayLike | None = None) -> float:
        """Gamma(x) of (2.4) under the input v held (default sat_U(K x), what the plant gets)."""
        x = np.asarray(x, float)
        v = self.saturate(self.K @ x) if v is None else np.asarray(v, float)
        bound = self.sigma * np.linalg.norm(x)
        if bound == 0.0:
            return self.max_interval
        err = np.linalg.norm(self._A_s @ x + self._B_s @ v - x, axis=1)

        def excess(s: float) -> float:
            A_s, B_s = zoh(self.model.A, self.model.B, s)
            return float(np.linalg.norm(A_s @ x + B_s @ v - x)) - bound

        return self._crossing(err - bound, excess)

    def _packet(self, t: float, start: float, x_p: Array, v: Array,
                cert: dict[str, Any]) -> tuple[ControlPacket, bool]:
        gamma, floor = self.apply_floor(t, self.interval(x_p, v))
        cert["interval"] = gamma
        if floor is not None:
            cert["floor"] = floor
        # reported at t + gamma, the next packet starts at t + gamma + tau_d = start + gamma
        u = self.coords.plant_input(v)
        return ControlPacket(t=t, start=start if self.tau_d else None,
                             schedule=SampleAndHold(u[None, :], np.array([gamma])),
                             next_report=ReportAt(t + gamma), fallback=self.fallback(),
                             certificate=cert), floor is None
