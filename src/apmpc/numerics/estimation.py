"""State estimators for the plant node, and bounds on their estimation error.

The sensor samples y_j = C x(t_j) + D u(t_j) + v_j at t_j = j h (:class:`apmpc.models.
measurement.Sensor`).  Between samples the plant node propagates its estimate with the model
under the input it applies (:meth:`Estimator.predict`, called by :mod:`apmpc.loop.sensing`:
exactly for an LTI model, by :data:`EKF_STEPS` Runge-Kutta steps per period for the EKF's
nonlinear one), which gives the prior x^-_j; at a sample every estimator here corrects it the
same way::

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

The prediction and the correction run in the plant node's arithmetic (the section of that name
below): one fixed order of IEEE operations, the generated C node's, so that the Python and the
C node hold the same estimate bit for bit.

A_h = e^{A h}; W_h = int_0^h e^{A s} W e^{A' s} ds is the process noise of one period for the
design intensity W ([plant] process_noise); V the covariance of v_j.

**Error bounds** (:meth:`Estimator.error_bound`).  The error at the samples, e_j = x(t_j) - x^_j,
obeys, with G_j = I - L_j C and M_j = G_j A_h,

    e_0 = G_0 e^-_0 - L_0 v_0,     e_j = M_j e_{j-1} + G_j d_j - L_j v_j   (j >= 1),

e^-_0 = x(t_0) - x^-_0 the error of the prior and d_j the effect of the plant's disturbance over
one period (||d_j|| <= d_max = w_max int_0^h e^{mu s} ds, mu the logarithmic 2-norm of A).  So
with Phi(j, i) = M_j ... M_{i+1} (Phi(j, j) = I)

    e_j = Phi(j, 0) G_0 e^-_0 + sum_{i=1}^{j} Phi(j, i) G_i d_i - sum_{i=0}^{j} Phi(j, i) L_i v_i.

A constant gain (Luenberger, the steady-state Kalman filter) has L_j = L, Phi(j, i) = M^{j-i};
the time-varying Kalman filter has the gains L_j of its Riccati recursion from P0, constant
once the recursion has reached its fixed point (to rounding; the bound uses the gains the filter
computes).  With ||e^-_0||_2 <= e0_max (``initial_error``, or by default the largest
||x - x^-_0||_2 over the state constraints' box), every sample j of the run has

* bounded noise (||v_j||_2 <= v_max), the **deterministic** bound
  b_j = ||Phi(j,0) G_0|| e0_max + d_max sum_{i=1}^{j} ||Phi(j,i) G_i||
        + v_max sum_{i=0}^{j} ||Phi(j,i) L_i||;
* Gaussian noise v_j ~ N(0, V), the **chance** bound
  b_j = ||Phi(j,0) G_0|| e0_max + d_max sum_{i=1}^{j} ||Phi(j,i) G_i|| + sqrt(lambda_max(S_j) c),
  S_j = M_j S_{j-1} M_j' + L_j V L_j' (S_0 = L_0 V L_0') the covariance of the noise's part of
  e_j and c the chi-square quantile chi2_n(1 - p/N): the noise part leaves the ball at sample j
  with probability at most p/N, so (a union bound) the bound fails at some of the run's N
  samples with probability at most p (``probability``, default 0.01).  Without N it is a
  per-sample statement (probability p at each sample).

The norms are the 2-norms of the matrix products themselves (computed, not over-bounded); the
sums of norms are the triangle inequality.  b_j changes with j (it starts at about e0_max and
settles at the series of the old steady bound); its largest value over the run, or over all j
(the products decay: once the terms that M keeps multiplying are below 1e-6 of the bound, the
rest is bounded by sup_m ||M^m|| times them plus :func:`series_norm`), is
:attr:`ErrorBound.at_samples`.  Between samples ||e(t)|| <= max(1, e^{mu h}) b_j + d_max
(:attr:`ErrorBound.value`).  No set is claimed invariant: the bound is per sample.
"""

from __future__ import annotations

import math
from abc import ABC, abstractmethod
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from typing import Any

import casadi as ca
import numpy as np
import scipy.linalg as sla
from numpy.typing import ArrayLike

