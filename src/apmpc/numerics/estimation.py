"""State estimators for the plant node, and bounds on their estimation error.

The sensor samples y_j = C x(t_j) + D u(t_j) + v_j at t_j = j h (:class:`apmpc.models.
measurement.Sensor`).  Between samples the plant node propagates its estimate with the model
under the input it applies (exactly: :mod:`apmpc.loop.sensing`), which gives the prior
x^-_j; at a sample every estimator here corrects it the same way::

    x^_j = x^-_j + L_j (y_j - C x^-_j - D u_j)                                    (update)

and differs only in the gain L_j:

* :class:`KalmanFilter` (LTI): the steady-state gain L = P^- C' (C P^- C' + V)^{-1}, P^- from
  the filter's discrete algebraic Riccati equation for (A_h, C, W_h, V); or, with
  ``time_varying``, the covariance recursion P^-_j = A_h P_{j-1} A_h' + W_h,
  P_j = (I - L_j C) P^-_j (I - L_j C)' + L_j V L_j' (Joseph form);
* :class:`Luenberger` (LTI): a constant gain, given or placed (the poles of the error dynamics
  (I - L C) A_h);
* :class:`ExtendedKalmanFilter` (nonlinear f): the recursion of the time-varying Kalman filter
  with A_h replaced by e^{A(x^_{j-1}, u_{j-1}) h}, A = df/dx (CasADi's Jacobian).

A_h = e^{A h}; W_h = int_0^h e^{A s} W e^{A' s} ds is the process noise of one period for the
design intensity W ([plant] process_noise); V the covariance of v_j.

**Error bounds.**  With a constant gain the error at the samples, e_j = x(t_j) - x^_j, obeys
e_j = M e_{j-1} + (I - L C) d_j - L v_j, M = (I - L C) A_h, where d_j is the effect of the
plant's disturbance over one period (||d_j|| <= w_max int_0^h ||e^{A s}|| ds).  With M
stable, :meth:`ConstantGain.error_bound` gives

* bounded noise (||v_j||_2 <= v_max): the invariant bound
  ||e_j|| <= sum_k ||M^k L|| v_max + sum_k ||M^k (I - L C)|| d_max, which holds at every sample
  once it holds at one (and from the start when the initial error is inside it);
* Gaussian noise: the confidence bound sqrt(lambda_max(Sigma) chi2_n(p)) with Sigma the
  stationary error covariance (Sigma = M Sigma M' + L V L'), which holds at each sample with
  probability p (plus the deterministic part of the disturbance);

and between samples ||e(t)|| <= e^{mu(A) h} ||e_j|| + d_max (mu: the logarithmic 2-norm).
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from dataclasses import dataclass
from typing import Any

import casadi as ca
import numpy as np
import scipy.linalg as sla
from numpy.typing import ArrayLike
from scipy.signal import place_poles
from scipy.stats import chi2

from .._validation import Array, as_matrix, symmetric_psd
from ..errors import InputError
from ..models import LinearModel, NonlinearModel
from ..models.measurement import Sensor
from .discretization import van_loan

__all__ = ["ErrorBound", "Estimator", "ExtendedKalmanFilter", "KalmanFilter", "Luenberger",
           "check_observable", "series_norm"]

DEFAULT_PROCESS_NOISE = 1e-2
"""The design intensity W = 1e-2 I when [plant] process_noise is not given."""
DEFAULT_CONFIDENCE = 0.99
"""The probability of the confidence bound under Gaussian noise."""


def check_observable(A: ArrayLike, C: ArrayLike, *, key: str = "C") -> None:
    """Raise when (A, C) has an unobservable mode (the PBH test: rank [lambda I - A; C] < n
    for an eigenvalue lambda of A), naming the mode and its direction."""
    A = np.asarray(A, float)
    C = np.asarray(C, float)
    n = A.shape[0]
    lam, V = np.linalg.eig(A)
    scale = max(1.0, float(np.linalg.norm(A, 2)), float(np.linalg.norm(C, 2)))
    for k, mode in enumerate(lam):
        s = np.linalg.svd(np.vstack([mode * np.eye(n) - A, C]), compute_uv=False)
        if s[-1] <= 1e-9 * scale:
            direction = np.real_if_close(V[:, k] / V[np.argmax(np.abs(V[:, k])), k])
            value = complex(mode)
            shown = f"{value.real:.4g}" if abs(value.imag) < 1e-12 else f"{value:.4g}"
            raise InputError(f"(A, C) is not observable: the mode lambda = {shown} (direction "
                             f"{np.round(direction, 4).tolist()}) does not appear in y = C x",
                             key=key)


def series_norm(M: Array, X: Array, *, limit: int = 10000) -> float:
    """A sound upper bound of sum_{k >= 0} ||M^k X||_2 for a Schur-stable M: the partial sum
    up to the first K with q = ||M^K||_2 <= 1/2, divided by 1 - q (every later block of K terms
    is at most q times the one before)."""
    partial, P = 0.0, np.eye(M.shape[0])
    for _k in range(limit):
        partial += float(np.linalg.norm(P @ X, 2))
        P = M @ P
        q = float(np.linalg.norm(P, 2))
        if q <= 0.5:
            return partial / (1.0 - q)
    raise InputError("the estimator's error dynamics do not contract within "
                     f"{limit} samples", key="estimator")


def _log_norm(A: Array) -> float:
    """mu_2(A) = lambda_max((A + A') / 2): ||e^{A t}||_2 <= e^{mu t}."""
    return float(np.linalg.eigvalsh((A + A.T) / 2.0)[-1])


def _growth_integral(mu: float, h: float) -> float:
    """int_0^h e^{mu s} ds."""
    return h if abs(mu) < 1e-12 else math.expm1(mu * h) / mu


@dataclass(frozen=True)
class ErrorBound:
    """A bound on the estimation error ||x(t) - x^(t)||_2 at any time.

    Attributes
    ----------
    value : float
        The bound at any time (between samples too).
    at_samples : float
        The bound right after a correction.
    kind : {"invariant", "confidence"}
        Deterministic (bounded noise) or holding with probability ``confidence`` at each
        sample (Gaussian noise).
    confidence : float or None
    """

    value: float
    at_samples: float
    kind: str
    confidence: float | None = None

    def as_dict(self) -> dict[str, Any]:
        return {"value": self.value, "at_samples": self.at_samples, "kind": self.kind,
                "confidence": self.confidence}


def _process_noise(W: ArrayLike | None, n: int) -> Array:
    if W is None:
        return DEFAULT_PROCESS_NOISE * np.eye(n)
    raw = np.asarray(W, float)
    if raw.ndim == 0 or raw.ndim == 1:                   # std per state (or one for all)
        std = np.broadcast_to(raw, (n,)) if raw.size in (1, n) else None
        if std is None or not np.all(np.isfinite(std)) or np.any(std < 0):
            raise InputError(f"expected one standard deviation or {n}, non-negative, or an "
                             f"{n} x {n} covariance", key="process_noise")
        return np.diag(np.asarray(std, float) ** 2)
    return symmetric_psd(raw, "process_noise", n, definite=False)


def _discrete_noise(A: Array, W: Array, h: float) -> Array:
    """W_h = int_0^h e^{A s} W e^{A' s} ds."""
    return van_loan(A.T, W, h)[1]


class Estimator(ABC):
    """An estimator of the plant node (see the module docstring).

    Parameters
    ----------
    model : LinearModel or NonlinearModel
        The model the estimate is propagated with (between samples, by the plant node).
    sensor : Sensor
        What is measured, and how often.
    """

    kind: str

    def __init__(self, model: LinearModel | NonlinearModel, sensor: Sensor):
        if not isinstance(sensor, Sensor):
            raise InputError(f"expected an apmpc Sensor, got {type(sensor).__name__}",
                             key="sensor")
        sensor.check(model.n, model.m)
        self.model, self.sensor = model, sensor
        self.gain: Array = np.zeros((model.n, sensor.p))

    def reset(self) -> None:  # noqa: B027 -- a constant gain has nothing to forget
        """Forget the past (a new run)."""

    @abstractmethod
    def correct(self, j: int, x_prior: Array, u: Array, y: Array) -> Array:
        """x^_j from the prior x^-_j, the input u_j applied at t_j and the measurement y_j."""

    def innovation(self, x_prior: Array, u: Array, y: Array) -> Array:
        """y_j - C x^-_j - D u_j."""
        return y - self.sensor.output(x_prior, u)

    def error_bound(self, w_max: float = 0.0) -> ErrorBound | None:
        """A bound on ||x - x^||_2 for a plant disturbance ||w||_2 <= ``w_max`` (None when the
        estimator has none: the EKF)."""
        return None

    def describe(self) -> dict[str, Any]:
        return {"kind": self.kind, "gain": self.gain.tolist()}


class ConstantGain(Estimator):
    """An LTI estimator with a constant gain L: the update and the error bounds."""

    def __init__(self, model: LinearModel, sensor: Sensor):
        if not isinstance(model, LinearModel):
            raise InputError(f"the {self.kind} estimator needs a linear plant; use kind = "
                             "\"ekf\" for a nonlinear one", key="kind")
        super().__init__(model, sensor)
        self.A_h = sla.expm(model.A * sensor.period)
        check_observable(model.A, sensor.C)

    def _set_gain(self, L: Array) -> None:
        self.gain = L
        self.M = (np.eye(self.model.n) - L @ self.sensor.C) @ self.A_h
        rho = float(np.max(np.abs(np.linalg.eigvals(self.M))))
        if rho >= 1.0:
            raise InputError(f"the error dynamics (I - L C) A_h are not stable (spectral radius "
                             f"{rho:.4g} >= 1)", key="gain")

    def correct(self, j: int, x_prior: Array, u: Array, y: Array) -> Array:
        return x_prior + self.gain @ self.innovation(x_prior, u, y)

    def error_bound(self, w_max: float = 0.0) -> ErrorBound:
        """The invariant (bounded noise) or confidence (Gaussian noise) bound of the module
        docstring, between samples included."""
        A, h, L, C = self.model.A, self.sensor.period, self.gain, self.sensor.C
        G = np.eye(self.model.n) - L @ C
        mu = _log_norm(A)
        d_max = w_max * _growth_integral(mu, h)
        deterministic = series_norm(self.M, G) * d_max if d_max > 0 else 0.0
        noise = self.sensor.noise
        assert noise is not None
        v_max = noise.bound_2()
        if v_max is not None:
            at = series_norm(self.M, L) * v_max + deterministic
            kind, p = "invariant", None
        else:
            V = noise.covariance()
            Sigma = sla.solve_discrete_lyapunov(self.M, L @ V @ L.T)
            p = DEFAULT_CONFIDENCE
            at = math.sqrt(max(float(np.linalg.eigvalsh(Sigma)[-1]), 0.0)
                           * float(chi2.ppf(p, self.model.n))) + deterministic
            kind = "confidence"
        return ErrorBound(max(1.0, math.exp(mu * h)) * at + d_max, at, kind, p)


class KalmanFilter(ConstantGain):
    """The discrete Kalman filter at the sensor period (see the module docstring).

    Parameters
    ----------
    model : LinearModel
    sensor : Sensor
    process_noise : array_like, optional
        The design intensity W (n x n), or a standard deviation per state (default 1e-2 I).
    V : array_like, optional
        The design covariance of v_j (default: the sensor noise's, at least 1e-12 I).
    time_varying : bool
        Run the covariance recursion from ``P0`` instead of the steady-state gain.
    P0 : array_like, optional
        The prior covariance at t_0 (default: the steady-state P^-).
    """

    kind = "kalman"

    def __init__(self, model: LinearModel, sensor: Sensor, *,
                 process_noise: ArrayLike | None = None, V: ArrayLike | None = None,
                 time_varying: bool = False, P0: ArrayLike | None = None):
        super().__init__(model, sensor)
        n, p = model.n, sensor.p
        self.W = _process_noise(process_noise, n)
        self.W_h = _discrete_noise(model.A, self.W, sensor.period)
        assert sensor.noise is not None
        V = sensor.noise.covariance() if V is None else symmetric_psd(V, "V", p, definite=False)
        self.V = V + 1e-12 * np.eye(p) * max(1.0, float(np.trace(V)))
        C = sensor.C
        self.P_steady = sla.solve_discrete_are(self.A_h.T, C.T, self.W_h, self.V)
        self._set_gain(self._gain_for(self.P_steady))
        self.time_varying = bool(time_varying)
        self.P0 = self.P_steady if P0 is None else symmetric_psd(P0, "P0", n, definite=False)
        self.reset()

    def _gain_for(self, P_prior: Array) -> Array:
        C = self.sensor.C
        S = C @ P_prior @ C.T + self.V
        return np.linalg.solve(S, C @ P_prior).T

    def reset(self) -> None:
        self.P = self.P0.copy()           # the a-posteriori covariance; P^- at j = 0 is P0
        self._first = True

    def prior_covariance(self, F: Array, W_h: Array) -> Array:
        """P^-_j = F P_{j-1} F' + W_h (P0 at the first sample)."""
        if self._first:
            self._first = False
            return self.P.copy()
        return F @ self.P @ F.T + W_h

    def joseph(self, P_prior: Array, L: Array) -> Array:
        """(I - L C) P^- (I - L C)' + L V L'."""
        G = np.eye(self.model.n) - L @ self.sensor.C
        return G @ P_prior @ G.T + L @ self.V @ L.T

    def correct(self, j: int, x_prior: Array, u: Array, y: Array) -> Array:
        if not self.time_varying:
            return super().correct(j, x_prior, u, y)
        P_prior = self.prior_covariance(self.A_h, self.W_h)
        L = self._gain_for(P_prior)
        self.P = self.joseph(P_prior, L)
        self.gain = L
        return x_prior + L @ self.innovation(x_prior, u, y)

    def describe(self) -> dict[str, Any]:
        return {**super().describe(), "time_varying": self.time_varying,
                "process_noise": self.W.tolist()}


class Luenberger(ConstantGain):
    """A constant-gain observer: ``L`` given, or placed so that (I - L C) A_h has ``poles``.

    Parameters
    ----------
    model : LinearModel
    sensor : Sensor
    L : array_like, shape (n, p), optional
        The gain.
    poles : array_like, shape (n,), optional
        Eigenvalues of the sampled error dynamics, inside the unit disc (default: n distinct
        real poles from 0.3 to 0.4).
    """

    kind = "luenberger"

    def __init__(self, model: LinearModel, sensor: Sensor, *, L: ArrayLike | None = None,
                 poles: ArrayLike | None = None):
        super().__init__(model, sensor)
        n, p = model.n, sensor.p
        if L is not None and poles is not None:
            raise InputError("give the gain L or the poles, not both", key="poles")
        if L is not None:
            gain = as_matrix(L, "L", (n, p))
        else:
            chosen = (np.linspace(0.3, 0.4, n) if poles is None
                      else np.asarray(poles, complex).ravel())
            if chosen.size != n or np.any(np.abs(chosen) >= 1.0):
                raise InputError(f"expected {n} poles inside the unit disc", key="poles")
            CA = sensor.C @ self.A_h
            try:
                placed = place_poles(self.A_h.T, CA.T, chosen)
            except ValueError as exc:
                raise InputError(f"cannot place these poles: {exc}", key="poles") from exc
            gain = placed.gain_matrix.T           # (I - L C) A_h = A_h - L (C A_h)
        self._set_gain(np.asarray(gain, float))


class ExtendedKalmanFilter(Estimator):
    """The extended Kalman filter: the time-varying Kalman recursion with the sampled Jacobian
    F_j = e^{A(x^_{j-1}, u_{j-1}) h}, A = df/dx (see the module docstring).  On an LTI plant it
    is the time-varying :class:`KalmanFilter`.

    Parameters
    ----------
    model : NonlinearModel or LinearModel
    sensor : Sensor
    process_noise, V, P0 : optional
        As for :class:`KalmanFilter` (P0 default: W_h at the origin plus I).
    """

    kind = "ekf"

    def __init__(self, model: LinearModel | NonlinearModel, sensor: Sensor, *,
                 process_noise: ArrayLike | None = None, V: ArrayLike | None = None,
                 P0: ArrayLike | None = None):
        super().__init__(model, sensor)
        n, p = model.n, sensor.p
        self.W = _process_noise(process_noise, n)
        assert sensor.noise is not None
        V = sensor.noise.covariance() if V is None else symmetric_psd(V, "V", p, definite=False)
        self.V = V + 1e-12 * np.eye(p) * max(1.0, float(np.trace(V)))
        if isinstance(model, LinearModel):
            A = model.A
            self._jacobian = lambda x, u: A
        else:
            xs, us = ca.SX.sym("x", n), ca.SX.sym("u", model.m)
            jac = ca.Function("df_dx", [xs, us], [ca.jacobian(model.casadi_function(xs, us),
                                                               xs)])
            self._jacobian = lambda x, u: np.asarray(jac(x, u), float)
        self.P0 = (np.eye(n) if P0 is None else symmetric_psd(P0, "P0", n, definite=False))
        self.reset()

    def reset(self) -> None:
        self.P = self.P0.copy()
        self._last: tuple[Array, Array] | None = None

    def correct(self, j: int, x_prior: Array, u: Array, y: Array) -> Array:
        h = self.sensor.period
        if self._last is None:
            P_prior = self.P
        else:
            A = self._jacobian(*self._last)
            F, W_h = sla.expm(A * h), _discrete_noise(A, self.W, h)
            P_prior = F @ self.P @ F.T + W_h
        C = self.sensor.C
        S = C @ P_prior @ C.T + self.V
        L = np.linalg.solve(S, C @ P_prior).T
        G = np.eye(self.model.n) - L @ C
        self.P = G @ P_prior @ G.T + L @ self.V @ L.T
        self.gain = L
        x_post = x_prior + L @ self.innovation(x_prior, u, y)
        self._last = (x_post, np.asarray(u, float))
        return x_post


ESTIMATORS = {"kalman": KalmanFilter, "luenberger": Luenberger, "ekf": ExtendedKalmanFilter}
"""The estimators by ``[estimator] kind`` ("none": the plant reports its measurement)."""

