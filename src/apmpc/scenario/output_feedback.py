"""Output feedback in a scenario file: ``[measurement]``, ``[estimator]`` and the plant's
``C``, ``D`` and ``process_noise`` (docs/design.md, "Scenario file").

```toml
[plant]
C = [[1.0, 0.0]]              # y = C x (+ D u): what the sensor measures
process_noise = 1e-2          # the Kalman filter's design intensity W (a number, one per state,
                              # or an n x n matrix; default 1e-2 I)

[measurement]
period = 0.05                 # the sensor's sample period (default: the strategy's base interval)
noise = { kind = "gaussian", std = 0.01, seed = 1 }   # or kind = "uniform", bound = ...

[estimator]
kind = "kalman"               # "kalman" | "luenberger" | "ekf" | "none" (default)
# x0 = [0.0, 0.0]             # the prior at t_0 (default zero)
# time_varying = true         # kalman: the covariance recursion instead of the steady gain
# L = [[..], [..]] or poles = [0.3, 0.4]   # luenberger
# P0 = [[..]]                 # kalman (time-varying) and ekf: the prior covariance
# initial_error = 0.05        # kalman, luenberger: a bound on ||x(t_0) - x0||_2 (default: the
                              # largest over the [constraints] state box; required without one)
# use_chance_bound = true     # kalman, luenberger, Gaussian noise: the strategies may use the
                              # chance bound as e_max (default false: they are told 0)
```

Without either section the plant node measures its state exactly (today's loop).  An
estimator needs ``[plant] C``; without one (``kind = "none"``) the node reports its noisy
measurement, so C must be the identity.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from .._validation import Array, as_vector, boolean, choice, positive_scalar
from ..errors import InputError
from ..loop.sensing import check_sensing
from ..models import LinearModel, NonlinearModel
from ..models.measurement import NOISE_KINDS, MeasurementNoise, Sensor
from ..numerics.estimation import ESTIMATORS, Estimator

MEASUREMENT_KEYS = ("period", "noise")
NOISE_KEYS = ("kind", "std", "bound", "seed")
ESTIMATOR_KEYS = ("kind", "x0", "time_varying", "L", "poles", "P0", "initial_error",
                  "use_chance_bound")
_ONLY = {"time_varying": ("kalman",), "L": ("luenberger",), "poles": ("luenberger",),
         "P0": ("kalman", "ekf"), "initial_error": ("kalman", "luenberger"),
         "use_chance_bound": ("kalman", "luenberger")}


def _table(data: dict[str, Any], name: str, allowed: tuple[str, ...]) -> dict[str, Any]:
    table = data.get(name, {})
    if not isinstance(table, dict):
        raise InputError("expected a table", key=f"[{name}]")
    for key in table:
        if key not in allowed:
            raise InputError(f"unknown key {key!r}; expected one of {', '.join(allowed)}",
                             key=f"[{name}] {key}")
    return table


def _noise(table: Any, p: int) -> MeasurementNoise:
    where = "[measurement] noise"
    if not isinstance(table, dict):
        raise InputError("expected a table such as { kind = \"gaussian\", std = 0.01 }",
                         key=where)
    for key in table:
        if key not in NOISE_KEYS:
            raise InputError(f"unknown key {key!r}; expected one of {', '.join(NOISE_KEYS)}",
                             key=f"{where}.{key}")
    kind = choice(table.get("kind", "gaussian"), f"{where}.kind", NOISE_KINDS)
    level_key = {"gaussian": "std", "uniform": "bound"}.get(kind)
    wrong = {"gaussian": "bound", "uniform": "std"}.get(kind)
    if wrong is not None and wrong in table:
        raise InputError(f"{kind} noise is given by {level_key}, not {wrong}",
                         key=f"{where}.{wrong}")
    if level_key is not None and level_key not in table:
        raise InputError("is required", key=f"{where}.{level_key}")
    level = table.get(level_key, 0.0) if level_key else 0.0
    try:
        return MeasurementNoise(kind, p, np.asarray(level, float), table.get("seed", 0))
    except InputError as exc:
        raise InputError(exc.message, key=f"{where}.{exc.key}") from None
    except (TypeError, ValueError) as exc:
        raise InputError(f"expected a number or one per output ({p}), got {level!r}",
                         key=f"{where}.{level_key}") from exc


def build_sensing(data: dict[str, Any], model: LinearModel | NonlinearModel,
                  base_interval: float) -> tuple[Sensor | None, Estimator | None, Array | None]:
    """The sensor, the estimator and its prior x^-_0 of a scenario (None, None, None when it
    has neither ``[measurement]`` nor ``[estimator]``).

    ``base_interval``: the strategy's, the default sensor period.
    """
    if "measurement" not in data and "estimator" not in data:
        plant = data.get("plant", {})
        for key in ("D", "process_noise"):
            if key in plant:
                raise InputError("is used only with [measurement] or [estimator]",
                                 key=f"[plant] {key}")
        return None, None, None
    plant = data.get("plant", {})
    meas = _table(data, "measurement", MEASUREMENT_KEYS)
    est = _table(data, "estimator", ESTIMATOR_KEYS)
    kind = choice(est.get("kind", "none"), "[estimator] kind", ("none", *ESTIMATORS))
    for key, kinds in _ONLY.items():
        if key in est and kind not in kinds:
            raise InputError(f"is used only by the {' and '.join(kinds)} estimator",
                             key=f"[estimator] {key}")
    if kind != "none" and "C" not in plant:
        raise InputError(f"the {kind} estimator needs the measured outputs: give [plant] C "
                         "(y = C x)", key="[plant] C")
    if "process_noise" in plant and kind not in ("kalman", "ekf"):
        raise InputError("is the Kalman filter's design noise: used only with [estimator] "
                         "kind = \"kalman\" or \"ekf\"", key="[plant] process_noise")
    C = model.C
    p = C.shape[0]
    period = positive_scalar(meas.get("period", base_interval), "[measurement] period")
    noise = _noise(meas.get("noise", {"kind": "none"}), p)
    D = plant.get("D")
    try:
        sensor = Sensor(C, period, noise, D)
        sensor.check(model.n, model.m)
    except InputError as exc:
        raise InputError(exc.message, key=f"[plant] {exc.key}" if exc.key in ("C", "D")
                         else f"[measurement] {exc.key}") from None
    x_hat0 = None if "x0" not in est else as_vector(est["x0"], "[estimator] x0", model.n)
    if kind == "none":
        if "x0" in est:
            raise InputError("is the estimator's prior; kind = \"none\" has no estimator",
                             key="[estimator] x0")
        try:
            check_sensing(model, sensor, None)
        except InputError as exc:
            raise InputError(f"{exc.message}; choose kind = \"kalman\", \"luenberger\" or "
                             "\"ekf\"", key="[estimator] kind") from None
        return sensor, None, None
    options: dict[str, Any] = {}
    if kind in ("kalman", "ekf"):
        options["process_noise"] = plant.get("process_noise")
        if "P0" in est:
            options["P0"] = est["P0"]
    if kind == "kalman":
        options["time_varying"] = boolean(est.get("time_varying", False),
                                          "[estimator] time_varying")
    if kind == "luenberger":
        options.update(L=est.get("L"), poles=est.get("poles"))
    if kind in ("kalman", "luenberger"):
        if "initial_error" in est:
            options["initial_error"] = positive_scalar(est["initial_error"],
                                                       "[estimator] initial_error",
                                                       allow_zero=True)
        options["use_chance_bound"] = boolean(est.get("use_chance_bound", False),
                                              "[estimator] use_chance_bound")
    try:
        estimator = ESTIMATORS[kind](model, sensor, **options)
    except InputError as exc:
        where = {"C": "[plant] C", "process_noise": "[plant] process_noise",
                 "kind": "[estimator] kind"}.get(exc.key or "", f"[estimator] {exc.key}")
        raise InputError(exc.message, key=where) from None
    return sensor, estimator, x_hat0