from .._validation import Array, as_matrix, in_interval, positive_scalar, symmetric_psd
from ..errors import InputError
from ..models import LinearModel, NonlinearModel
from ..models.measurement import Sensor
from .discretization import van_loan
from .node_arithmetic import (
    EKF_STEPS,
    covariance_prior,
    flat,
    kalman_step,
    lti_generator,
    node_expm,
)

__all__ = ["EKF_STEPS", "ErrorBound", "Estimator", "ExtendedKalmanFilter", "KalmanFilter",
           "Luenberger", "check_observable", "node_expm", "run_samples", "series_norm"]

DEFAULT_PROCESS_NOISE = 1e-2
"""The design intensity W = 1e-2 I when [plant] process_noise is not given."""
DEFAULT_PROBABILITY = 0.01
"""The chance bound's probability of failing at some sample of the run (Gaussian noise)."""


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


def series_norm(M: Array, X: Array, *, limit: int = 100000) -> float:
    """A sound upper bound of sum_{k >= 0} ||M^k X||_2 for a Schur-stable M: the partial sum
    up to the first K with q = ||M^K||_2 <= 0.01, divided by 1 - q (every later block of K
    terms is at most q times the one before; so within 1 % of the sum)."""
    partial, P = 0.0, np.eye(M.shape[0])
    for _k in range(limit):
        partial += _norm(P @ X)
        P = M @ P
        q = _norm(P)
        if q <= 0.01:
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
    """A bound on the estimation error ||x(t) - x^(t)||_2 over a run (see the module docstring).

    Attributes
    ----------
    value : float
        The largest bound at any time (between samples too): the e_max a strategy may use.
    at_samples : float
        The largest b_j, right after a correction.
    steady : float
        The bound once the initial error has decayed (the limit of b_j).
    kind : {"deterministic", "chance"}
        Bounded noise (holds at every sample, surely) or Gaussian noise (holds at every sample
        of the run with probability at least 1 - ``probability`` when ``samples`` is given; at
        each sample with that probability otherwise).
    initial_error : float
        e0_max, the bound on ||x(t_0) - x^-_0||_2 it starts from.
    initial_error_source : str
        Where e0_max comes from (given, or the default from the state constraints).
    probability : float or None
        Chance bound: the probability that it fails.
    samples : int or None
        Chance bound: N, the run's samples the union bound is over (None: per sample).
    """

    value: float
    at_samples: float
    steady: float
    kind: str
    initial_error: float
    initial_error_source: str
    probability: float | None = None
    samples: int | None = None
    sequence: Callable[[int], Array] | None = field(default=None, repr=False, compare=False)

    def per_sample(self, count: int) -> Array:
        """b_j for the samples j = 0 .. count - 1 (right after each correction)."""
        assert self.sequence is not None
        return self.sequence(count)

    def as_dict(self) -> dict[str, Any]:
        return {"value": self.value, "at_samples": self.at_samples, "steady": self.steady,
                "kind": self.kind, "initial_error": self.initial_error,
                "initial_error_source": self.initial_error_source,
                "probability": self.probability, "samples": self.samples,
                "confidence": None if self.probability is None else 1.0 - self.probability}


def run_samples(duration: float, period: float) -> int:
    """The sensor samples of a run of ``duration``: t_j = j h for j h <= duration."""
    return math.floor(duration / period + 1e-9) + 1


def _norms(S: Array) -> Array:
    """The 2-norm of every matrix of a stack (k, n, q)."""
    if S.shape[0] == 0:
        return np.zeros(0)
    if S.shape[2] == 1:
        return np.asarray(np.sqrt(np.einsum("kij,kij->k", S, S)), float)
    return np.asarray(np.linalg.svd(S, compute_uv=False)[:, 0], float)


def _norm(X: Array) -> float:
    """||X||_2 of one matrix."""
    return float(_norms(X[None, :, :])[0])


def _lambda_max(S: Array) -> float:
    return max(float(np.linalg.eigvalsh((S + S.T) / 2.0)[-1]), 0.0)


