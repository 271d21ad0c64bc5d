"""Output feedback at the plant node: the sensor samples y, an estimator keeps x^, and the node
sees x^ only.

:class:`ObservedDrive` wraps the drive of the true plant (:class:`apmpc.loop.engine.
ModelDrive`) and is what the event engine propagates.  Its state :attr:`ObservedDrive.x` --
the state the plant node measures, evaluates its event rules on and reports -- is the estimate:

* at every sensor instant t_j = j h it samples y_j = C x(t_j) + D u(t_j) + v_j from the true
  plant (counted in ``ledger.sensor_samples``) and corrects the estimate
  (:meth:`apmpc.numerics.estimation.Estimator.correct`);
* between samples the estimate follows the estimator's model under the input the node applies,
  without disturbance (:meth:`apmpc.numerics.estimation.Estimator.predict`: exactly for an LTI
  model, by fixed Runge-Kutta steps for the EKF's), in the C node's order of operations.

Without an estimator (``[estimator] kind = "none"``, C = I) the node reads the noisy
measurement y = x + v itself, fresh at every instant it acts.

The true state is recorded as before (the run's trajectory); the estimate at every sensor
sample is kept in :attr:`ObservedDrive.log` for the estimation-error metrics.

A continuous plant-side feedback u = K x needs the state at every instant, which the node does
not have: the node applies it sampled at the sensor period, on the estimate
(:class:`~apmpc.loop.plant_node.PlantNode`'s ``sample_period``), and this drive refuses a
continuous law.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from .._validation import Array
from ..errors import InputError
from ..models import Disturbance, LinearModel, NonlinearModel
from ..models.measurement import Sensor
from ..numerics.estimation import ErrorBound, Estimator, run_samples
from .engine import Drive
from .ledger import Ledger
from .protocol import Feedback, InputLaw, Ramp
from .strategy import Strategy

__all__ = ["EstimateLog", "ObservedDrive", "check_sensing", "inform"]


def check_sensing(model: LinearModel | NonlinearModel, sensor: Sensor | None,
                  estimator: Estimator | None) -> None:
    """The sensor and the estimator of an output-feedback run against the plant (InputError,
    key ``sensor`` or ``estimator``)."""
    if sensor is not None and not isinstance(sensor, Sensor):
        raise InputError(f"expected an apmpc Sensor, got {type(sensor).__name__}", key="sensor",
                         source="argument")
    if estimator is not None and not isinstance(estimator, Estimator):
        raise InputError(f"expected an apmpc Estimator, got {type(estimator).__name__}",
                         key="estimator", source="argument")
    if estimator is not None and sensor is not None and estimator.sensor is not sensor:
        raise InputError("the estimator was built for another sensor", key="estimator",
                         source="argument")
    sensor = sensor if estimator is None else estimator.sensor
    if sensor is None:
        return
    sensor.check(model.n, model.m)
    if estimator is None and (sensor.C.shape != (model.n, model.n)
                              or not np.array_equal(sensor.C, np.eye(model.n))
                              or sensor.D is not None):
        raise InputError("without an estimator the plant reports its measurement as the "
                         "state: C must be the identity (give an estimator)", key="estimator",
                         source="argument")
    if estimator is not None and (estimator.model.n, estimator.model.m) != (model.n, model.m):
        raise InputError(f"the estimator's model has n = {estimator.model.n}, m = "
                         f"{estimator.model.m}; the plant n = {model.n}, m = {model.m}",
                         key="estimator", source="argument")


NO_GUARANTEE = ("no deterministic guarantee covers the estimation error: the {what}, so the "
                "strategy was told state_error = 0 and its guarantees hold for the estimated "
                "state only{hint}")
"""The warning of a run whose estimation error has no bound the strategy may use."""


def inform(strategy: Strategy, sensor: Sensor | None, estimator: Estimator | None,
           disturbance: Disturbance | None, *, x_hat0: ArrayLike | None = None,
           duration: float | None = None) -> ErrorBound | None:
    """Tell ``strategy`` what the plant node's reports are: measured states (no sensor), noisy
    measurements (a sensor, no estimator) or estimates, with the estimator's error bound for
    the plant's disturbance, from the prior ``x_hat0`` (default zero), over a run of
    ``duration`` (:meth:`~apmpc.loop.strategy.Strategy.set_state_error`).  Returns the bound
    (None without one).  The simulator and the scenario (so also the network's controller
    process) call it.

    The strategy's e_max is the bound's :attr:`~apmpc.numerics.estimation.ErrorBound.value`
    when it is deterministic (bounded noise), or a chance bound (Gaussian noise) the estimator
    opted in to (``use_chance_bound``; it then needs ``duration``: the union bound is over the
    run's samples).  Otherwise e_max is 0 and the strategy warns that no deterministic
    guarantee covers the estimation error.  A strategy that keeps its estimate in a tightened
    state set (``tightened_constraints``, in its own coordinates: Algorithm 3.1) is refused a
    prior outside it (InputError, key ``x_hat0``).
    """
    if sensor is None and estimator is None:
        strategy.set_state_error(0.0, None)
        return None
    w_max = 0.0 if disturbance is None else disturbance.two_norm_bound()
    prior = None if x_hat0 is None else np.asarray(x_hat0, float)
    bound = None
    if estimator is not None:
        samples = None if duration is None else run_samples(duration, estimator.sensor.period)
        bound = estimator.error_bound(w_max, x_hat0=prior,
                                      state_box=strategy.plant_constraints.hard_state_box(),
                                      samples=samples)
    opted = estimator is not None and estimator.use_chance_bound
    if bound is not None and bound.kind == "chance" and opted and bound.samples is None:
        raise InputError("use_chance_bound needs the run's duration (the chance bound is a "
                         "union over its samples)", key="duration")
    usable = bound is not None and (bound.kind == "deterministic" or opted)
    e_max = bound.value if usable else 0.0              # type: ignore[union-attr]
    strategy.set_state_error(e_max, {
        "kind": "none" if estimator is None else estimator.kind,
        "error_bound": None if bound is None else bound.value,
        "bound_kind": None if bound is None else bound.kind,
        "probability": None if bound is None else bound.probability,
        "samples": None if bound is None else bound.samples,
        "initial_error": None if bound is None else bound.initial_error,
        "state_error": e_max})
    noisy = sensor is not None and sensor.noise is not None and not sensor.noise.is_zero
    if not usable and (estimator is not None or noisy):
        what, hint = (
            ("plant reports its noisy measurement (no estimator)", "") if estimator is None
            else (f"{estimator.kind} estimator states no error bound", "") if bound is None
            else (f"noise is Gaussian and the chance bound {bound.value:.4g} (failing with "
                  f"probability <= {bound.probability:g} "
                  f"{'per sample' if bound.samples is None else 'over the run'}) was not "
                  "opted in to",
                  " (opt in: [estimator] use_chance_bound = true, or use_chance_bound=True)"))
        strategy.warn_once("estimation_error", NO_GUARANTEE.format(what=what, hint=hint))
    _warn_if_wider_than_X(strategy, e_max)
    tightened = strategy.tightened_constraints
    if e_max > 0 and tightened is not None:
        n = strategy.model.n
        start = np.zeros(n) if prior is None else prior
        gap = tightened.state_violation(start - strategy.coords.plant_state(np.zeros(n)))
        if gap > 0:
            raise InputError(f"the prior {start.tolist()} ([estimator] x0) lies {gap:.4g} "
                             "outside [constraints]' state set tightened by the estimation "
                             f"error bound e_max = {e_max:.4g}", key="x_hat0")
    return bound


def _warn_if_wider_than_X(strategy: Strategy, e_max: float) -> None:
    """Warn when the estimation error bound is as wide as the state constraints: no estimate
    can then keep the true state in X (the constraints' guarantee is lost)."""
    lo, hi = strategy.plant_constraints.hard_state_box()
    half = (hi - lo) / 2.0
    finite = np.isfinite(half)
    if e_max <= 0 or not finite.any():
        return
    j = int(np.argmin(np.where(finite, half, np.inf)))
    if e_max >= half[j]:
        name = strategy.model.state_names[j]
        strategy.warn_once("estimation_wider_than_X", (
            f"the estimation error bound e_max = {e_max:.4g} is at least the half-width "
            f"{half[j]:.4g} of the state constraints on {name}: no estimate keeps the true "
            "state in X, so the state constraints are not guaranteed (a smaller "
            "[estimator] initial_error, less noise or a faster sensor narrow the bound)"))


_EPS = 1e-10


@dataclass
class EstimateLog:
    """The estimate at every sensor sample (after its correction) and the true state there."""

    t: list[float] = field(default_factory=list)
    x: list[Array] = field(default_factory=list)
    x_hat: list[Array] = field(default_factory=list)

    def append(self, t: float, x: Array, x_hat: Array) -> None:
        self.t.append(t)
        self.x.append(np.array(x, float))
        self.x_hat.append(np.array(x_hat, float))

    def errors(self) -> Array:
        """||x(t_j) - x^_j||_2 at every sample."""
        if not self.t:
            return np.zeros(0)
        return np.linalg.norm(np.array(self.x) - np.array(self.x_hat), axis=1)


class ObservedDrive:
    """The plant as the plant node sees it through its sensor (see the module docstring).

    Parameters
    ----------
    drive : Drive
        The true plant.
    sensor : Sensor
        What is measured, every ``sensor.period``.
    estimator : Estimator or None
        The estimator (None: report the measurement itself; C must be the identity).
    ledger : Ledger
        Where the sensor samples are counted.
    m : int
        Number of inputs.
    x_hat0 : array_like, optional
        The prior estimate x^-_0 at t_0 (default zero).
    u0 : array_like, optional
        The input at t_0 (for D u; default zero).
    """

    def __init__(self, drive: Drive, sensor: Sensor, estimator: Estimator | None,
                 ledger: Ledger, *, m: int, x_hat0: Array | None = None,
                 u0: Array | None = None):
        n = drive.x.size
        self._drive = drive
        self.sensor, self.estimator, self.ledger = sensor, estimator, ledger
        self.recorder = drive.recorder
        self.exact_cost = drive.exact_cost          # the true plant's cost is recorded
        self.log = EstimateLog()
        self.t = 0.0
        self._j = 0
        self._m = m
        self._law: InputLaw | None = None
        self._read: tuple[float, Array] | None = None
        if estimator is None:
            self._x = self._measure_state(0.0)
        else:
            estimator.reset()
            prior = np.zeros(n) if x_hat0 is None else np.asarray(x_hat0, float)
            self._x = self._correct(prior, np.zeros(m) if u0 is None else np.asarray(u0, float))

    # ---- the node's state -------------------------------------------------------------------
    @property
    def x(self) -> Array:
        """The state the plant node sees: the estimate (or the noisy measurement)."""
        return self._x

    def _correct(self, prior: Array, u: Array) -> Array:
        """Sample j: measure y_j from the true plant and correct the prior."""
        assert self.estimator is not None
        y = self.sensor.measure(self._j, self._drive.x, u)
        self.ledger.sensor_samples += 1
        x_hat = self.estimator.correct(self._j, prior, u, y)
        self.log.append(self.t, self._drive.x, x_hat)
        return x_hat

    def _measure_state(self, t: float) -> Array:
        """y = x + v read at ``t`` (once per instant), without an estimator."""
        if self._read is None or abs(self._read[0] - t) > _EPS:
            x = self._drive.x
            y = self.sensor.measure(self._j, x, np.zeros(self._m))
            self._j += 1
            self.ledger.sensor_samples += 1
            self.log.append(t, x, y)
            self._read = (t, y)
        return self._read[1]

    # ---- the Drive contract -----------------------------------------------------------------
    def next_wake(self, t: float) -> float:
        """The next sensor sample (with an estimator); the drive's own wake otherwise."""
        own = self._drive.next_wake(t)
        if self.estimator is None:
            return own
        return min(own, (self._j + 1) * self.sensor.period)

    def set_law(self, t: float, law: InputLaw) -> None:
        if isinstance(law, Feedback):
            raise RuntimeError("a continuous plant-side feedback u = K x needs the full state; "
                               "with output feedback give the local controller a sample "
                               "period (it then uses the estimate)")
        self._law = law
        self._drive.set_law(t, law)

    def advance(self, t: float) -> Array:
        """The true plant to ``t``; the estimate predicted to ``t`` and, at a sensor instant,
        corrected."""
        self._drive.advance(t)
        if t <= self.t + _EPS:
            if self.estimator is None:
                self._x = self._measure_state(self.t)
            return self._x
        if self.estimator is None:
            self.t = t
            self._x = self._measure_state(t)
            return self._x
        law = self._law
        x_hat = self._x
        if law is not None:
            x_hat = self.estimator.predict(x_hat, t - self.t, law.value(self.t, x_hat),
                                           law.slope if isinstance(law, Ramp) else None)
        self.t = t
        if abs(t - (self._j + 1) * self.sensor.period) <= _EPS * max(1.0, t):
            self._j += 1
            u = law.value(t, x_hat) if law is not None else np.zeros(self._m)
            x_hat = self._correct(x_hat, u)
        self._x = x_hat
        return x_hat

    def close(self, u_last: Array) -> None:
        self._drive.close(u_last)

    # ---- what the run reports ---------------------------------------------------------------
    def metrics(self, bound: ErrorBound | None) -> dict[str, Any]:
        """The estimation error at the sensor samples: RMS, largest, final; the error bound
        (its ``per_sample`` values b_j aligned with the run's ``estimation.t``) and the fraction
        of samples inside it (``metrics.estimation`` of the run)."""
        errors = self.log.errors()
        est = self.estimator
        out: dict[str, Any] = {
            "kind": "none" if est is None else est.kind, "samples": int(errors.size),
            "rms_error": float(np.sqrt(np.mean(errors ** 2))) if errors.size else None,
            "max_error": float(np.max(errors)) if errors.size else None,
            "final_error": float(errors[-1]) if errors.size else None,
            "error_bound": None if bound is None else bound.as_dict()}
        if bound is not None and errors.size:
            per_sample = bound.per_sample(errors.size)
            out["error_bound"]["per_sample"] = per_sample.tolist()
            out["within_bound"] = float(np.mean(errors <= per_sample * (1 + 1e-9) + 1e-12))
        return out

    def settings(self) -> dict[str, Any]:
        """The sensor and the estimator, as the run's settings record them."""
        return {"measurement": self.sensor.describe(),
                "estimator": ({"kind": "none"} if self.estimator is None
                              else self.estimator.describe())}
