"""``[plant]`` and ``[constraints]``: the model of a scenario and its constraint sets (the
first sections read, since every other one is sized by the plant's n and m)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

from .._validation import boolean, choice, finite_number, positive_int
from .._validation import names as _names
from .._validation import units as _units
from ..errors import InputError
from ..models import InputAffineModel, LinearModel, NonlinearModel
from ..models.constraints import Constraints
from ..models.linear import output_matrix
from ..models.plants import PLANTS
from . import schema
from .checks import check_keys, numerics, section
from .read import check_finite, load_callable

PLANT_KEYS = schema.keys("plant")
CONSTRAINT_KEYS = schema.keys("constraints")


def plant_kind(plant: dict[str, Any]) -> tuple[Any, str]:
    """The kind of a ``[plant]`` table and where it comes from: ``kind`` as given, else
    inferred ("linear" from ``A`` and ``B``, "nonlinear" from ``dynamics``; a ``model`` preset
    is the preset's).  The kind is not validated here; a table that gives neither is an
    InputError naming the keys."""
    if "kind" in plant:
        return plant["kind"], "[plant] kind"
    linear, nonlinear = [k for k in ("A", "B") if k in plant], "dynamics" in plant
    if "model" in plant:
        return None, "[plant] model"
    if linear and nonlinear:
        raise InputError(f"is required when both {' and '.join(linear)} and dynamics are "
                         "given: \"linear\" or \"nonlinear\"", key="kind")
    if linear:
        return "linear", "[plant] A and B"
    if nonlinear:
        return "nonlinear", "[plant] dynamics"
    raise InputError("cannot be inferred: give A and B (a linear plant), dynamics, state_dim "
                     "and input_dim (a nonlinear one), or model = a thesis plant", key="kind")


def _preset(plant: dict[str, Any]) -> LinearModel | NonlinearModel:
    """The thesis plant of ``[plant] model`` with its ``parameters`` and the scenario's labels."""
    preset = choice(plant["model"], "model", PLANTS.names())
    params = plant.get("parameters", {})
    if not isinstance(params, dict):
        raise InputError("expected a table of the model's parameters", key="parameters")
    params = {k: finite_number(v, f"parameters.{k}") for k, v in params.items()}
    try:
        model = PLANTS.get(preset).build(**params)
    except TypeError as exc:
        raise InputError(f"{exc}", key="parameters") from None
    except (ArithmeticError, ValueError, np.linalg.LinAlgError) as exc:
        raise InputError(f"the model cannot be built from these parameters: {exc}",
                         key="parameters") from None
    kind = plant.get("kind")
    expect = "linear" if model.is_linear else "nonlinear"
    if kind is not None and kind != expect:
        raise InputError(f"model {preset!r} is {expect}, but kind = {kind!r}", key="kind")
    if "C" in plant:
        model.C = output_matrix(plant["C"], model.n)
    for key, check, size in (("state_names", _names, model.n),
                             ("input_names", _names, model.m),
                             ("state_units", _units, model.n),
                             ("input_units", _units, model.m)):
        if key in plant:          # the preset's labels, replaced by the scenario's
            setattr(model, key, check(plant[key], key, size))
    return model


def build_model(plant: dict[str, Any], base: Path | None) -> LinearModel | NonlinearModel:
    """The plant of a ``[plant]`` table."""
    check_keys(plant, PLANT_KEYS, "[plant]")
    if "model" in plant:
        return _preset(plant)
    names = {k: plant[k] for k in ("state_names", "input_names", "state_units", "input_units",
                                   "C") if k in plant}
    kind = choice(plant_kind(plant)[0], "kind", ("linear", "nonlinear"))
    if kind == "linear":
        for key in ("A", "B"):
            if key not in plant:
                raise InputError("is required for a linear plant", key=key)
        return LinearModel(plant["A"], plant["B"], name="linear", **names)
    for key in ("dynamics", "state_dim", "input_dim"):
        if key not in plant:
            raise InputError("is required for a nonlinear plant", key=key)
    n = positive_int(plant["state_dim"], "state_dim")
    m = positive_int(plant["input_dim"], "input_dim")
    input_affine = boolean(plant.get("input_affine", False), "input_affine")
    fn = load_callable(plant["dynamics"], base)
    name = plant["dynamics"].rsplit(":", 1)[-1]
    if not input_affine:
        return NonlinearModel(fn, n, m, name=name, **names)
    x, u = ca.SX.sym("x", n), ca.SX.sym("u", m)
    xdot = NonlinearModel(fn, n, m, name=name, **names).casadi_function(x, u)
    g = ca.jacobian(xdot, u)
    if ca.depends_on(g, u):
        raise InputError("input_affine = true, but f(x, u) is not affine in u", key="dynamics")
    f0 = ca.Function("f0", [x], [ca.substitute(xdot, u, ca.SX.zeros(m))])
    gf = ca.Function("g", [x], [g])
    return InputAffineModel(lambda z: f0(z), lambda z: gf(z), n, m, name=name, **names)


def plant_and_constraints(data: dict[str, Any], base: Path | None, required: tuple[str, ...]
                          ) -> tuple[LinearModel | NonlinearModel, Constraints]:
    """The top level checked (its keys, every number finite, the ``required`` sections
    present), then the model of ``[plant]`` and the sets of ``[constraints]``."""
    check_keys(data, schema.TOP_LEVEL, "(top level)")
    check_finite(data, "")
    for sec in required:
        if sec not in data:
            raise InputError("this section is required", key=f"[{sec}]")
    with section("plant"), numerics("[plant]"):
        model = build_model(data["plant"], base)
    with section("constraints"):
        c = check_keys(data.get("constraints"), CONSTRAINT_KEYS, "[constraints]")
        constraints = Constraints(model.n, model.m, **c)
    return model, constraints