class _ErrorRecursion:
    """The error recursion of the module docstring for the gains L_0 .. L_J (L_j = L_J for
    j >= J): :meth:`walk` yields, sample after sample, the deterministic part of b_j, the
    noise covariance S_j, and what the constant M = (I - L_J C) A_h keeps multiplying (for the
    bound over all later samples)."""

    def __init__(self, A_h: Array, C: Array, gains: list[Array]):
        self.A_h, self.C, self.gains = A_h, C, gains
        n = A_h.shape[0]
        L = gains[-1]
        self.L, self.G = L, np.eye(n) - L @ C
        self.M = self.G @ A_h
        # sup_m ||M^m|| <= max_{i < K} ||M^i|| with ||M^K|| <= 1/2
        P, peak = np.eye(n), 1.0
        for _k in range(10000):
            P = self.M @ P
            q = float(np.linalg.norm(P, 2))
            if q <= 0.5:
                break
            peak = max(peak, q)
        else:
            raise InputError("the estimator's error dynamics do not contract within 10000 "
                             "samples", key="estimator")
        self.peak = peak

    def walk(self, e0: float, v_max: float | None, d_max: float, V: Array | None
             ) -> Iterator[tuple[float, Array | None, float, Array | None]]:
        """(det_j, S_j, rest_j, S_rest_j) for j = 0, 1, ...: det_j the bound without the
        Gaussian part (e0, d and, for bounded noise, v), S_j the noise covariance (None for
        bounded noise); rest_j, S_rest_j the parts of det_j, S_j that only the constant M
        propagates from j on (the initial error and the terms of the gains before L_J)."""
        A_h, C, gains, J = self.A_h, self.C, self.gains, len(self.gains) - 1
        n = A_h.shape[0]
        M, L, G = self.M, self.L, self.G
        v = 0.0 if v_max is None else v_max
        T = np.eye(n) - gains[0] @ C                       # Phi(j, 0) G_0
        SL = gains[0][None, :, :]                          # Phi(j, i) L_i, i <= min(j, J)
        SG = np.zeros((0, n, n))                           # Phi(j, i) G_i, 1 <= i <= min(j, J)
        tail_L = tail_G = 0.0                              # the terms of i > J: powers of M
        P = np.eye(n)                                      # M^{j - J - 1}
        S_old = np.zeros((n, n)) if V is None else gains[0] @ V @ gains[0].T
        S_new = np.zeros((n, n))
        j = 0
        while True:
            own = _norm(T) * e0 + (d_max * float(np.sum(_norms(SG))) if d_max else 0.0) \
                + (v * float(np.sum(_norms(SL))) if v else 0.0)
            det = own + d_max * tail_G + v * tail_L
            if V is None:
                yield det, None, own, None
            else:
                yield det, S_old + S_new, own, S_old
            j += 1
            Lj = gains[min(j, J)]
            Gj = np.eye(n) - Lj @ C
            Mj = Gj @ A_h
            T, SL, SG = Mj @ T, Mj @ SL, Mj @ SG
            if V is not None:
                S_old = Mj @ S_old @ Mj.T
            if j <= J:
                SL = np.concatenate([SL, Lj[None, :, :]])
                SG = np.concatenate([SG, Gj[None, :, :]])
                if V is not None:
                    S_old = S_old + Lj @ V @ Lj.T
            else:
                tail_L += _norm(P @ L) if v else 0.0
                tail_G += _norm(P @ G) if d_max else 0.0
                P = M @ P
                if V is not None:
                    S_new = M @ S_new @ M.T + L @ V @ L.T


def _chi2_level(probability: float, samples: int | None, n: int) -> float:
    """c with P(chi2_n > c) = p / N (p per sample without N)."""
    from scipy.stats import chi2  # here: scipy.stats takes ~0.5 s to import
    return float(chi2.ppf(1.0 - probability / (1 if samples is None else samples), n))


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
        self._C = flat(sensor.C)
        self._D = None if sensor.D is None else flat(sensor.D)
        self._AB = ((flat(model.A), flat(model.B)) if isinstance(model, LinearModel)
                    else None)
        self._transitions: dict[tuple[bool, float], tuple[list[float], int]] = {}

    def reset(self) -> None:  # noqa: B027 -- a constant gain has nothing to forget
        """Forget the past (a new run)."""

    @abstractmethod
    def correct(self, j: int, x_prior: Array, u: Array, y: Array) -> Array:
        """x^_j from the prior x^-_j, the input u_j applied at t_j and the measurement y_j."""

    def predict(self, x: Array, tau: float, u: Array, slope: Array | None = None) -> Array:
        """x^ propagated over ``tau`` under the input u(t) = u + slope (t - t_0) (a hold:
        ``slope`` None), with the estimator's model and no disturbance; in the node's order of
        operations (the module's section "the node's arithmetic").

        An LTI model is propagated exactly: z(tau) = e^{F tau} z(0) of the lifted generator
        (z = [x; u], or [x; u; du/dt] under a ramp), e^{F tau} by :func:`node_expm` (kept per
        tau: a function of tau alone).  A nonlinear model: :class:`ExtendedKalmanFilter`."""
        assert self._AB is not None
        n, m, ramp = self.model.n, self.model.m, slope is not None
        key = (ramp, float(tau))
        found = self._transitions.get(key)
        if found is None:
            if len(self._transitions) >= 4096:
                self._transitions.clear()
            F, q = lti_generator(*self._AB, n, m, float(tau), ramp)
            found = self._transitions[key] = (node_expm(F, q), q)
        E, q = found
        z = [*flat(x), *flat(u), *(flat(slope) if slope is not None else ())]
        out = np.empty(n)
        for i in range(n):
            s = 0.0
            for k in range(q):
                s += E[i * q + k] * z[k]
            out[i] = s
        return out

    def innovation(self, x_prior: Array, u: Array, y: Array) -> Array:
        """y_j - C x^-_j - D u_j (in the node's order of operations)."""
        return np.array(self._innovation(flat(x_prior), flat(u), flat(y)))

    def _innovation(self, x: list[float], u: list[float], y: list[float]) -> list[float]:
        n, m, p = self.model.n, self.model.m, self.sensor.p
        C, D = self._C, self._D
        out = []
        for i in range(p):
            s = 0.0
            for k in range(n):
                s += C[i * n + k] * x[k]
            if D is not None:
                d = 0.0
                for k in range(m):
                    d += D[i * m + k] * u[k]
                s += d
            out.append(y[i] - s)
        return out

    def _update(self, x_prior: Array, u: Array, y: Array, L: list[float]) -> Array:
        """x^- + L (y - C x^- - D u), L (n x p) row-major."""
        x = flat(x_prior)
        innov = self._innovation(x, flat(u), flat(y))
        p = self.sensor.p
        out = np.empty(len(x))
        for i in range(len(x)):
            s = 0.0
            for k in range(p):
                s += L[i * p + k] * innov[k]
            out[i] = x[i] + s
        return out

    use_chance_bound: bool = False
    """Whether a chance bound (Gaussian noise) may be used as e_max (:func:`apmpc.loop.sensing.
    inform`)."""

    def error_bound(self, w_max: float = 0.0, *, x_hat0: Array | None = None,
                    state_box: tuple[Array, Array] | None = None,
                    samples: int | None = None) -> ErrorBound | None:
        """A bound on ||x - x^||_2 for a plant disturbance ||w||_2 <= ``w_max``, from the prior
        ``x_hat0`` (default zero; the initial error's default uses it with ``state_box``, the
        hard state bounds (x_min, x_max)), over a run of ``samples`` sensor samples (None: all
        j); None when the estimator has none (the EKF)."""
        return None

    def describe(self) -> dict[str, Any]:
        return {"kind": self.kind, "gain": self.gain.tolist()}


class ConstantGain(Estimator):
    """An LTI estimator (a constant gain L, or the gains of the Kalman recursion): the update
    and the error bounds.

    Parameters
    ----------
    model : LinearModel
    sensor : Sensor
    initial_error : float, optional
        e0_max >= ||x(t_0) - x^-_0||_2, the bound on the prior's error (default: the largest
        ||x - x^-_0||_2 over the state constraints' box; required when the state is not
        bounded).
    use_chance_bound : bool
        Under Gaussian noise, let the strategies use the chance bound as e_max (default False:
        they are told 0, and the run warns that no deterministic guarantee covers the error).
    probability : float
        The chance bound's probability of failing over the run (default 0.01).
    """

    def __init__(self, model: LinearModel, sensor: Sensor, *,
                 initial_error: float | None = None, use_chance_bound: bool = False,
                 probability: float = DEFAULT_PROBABILITY):
        if not isinstance(model, LinearModel):
            raise InputError(f"the {self.kind} estimator needs a linear plant; use kind = "
                             "\"ekf\" for a nonlinear one", key="kind")
        super().__init__(model, sensor)
        self.A_h = sla.expm(model.A * sensor.period)
        check_observable(model.A, sensor.C)
        self.initial_error = (None if initial_error is None
                              else positive_scalar(initial_error, "initial_error",
                                                   allow_zero=True))
        self.use_chance_bound = bool(use_chance_bound)
        self.probability = in_interval(probability, "probability", 0.0, 1.0, closed="()")

    def _set_gain(self, L: Array) -> None:
        self.gain = L
        self._L = flat(L)
        self.M = (np.eye(self.model.n) - L @ self.sensor.C) @ self.A_h
        rho = float(np.max(np.abs(np.linalg.eigvals(self.M))))
        if rho >= 1.0:
            raise InputError(f"the error dynamics (I - L C) A_h are not stable (spectral radius "
                             f"{rho:.4g} >= 1)", key="gain")

    def correct(self, j: int, x_prior: Array, u: Array, y: Array) -> Array:
        return self._update(x_prior, u, y, self._L)

    def bound_gains(self, samples: int | None = None) -> list[Array]:
        """The gains L_0 .. L_J the error bound follows (L_j = L_J for j >= J): the constant
        gain."""
        return [self.gain]

    def prior_error(self, x_hat0: Array | None, state_box: tuple[Array, Array] | None
                    ) -> tuple[float, str]:
        """(e0_max, where it comes from): ``initial_error``, or the largest ||x - x^-_0||_2
        over the box x_min <= x <= x_max."""
        if self.initial_error is not None:
            return self.initial_error, "given (initial_error)"
        n = self.model.n
        lo, hi = state_box if state_box is not None else (np.full(n, -np.inf),
                                                          np.full(n, np.inf))
        if not (np.all(np.isfinite(lo)) and np.all(np.isfinite(hi))):
            raise InputError("the error bound starts from a bound on ||x(t_0) - x^-_0||_2 and "
                             "the state constraints do not bound every state: give "
                             "initial_error", key="initial_error")
        prior = np.zeros(n) if x_hat0 is None else np.asarray(x_hat0, float)
        far = np.maximum(np.abs(hi - prior), np.abs(prior - lo))
        return float(np.linalg.norm(far)), "largest ||x - x_hat0|| over the state box"

    def error_bound(self, w_max: float = 0.0, *, x_hat0: Array | None = None,
                    state_box: tuple[Array, Array] | None = None,
                    samples: int | None = None) -> ErrorBound:
        """The deterministic (bounded noise) or chance (Gaussian noise) bound of the module
        docstring, from the prior's error bound, between samples included."""
        model = self.model
        assert isinstance(model, LinearModel)
        A, h, C, n = model.A, self.sensor.period, self.sensor.C, model.n
        e0, source = self.prior_error(x_hat0, state_box)
        mu = _log_norm(A)
        d_max = w_max * _growth_integral(mu, h)
        noise = self.sensor.noise
        assert noise is not None
        v_max = noise.bound_2()
        V = None if v_max is not None else noise.covariance()
        p = None if V is None else self.probability
        c = 0.0 if p is None else _chi2_level(p, samples, n)
        rec = _ErrorRecursion(self.A_h, C, self.bound_gains(samples))
        det_steady = series_norm(rec.M, rec.G) * d_max if d_max > 0 else 0.0
        lam_inf = 0.0
        if V is not None:
            lam_inf = _lambda_max(sla.solve_discrete_lyapunov(rec.M, rec.L @ V @ rec.L.T))
        elif v_max is not None and v_max > 0:
            det_steady += series_norm(rec.M, rec.L) * v_max
        steady = det_steady + math.sqrt(lam_inf * c)

        def radius(det: float, S: Array | None) -> float:
            return det if S is None else det + math.sqrt(_lambda_max(S) * c)

        def sequence(count: int) -> Array:
            walk = rec.walk(e0, v_max, d_max, V)
            return np.array([radius(*next(walk)[:2]) for _ in range(count)])

        best, tail = 0.0, math.inf
        J = len(rec.gains) - 1
        for j, (det, S, own, S_own) in enumerate(rec.walk(e0, v_max, d_max, V)):
            best = max(best, radius(det, S))
            if samples is not None and j + 1 >= samples:
                tail = best
                break
            if j >= J:
                # every later sample: M^m (what M propagates from j) plus the series
                tail = rec.peak * own + det_steady + (0.0 if S_own is None else math.sqrt(
                    (rec.peak ** 2 * _lambda_max(S_own) + lam_inf) * c))
                if (tail <= best if samples is not None
                        else tail - steady <= 1e-6 * max(best, steady, 1e-300)):
                    break
            if j > 10 ** 6:
                raise InputError("the estimation error bound does not settle within 10^6 "
                                 "samples", key="estimator")
        at = max(best, tail)
        return ErrorBound(max(1.0, math.exp(mu * h)) * at + d_max, at, steady,
                          "deterministic" if V is None else "chance", e0, source, p,
                          None if V is None else samples, sequence)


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
        Run the covariance recursion from ``P0`` instead of the steady-state gain (the error
        bound then follows the recursion's gains).
    P0 : array_like, optional
        The prior covariance at t_0 (default: the steady-state P^-).
    initial_error, use_chance_bound, probability : optional
        The error bound's prior and its use (:class:`ConstantGain`).
    """

    kind = "kalman"

    def __init__(self, model: LinearModel, sensor: Sensor, *,
                 process_noise: ArrayLike | None = None, V: ArrayLike | None = None,
                 time_varying: bool = False, P0: ArrayLike | None = None,
                 initial_error: float | None = None, use_chance_bound: bool = False,
                 probability: float = DEFAULT_PROBABILITY):
        super().__init__(model, sensor, initial_error=initial_error,
                         use_chance_bound=use_chance_bound, probability=probability)
        n, p = model.n, sensor.p
        self.W = _process_noise(process_noise, n)
        self.W_h = _discrete_noise(model.A, self.W, sensor.period)
        assert sensor.noise is not None
        V = sensor.noise.covariance() if V is None else symmetric_psd(V, "V", p, definite=False)
        self.V = V + 1e-12 * np.eye(p) * max(1.0, float(np.trace(V)))
        C = sensor.C
        self.P_steady = sla.solve_discrete_are(self.A_h.T, C.T, self.W_h, self.V)
        self.steady_gain = self._gain_for(self.P_steady)
        self._set_gain(self.steady_gain)
        self.time_varying = bool(time_varying)
        self.P0 = self.P_steady if P0 is None else symmetric_psd(P0, "P0", n, definite=False)
        self.reset()

    def _gain_for(self, P_prior: Array) -> Array:
        return self._step(flat(P_prior))[0]

    def _step(self, P_prior: list[float]) -> tuple[Array, list[float]]:
        """(L, P) of a sample from P^- (:func:`kalman_step`, the node's arithmetic)."""
        n, p = self.model.n, self.sensor.p
        L, P = kalman_step(P_prior, self._C, flat(self.V), n, p)
        return np.array(L).reshape(n, p), P

    def reset(self) -> None:
        self.P = self.P0.copy()           # the a-posteriori covariance; P^- at j = 0 is P0
        self._first = True

    def bound_gains(self, samples: int | None = None) -> list[Array]:
        """The steady-state gain; with ``time_varying`` the gains L_0, L_1, ... of the
        covariance recursion from P0 (the filter's own arithmetic), up to its fixed point (to
        1e-13 relative) or the run's ``samples``."""
        if not self.time_varying:
            return [self.steady_gain]
        limit = 10 ** 5 if samples is None else samples
        n, A_h, W_h = self.model.n, flat(self.A_h), flat(self.W_h)
        P_prior = flat(self.P0)
        gains: list[Array] = []
        for _j in range(limit):
            L, P = self._step(P_prior)
            if gains and np.allclose(L, gains[-1], rtol=1e-13, atol=0.0):
                return gains
            gains.append(L)
            P_prior = covariance_prior(A_h, P, W_h, n)
        if samples is None:
            raise InputError(f"the covariance recursion from P0 does not settle within {limit} "
                             "samples", key="P0")
        return gains

    def correct(self, j: int, x_prior: Array, u: Array, y: Array) -> Array:
        if not self.time_varying:
            return super().correct(j, x_prior, u, y)
        n = self.model.n
        P_prior = (flat(self.P) if self._first
                   else covariance_prior(flat(self.A_h), flat(self.P), flat(self.W_h), n))
        self._first = False
        self.gain, P = self._step(P_prior)
        self.P = np.array(P).reshape(n, n)
        return self._update(x_prior, u, y, flat(self.gain))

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
    initial_error, use_chance_bound, probability : optional
        The error bound's prior and its use (:class:`ConstantGain`).
    """

    kind = "luenberger"

    def __init__(self, model: LinearModel, sensor: Sensor, *, L: ArrayLike | None = None,
                 poles: ArrayLike | None = None, initial_error: float | None = None,
                 use_chance_bound: bool = False, probability: float = DEFAULT_PROBABILITY):
        super().__init__(model, sensor, initial_error=initial_error,
                         use_chance_bound=use_chance_bound, probability=probability)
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
            from scipy.signal import place_poles  # here: scipy.signal takes ~1 s to import
            try:
                placed = place_poles(self.A_h.T, CA.T, chosen)
            except ValueError as exc:
                raise InputError(f"cannot place these poles: {exc}", key="poles") from exc
            gain = placed.gain_matrix.T           # (I - L C) A_h = A_h - L (C A_h)
        self._set_gain(np.asarray(gain, float))


class ExtendedKalmanFilter(Estimator):
    """The extended Kalman filter: the time-varying Kalman recursion with the sampled Jacobian
    F_j = e^{A(x^_{j-1}, u_{j-1}) h}, A = df/dx (see the module docstring), and W_h(A) of Van
    Loan's block exponential.  Between samples x^ follows :data:`EKF_STEPS` classical
    Runge-Kutta steps per period of x' = f(x, u) (:meth:`predict`).  On an LTI plant it is the
    time-varying :class:`KalmanFilter`: F = e^{A h} and W_h computed once, and x^ propagated
    exactly.

    Parameters
    ----------
    model : NonlinearModel or LinearModel
    sensor : Sensor
    process_noise, V, P0 : optional
        As for :class:`KalmanFilter` (P0 default: I).

    Attributes
    ----------
    A_h, W_h : ndarray or None
        An LTI plant's e^{A h} and W_h (None: a nonlinear one).
    step_function, jacobian_function : casadi.Function or None
        A nonlinear plant's RK4 step ``apmpc_ekf_step`` (x, u, s, dt) -> x+ of
        x' = f(x, u + s t) (s the input's slope over the step) and ``apmpc_ekf_jac``
        (x, u) -> df/dx (dense): the functions the C node is generated from
        (:mod:`apmpc.nodegen`), evaluated here by CasADi in the same order of operations.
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
        self.A_h: Array | None = None
        self.W_h: Array | None = None
        self.step_function: ca.Function | None = None
        self.jacobian_function: ca.Function | None = None
        if isinstance(model, LinearModel):
            Phi, self.W_h = van_loan(model.A.T, self.W, sensor.period)
            self.A_h = Phi.T
        else:
            self.step_function, self.jacobian_function = _ekf_functions(model)
        self.P0 = (np.eye(n) if P0 is None else symmetric_psd(P0, "P0", n, definite=False))
        self.reset()

    def reset(self) -> None:
        self.P = self.P0.copy()
        self._last: tuple[Array, Array] | None = None

    def predict(self, x: Array, tau: float, u: Array, slope: Array | None = None) -> Array:
        """x^ over ``tau``: exactly for an LTI plant (:meth:`Estimator.predict`); otherwise
        ceil(EKF_STEPS tau / h) RK4 steps of ``step_function`` (u + s (i dt) at the start of
        step i, dt = tau / steps)."""
        if self.step_function is None:
            return super().predict(x, tau, u, slope)
        steps = max(1, math.ceil(EKF_STEPS * tau / self.sensor.period - 1e-6))
        dt = tau / steps
        u0 = flat(u)
        s = [0.0] * len(u0) if slope is None else flat(slope)
        xk: Any = np.asarray(x, float)
        for i in range(steps):
            xk = self.step_function(xk, [u0[k] + s[k] * (i * dt) for k in range(len(u0))], s,
                                    dt)
        return np.asarray(xk, float).ravel()

    def _transition(self, x: Array, u: Array) -> tuple[list[float], list[float]]:
        """(F, W_h) at the last estimate: Van Loan's e^{[[-A, W], [0, A']] h} (F: its lower
        right block transposed; W_h = Phi' E_12, symmetrised), A = df/dx (x, u)."""
        assert self.jacobian_function is not None
        n, h = self.model.n, self.sensor.period
        q = 2 * n
        A = np.asarray(self.jacobian_function(x, u), float)
        W = flat(self.W)
        M = [0.0] * (q * q)
        for i in range(n):
            for j in range(n):
                M[i * q + j] = -float(A[i, j]) * h
                M[i * q + n + j] = W[i * n + j] * h
                M[(n + i) * q + n + j] = float(A[j, i]) * h
        E = node_expm(M, q)
        F, W_h = [0.0] * (n * n), [0.0] * (n * n)
        for i in range(n):
            for j in range(n):
                g = 0.0
                for k in range(n):
                    g += E[(n + k) * q + n + i] * E[k * q + n + j]
                W_h[i * n + j] = g
                F[i * n + j] = E[(n + j) * q + n + i]
        for i in range(n):
            for j in range(i):
                W_h[i * n + j] = W_h[j * n + i] = 0.5 * (W_h[i * n + j] + W_h[j * n + i])
        return F, W_h

    def correct(self, j: int, x_prior: Array, u: Array, y: Array) -> Array:
        n, p = self.model.n, self.sensor.p
        if self._last is None:
            P_prior = flat(self.P)
        else:
            F, W_h = ((flat(self.A_h), flat(self.W_h))
                      if self.A_h is not None and self.W_h is not None
                      else self._transition(*self._last))
            P_prior = covariance_prior(F, flat(self.P), W_h, n)
        L, P = kalman_step(P_prior, self._C, flat(self.V), n, p)
        self.P = np.array(P).reshape(n, n)
        self.gain = np.array(L).reshape(n, p)
        x_post = self._update(x_prior, u, y, L)
        self._last = (x_post, np.array(u, float))
        return x_post


def _ekf_functions(model: NonlinearModel) -> tuple[ca.Function, ca.Function]:
    """The EKF's CasADi Functions (SX): ``apmpc_ekf_step`` (x, u, s, dt) -> x+, one classical
    Runge-Kutta step of x' = f(x, u + s t), and ``apmpc_ekf_jac`` (x, u) -> A = df/dx."""
    x, u = ca.SX.sym("x", model.n), ca.SX.sym("u", model.m)
    s, dt = ca.SX.sym("s", model.m), ca.SX.sym("dt")
    f = model.casadi_function
    k1 = f(x, u)
    k2 = f(x + dt / 2 * k1, u + dt / 2 * s)
    k3 = f(x + dt / 2 * k2, u + dt / 2 * s)
    k4 = f(x + dt * k3, u + dt * s)
    step = ca.Function("apmpc_ekf_step", [x, u, s, dt],
                       [ca.densify(x + dt / 6 * (k1 + 2 * k2 + 2 * k3 + k4))],
                       ["x", "u", "s", "dt"], ["x_next"])
    # dense: the C node reads A column-major, structural zeros included
    jac = ca.Function("apmpc_ekf_jac", [x, u], [ca.densify(ca.jacobian(f(x, u), x))],
                      ["x", "u"], ["A"])
    return step, jac


ESTIMATORS = {"kalman": KalmanFilter, "luenberger": Luenberger, "ekf": ExtendedKalmanFilter}
"""The estimators by ``[estimator] kind`` ("none": the plant reports its measurement)."""

