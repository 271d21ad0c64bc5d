"""Scenario files (TOML): schema, validation with one-line messages, and building the run.

A scenario names the plant, its constraints and cost, the terminal ingredients (optional), the
controller strategy with its keys, an optional disturbance and channel, and the simulation
(docs/design.md, "Scenario file").  Every problem is reported as an :class:`InputError` naming the
file, the ``[section] key`` and what was expected, e.g.::

    cart.toml: [cost] R: must be positive definite, but its smallest eigenvalue is -0.1

Python users can build the same objects directly; :func:`scenario_from_dict` accepts the parsed
table.
"""

from __future__ import annotations

import importlib
import importlib.util
import math
import tomllib
from collections.abc import Callable, Collection, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

from .._validation import (
    as_matrix,
    as_vector,
    boolean,
    choice,
    file_path,
    finite_number,
    in_interval,
    instance,
    positive_int,
    positive_scalar,
    seed,
    symmetric_psd,
)
from .._validation import names as _names
from .._validation import units as _units
from ..errors import (
    InfeasibleProblem,
    InputError,
    SolverFailure,
    StopRequested,
    stop_requested,
)
from ..loop.channel import Channel
from ..loop.controller_node import InitialDecisionFailed, InitialInfeasible
from ..loop.result import Result
from ..loop.sensing import inform
from ..loop.simulation import simulate
from ..models import (
    ConstantDisturbance,
    Disturbance,
    InputAffineModel,
    LinearModel,
    NonlinearModel,
    SinusoidDisturbance,
    UniformDisturbance,
    worst_case_direction,
)
from ..models.constraints import Constraints
from ..models.linear import output_matrix
from ..models.measurement import Sensor
from ..models.plants import PLANTS
from ..numerics.estimation import Estimator
from ..numerics.targets import SteadyState, steady_state
from ..numerics.terminal import TerminalIngredients, continuous_terminal, discrete_terminal
from ..strategies import Strategy
from ..strategies.tracking import Segment, Tracking
from . import registry, schema
from .channels import build_channels
from .checks import check_keys as _check_keys
from .checks import relocated as _relocated
from .output_feedback import build_sensing
from .solver_choice import solver_name, solver_options

SECTIONS = ("plant", "constraints", "cost", "terminal", "controller", "disturbance", "channel",
            "simulation", "reference", "measurement", "estimator")
TOP_LEVEL = ("name", "description", *SECTIONS)
# The keys each section accepts: the one table of apmpc.scenario.schema (which the scenario
# reference, docs/reference/scenario.md, is generated from).
PLANT_KEYS = schema.keys("plant")
REFERENCE_KEYS = schema.keys("reference")
STEP_KEYS = schema.keys("reference.steps")
CONSTRAINT_KEYS = schema.keys("constraints")
COST_KEYS = schema.keys("cost")
TERMINAL_KEYS = schema.keys("terminal")
DISTURBANCE_KEYS = schema.keys("disturbance")
LINK_KEYS = schema.keys("channel.uplink")
CHANNEL_KEYS = schema.keys("channel")
SIMULATION_KEYS = schema.keys("simulation")
#: Size budget of a scenario (docs/design.md, "Scenario validation"): runs predicted to need
#: more are refused as bad input unless ``[simulation] allow_large = true``.
BUDGET = {
    "ocp_steps": 2000,          # intervals of one OCP: horizon / delta, T0 / delta, intervals
    "patterns": 1000,           # M
    "search_points": 10**7,     # horizon / grid (Algorithm 4.1's search)
    "recorded_points": 2 * 10**6,  # duration / output_step
    "events": 10**6,            # duration / (delta, check_period, delta_l, disturbance step,
                                #             sensor period)
}
#: Largest magnitude of a number in a scenario file (larger ones overflow products).
MAX_MAGNITUDE = 1e100
#: Largest scenario file read.
MAX_FILE_BYTES = 10 * 2**20
#: The example scenarios shipped with the package: ``example:NAME`` is ``EXAMPLES_DIR/NAME.toml``.
EXAMPLES_DIR = Path(__file__).resolve().parent.parent / "examples"
#: The prefixes of scenarios that are not file names: a shipped example, a thesis example.
EXAMPLE_PREFIX, THESIS_PREFIX = "example:", "thesis:"
#: Where the parameters of the library live in a scenario file.  The key of an InputError
#: raised by a strategy, the terminal ingredients or the lambda-contractive set names a Python
#: parameter; this table gives its location, ``"[section] key"``, or ``"[section]"`` for a
#: parameter whose entries are keys of that section (``constraints.du_max`` is
#: ``[constraints] du_max``, ``constants.L_phi`` is ``[controller] L_phi``; the entries of
#: ``ocp_options`` are ``[controller]`` keys too).  A parameter not listed, and every
#: parameter that is a ``[controller]`` key of the strategy being built (the feedback gain K
#: of Chapter 2), is the ``[controller]`` key of the same name; a dotted parameter not listed
#: as a whole is located by its first part (``region.x_min`` is ``[controller] region.x_min``).
PARAMETER_LOCATIONS: dict[str, str] = {
    "Q": "[cost] Q", "R": "[cost] R",
    "terminal": "[terminal]", "P": "[terminal] P", "K": "[terminal] K",
    "epsilon": "[terminal] epsilon", "epsilon_f": "[terminal] epsilon_f",
    "level": "[terminal] level", "level_f": "[terminal] level_f",
    "verify": "[terminal] verify",
    "constraints": "[constraints]", **{k: f"[constraints] {k}" for k in CONSTRAINT_KEYS},
    "x0": "[simulation] x0",
    "model": "[plant] kind", "model.is_input_affine": "[plant] input_affine",
    "model.linearization": "[plant] dynamics", "A, B": "[plant] A, B",
    "constants": "[controller]", "ocp_options": "[controller]",
    "lam": "[controller] lambda", "method": "[controller] set_method",
}


def scenario_key(parameter: str | None, controller_keys: Collection[str] = ()) -> str:
    """The location in a scenario file of a library parameter (:data:`PARAMETER_LOCATIONS`).

    Parameters
    ----------
    parameter : str or None
        The key of an InputError raised by the library (None: the ``[controller]`` table as a
        whole).  A key that is already a location (``"[plant] kind"``) is returned as it is.
    controller_keys : collection of str
        The ``[controller]`` keys of the strategy being built; they take precedence over the
        table.

    Returns
    -------
    str
        ``"[section] key"`` or ``"[section]"``.
    """
    if parameter is None:
        return "[controller]"
    if parameter.startswith("["):
        return parameter
    head, dot, rest = parameter.partition(".")
    if parameter in controller_keys or head in controller_keys:
        return f"[controller] {parameter}"
    if parameter in PARAMETER_LOCATIONS:
        return PARAMETER_LOCATIONS[parameter]
    where = PARAMETER_LOCATIONS.get(head, f"[controller] {head}")
    if not dot:
        return where
    return f"{where} {rest}" if where.endswith("]") else f"{where}.{rest}"


@contextmanager
def section(name: str) -> Iterator[None]:
    """Prefix keys of the InputErrors raised inside with ``[name]`` (for code that validates
    the keys of that section itself)."""
    try:
        yield
    except InputError as exc:
        key = exc.key
        if key is None:
            key = f"[{name}]"
        elif not key.startswith("["):
            key = f"[{name}] {key}"
        raise _relocated(exc, key) from None


@contextmanager
def parameters(controller_keys: Collection[str] = ()) -> Iterator[None]:
    """Locate the keys of the InputErrors raised inside, which name library parameters, in the
    scenario file (:func:`scenario_key`): for building strategies, terminal ingredients and
    lambda-contractive sets."""
    try:
        yield
    except InputError as exc:
        raise _relocated(exc, scenario_key(exc.key, controller_keys)) from None


def _check_finite(obj: Any, path: str) -> None:
    """Every number of the parsed file: finite, |v| <= MAX_MAGNITUDE, not subnormal."""
    stack: list[tuple[Any, str]] = [(obj, path)]
    while stack:
        item, where = stack.pop()
        if isinstance(item, float):
            if not math.isfinite(item):
                raise InputError("is NaN or inf; every number must be finite (leave a bound out "
                                 "instead of writing inf)", key=where or None)
            if abs(item) > MAX_MAGNITUDE or 0 < abs(item) < np.finfo(float).tiny:
                raise InputError(f"contains {item:g}; numbers must be 0 or between 2.2e-308 "
                                 f"and {MAX_MAGNITUDE:g} in magnitude (larger or subnormal "
                                 "values overflow or make the matrices singular)",
                                 key=where or None)
        elif isinstance(item, int) and not isinstance(item, bool):
            if abs(item) > MAX_MAGNITUDE:
                raise InputError(f"contains an integer of {len(str(abs(item)))} digits; numbers "
                                 f"must be at most {MAX_MAGNITUDE:g} in magnitude",
                                 key=where or None)
        elif isinstance(item, dict):
            for k, v in item.items():
                if not where:
                    sub = f"[{k}]"
                elif where.endswith("]"):
                    sub = f"{where} {k}"
                else:
                    sub = f"{where}.{k}"
                stack.append((v, sub))
        elif isinstance(item, list):
            stack.extend((v, where) for v in item)


def _key_path(section_name: str, key: str) -> str:
    return f"[{section_name}] {key}"


# ---------------------------------------------------------------------------------------------
# plant


def load_callable(spec: str, base: Path | None, key: str = "dynamics") -> Callable[..., Any]:
    """``package.module:function`` or ``file.py:function`` (relative to ``base``)."""
    if not isinstance(spec, str) or ":" not in spec:
        raise InputError(f"expected 'package.module:function' or 'file.py:function', got "
                         f"{spec!r}", key=key)
    target, func = spec.rsplit(":", 1)
    if target.endswith(".py"):
        path = Path(target)
        if not path.is_absolute() and base is not None:
            path = base / path
        if not path.is_file():
            raise InputError(f"file {str(path)!r} not found", key=key)
        mod_spec = importlib.util.spec_from_file_location(path.stem, path)
        if mod_spec is None or mod_spec.loader is None:
            raise InputError(f"cannot import {str(path)!r}", key=key)
        module = importlib.util.module_from_spec(mod_spec)
        # a scenario's dynamics file is run like a Python script (docs/design.md): whatever
        # it raises at import, SystemExit included, is bad input
        try:
            mod_spec.loader.exec_module(module)
        except (Exception, SystemExit) as exc:
            raise InputError(f"importing {str(path)!r} failed: {_describe(exc)}",
                             key=key) from None
    else:
        try:
            module = importlib.import_module(target)
        except (Exception, SystemExit) as exc:
            raise InputError(f"cannot import module {target!r}: {_describe(exc)}",
                             key=key) from None
    fn = getattr(module, func, None)
    if not callable(fn):
        raise InputError(f"{target!r} has no function {func!r}", key=key)
    return fn


def _describe(exc: BaseException) -> str:
    if isinstance(exc, SystemExit):
        return f"it called sys.exit({exc.code!r})"
    return f"{type(exc).__name__}: {exc}"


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


def build_model(plant: dict[str, Any], base: Path | None) -> LinearModel | NonlinearModel:
    """The plant of a ``[plant]`` table."""
    _check_keys(plant, PLANT_KEYS, "[plant]")
    names = {k: plant[k] for k in ("state_names", "input_names", "state_units", "input_units",
                                   "C") if k in plant}
    if "model" in plant:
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
    model: NonlinearModel = NonlinearModel(fn, n, m, name=name, **names)
    if input_affine:
        x, u = ca.SX.sym("x", n), ca.SX.sym("u", m)
        xdot = model.casadi_function(x, u)
        g = ca.jacobian(xdot, u)
        if ca.depends_on(g, u):
            raise InputError("input_affine = true, but f(x, u) is not affine in u", key="dynamics")
        f0 = ca.Function("f0", [x], [ca.substitute(xdot, u, ca.SX.zeros(m))])
        gf = ca.Function("g", [x], [g])
        model = InputAffineModel(lambda z: f0(z), lambda z: gf(z), n, m, name=name, **names)
    return model


# ---------------------------------------------------------------------------------------------
# [controller] keys shared by several strategies: one rule each, applied by BuildContext.value


def _ocp_choice(value: Any, key: str) -> str:
    return choice(value, key, ("sampled-data", "continuous"))


COMMON_KEYS: dict[str, Callable[[Any, str], Any]] = {
    "solver": solver_name,
    "solver_options": solver_options,
    "ocp": _ocp_choice,
}


# ---------------------------------------------------------------------------------------------
# the context a strategy is built from


@dataclass
class BuildContext:
    """What a strategy builder gets from a scenario.

    ``controller``, ``terminal`` and ``disturbance`` are the raw tables; use :meth:`value` to
    read a ``[controller]`` key with a validator, and the ``*_terminal`` helpers to turn the
    ``[terminal]`` table into :class:`TerminalIngredients`.
    """

    source: str
    model: LinearModel | NonlinearModel
    Q: np.ndarray
    R: np.ndarray
    constraints: Constraints
    controller: dict[str, Any]
    terminal: dict[str, Any]
    disturbance: dict[str, Any]
    delay_bound: float = 0.0
    progress: Callable[[str], None] | None = None
    x0: np.ndarray | None = None

    def value(self, key: str, validator: Callable[[Any, str], Any] | None = None,
              default: Any = None, *, required: bool = False) -> Any:
        """A ``[controller]`` value, validated (the validator gets (value, key label))."""
        label = _key_path("controller", key)
        if key not in self.controller:
            if required:
                raise InputError(f"is required by strategy "
                                 f"{self.controller.get('strategy')!r}", key=label)
            return default
        raw = self.controller[key]
        if validator is None:
            validator = COMMON_KEYS.get(key)
        return validator(raw, label) if validator is not None else raw

    def terminal_level(self, key: str, squared: bool) -> float | None:
        """The level of Phi (``key = "level"``) or Phi_f (``"level_f"``) given in [terminal]:
        ``level`` as written (Phi = {x'Px <= level}), or the chapter's ``epsilon`` converted
        (epsilon^2 where the chapter writes x'Px <= epsilon^2, else epsilon); None if neither."""
        t, eps_key = self.terminal, key.replace("level", "epsilon")
        if key in t:
            return positive_scalar(t[key], key)
        if eps_key in t:
            v = positive_scalar(t[eps_key], eps_key)
            return v * v if squared else v
        return None

    @contextmanager
    def _level_keys(self) -> Iterator[None]:
        """Name the key the scenario wrote (``level`` or ``epsilon``) in the InputErrors about
        the size of Phi or Phi_f, which the library raises as either."""
        try:
            yield
        except InputError as exc:
            if exc.key in ("level", "epsilon", "level_f", "epsilon_f"):
                suffix = "_f" if exc.key.endswith("_f") else ""
                key = f"epsilon{suffix}" if f"epsilon{suffix}" in self.terminal \
                    else f"level{suffix}"
                raise _relocated(exc, key) from None
            raise

    def discrete_terminal(self, delta: float) -> TerminalIngredients:
        """Assumption 3.1 ingredients for the hold delta (Chapter 3: the level is epsilon)."""
        t = self.terminal
        with parameters(), self._level_keys():
            for key in ("epsilon_f", "level_f"):
                if key in t:
                    raise InputError("is not used by the Chapter 3 strategies", key=key)
            if not isinstance(self.model, LinearModel):
                raise InputError("the Chapter 3 strategies need a linear plant",
                                 key="[plant] kind")
            verify = t.get("verify", True)
            if not isinstance(verify, bool):
                raise InputError("expected true or false", key="verify")
            return discrete_terminal(self.model, self.Q, self.R, delta, self.constraints,
                                     P=t.get("P"), K=t.get("K"),
                                     epsilon=self.terminal_level("level", False),
                                     verify=verify)

    def continuous_terminal(self, *, decrease: float, convention: str) -> TerminalIngredients:
        """Assumption 2.2 / 4.2 (decrease = 1) or Lemma 5.1 (decrease = 1/2) ingredients.

        ``level`` is Phi's level as written; ``epsilon`` follows the scenario's chapter
        (``convention``): the level is epsilon, or epsilon^2.  When P is given without K the
        region is taken as given (a non-linear local controller, e.g. the unicycle's, is not
        checked here).
        """
        t = self.terminal
        sq = convention == "x'Px <= epsilon^2"
        with parameters(), self._level_keys():
            if "verify" in t:
                raise InputError("is defined for the Chapter 3 terminal check only",
                                 key="verify")
            eps, eps_f = self.terminal_level("level", sq), self.terminal_level("level_f", sq)
            if "P" in t and "K" not in t:
                P = symmetric_psd(t["P"], "P", self.model.n, definite=True)
                if eps is None:
                    raise InputError("is required when P is given without K (or epsilon, "
                                     "in the chapter's form)", key="level")
                if eps_f is not None and not eps_f < eps:
                    raise InputError("must be smaller than epsilon (level_f < level: Phi_f "
                                     "inside Phi)", key="level_f")
                return TerminalIngredients(P=P, K=None, level=eps, level_f=eps_f,
                                           convention=convention,  # type: ignore[arg-type]
                                           certificate={"kind": "given", "verified": False})
            if self.progress is not None and not isinstance(self.model, LinearModel):
                self.progress("certifying the terminal region (interval branch and bound)")
            return continuous_terminal(self.model, self.Q, self.R, self.constraints,
                                       decrease=decrease, K=t.get("K"), P=t.get("P"),
                                       level=eps, level_f=eps_f,
                                       convention=convention)  # type: ignore[arg-type]


# ---------------------------------------------------------------------------------------------
# disturbance and channels


def build_disturbance(table: dict[str, Any], model: LinearModel | NonlinearModel,
                      terminal: TerminalIngredients | None,
                      auto_bound: Callable[[str], float | None], owner: str
                      ) -> Disturbance | None:
    """The ``[disturbance]`` table as a Disturbance (None when absent or kind = "none").

    Parameters
    ----------
    table : dict
        The ``[disturbance]`` table.
    model : LinearModel or NonlinearModel
        The controller's model: its size, and its linearisation (A_f, B_f) for the default
        worst-case direction of A_f + B_f K.
    terminal : TerminalIngredients or None
        The controller's terminal ingredients: P of ``norm = "P"`` and the gain K of the
        default direction.
    auto_bound : callable
        ``auto_bound(norm)``: the bound of ``bound = "auto"`` (None when the strategy defines
        none), :meth:`Strategy.disturbance_bound`.
    owner : str
        The strategy's name, for the message when it defines no bound.
    """
    n = model.n
    _check_keys(table, DISTURBANCE_KEYS, "[disturbance]")
    if not table:
        return None
    kind = choice(table.get("kind", "uniform"), "kind", ("uniform", "constant", "sinusoid",
                                                         "none"))
    if kind == "none":
        return None
    raw_norm = table.get("norm", "2")
    if isinstance(raw_norm, int) and not isinstance(raw_norm, bool):
        raw_norm = str(raw_norm)            # norm = 2 means "2"
    norm = choice(raw_norm, "norm", ("2", "inf", "P"))
    P = terminal.P if (norm == "P" and terminal is not None) else None
    if "bound" not in table:
        raise InputError("is required (a number, or \"auto\")", key="bound")
    bound = table["bound"]
    if bound == "auto":
        bound = auto_bound(norm)
        if bound is None:
            raise InputError("\"auto\" is the largest bound the theory of Chapter 5 allows; "
                             f"strategy {owner!r} defines none, give a number",
                             key="bound")
    bound = positive_scalar(bound, "bound", allow_zero=True)
    step = positive_scalar(table.get("step", 0.01), "step")
    if kind == "uniform":
        return UniformDisturbance(n, bound, norm, P=P, seed=seed(table.get("seed", 0), "seed"),
                                  step=step)
    if "seed" in table:
        seed(table["seed"], "seed")
    if "direction" in table:
        direction = as_vector(table["direction"], "direction", n)
    else:
        K = None if terminal is None else terminal.K
        if K is None:
            raise InputError(f"a {kind} disturbance needs a direction here (the default worst "
                             "case uses the local gain K)", key="direction")
        Af, Bf = model.linearization()
        direction = worst_case_direction(Af + Bf @ K, norm, P)
    if kind == "constant":
        return ConstantDisturbance(n, bound, direction, norm, P=P)
    return SinusoidDisturbance(n, bound, direction, norm, P=P,
                               frequency=positive_scalar(table.get("frequency", 0.5),
                                                         "frequency"),
                               phase=finite_number(table.get("phase", 0.0), "phase"), step=step)


# ---------------------------------------------------------------------------------------------
# the scenario


@dataclass
class Scenario:
    """A validated scenario, ready to run.

    Attributes
    ----------
    name : str
    source : str
        The file it came from.
    model : LinearModel or NonlinearModel
    strategy : Strategy
    x0 : ndarray
    duration : float
    disturbance : Disturbance or None
    uplink, downlink : Channel
    timeout : float or None
    convergence_radius, output_step : float
    reltol : float or None
        Relative tolerance of the nonlinear plant's integrator (None: the default).
    data : dict
        The parsed table as given.
    sensor, estimator, x_hat0 : optional
        Output feedback (``[measurement]``, ``[estimator]``; :mod:`apmpc.scenario.
        output_feedback`): None when the plant measures its state.
    """

    name: str
    source: str
    model: LinearModel | NonlinearModel
    strategy: Strategy
    x0: np.ndarray
    duration: float
    disturbance: Disturbance | None
    uplink: Channel
    downlink: Channel
    timeout: float | None
    convergence_radius: float
    output_step: float
    data: dict[str, Any]
    reltol: float | None = None
    sensor: Sensor | None = None
    estimator: Estimator | None = None
    x_hat0: np.ndarray | None = None

    def plant_kind(self) -> dict[str, str]:
        """The plant's kind and where it comes from (a result's ``settings.plant_kind``):
        ``{"kind": "linear", "from": "[plant] A and B"}`` when the file leaves it out."""
        kind = "linear" if isinstance(self.model, LinearModel) else "nonlinear"
        return {"kind": kind, "from": plant_kind(self.data.get("plant", {}))[1]}

    def run(self, progress: Callable[[float, float], None] | None = None) -> Result:
        """Simulate the closed loop.  A first decision that fails (infeasible, or a solver
        failure such as DAQP's or IPOPT's at x0) is bad input: InputError before the run."""
        strategy = self.strategy

        def checked_progress(t: float, total: float) -> None:
            # a stop requested by a signal also ends a run whose solver swallowed the
            # KeyboardInterrupt (recorded as a failed decision): at the next step
            if stop_requested():
                raise StopRequested()
            if progress is not None:
                progress(t, total)

        try:
            return simulate(self.model, strategy, self.x0, self.duration,
                            disturbance=self.disturbance, uplink=self.uplink,
                            downlink=self.downlink, timeout=self.timeout,
                            output_step=self.output_step,
                            convergence_radius=self.convergence_radius, reltol=self.reltol,
                            scenario=self.name,
                            settings={"scenario_file": self.source, "scenario": self.data,
                                      "plant_kind": self.plant_kind()},
                            progress=checked_progress, strict_start=True,
                            sensor=self.sensor, estimator=self.estimator, x_hat0=self.x_hat0)
        except InitialDecisionFailed as exc:
            raise self.initial_failure(exc) from None

    def initial_failure(self, exc: InitialDecisionFailed) -> InputError:
        """The bad-input error of a first decision that failed (``exc``: the loop's
        :class:`~apmpc.loop.controller_node.InitialDecisionFailed`), naming the key to change."""
        key, advice = self.strategy.infeasible_start_hint()
        if isinstance(exc, InitialInfeasible):
            return InputError(f"the first decision is infeasible at x0 ({exc}); {advice}",
                              key=scenario_key(key), source=self.source)
        cause = exc.cause
        if "solver_options" in self.data.get("controller", {}):
            advice += "; or check [controller] solver_options"
        return InputError(f"the first decision failed at x0 ({type(cause).__name__}: "
                          f"{_first_line(cause)}); {advice}", key=scenario_key(key),
                          source=self.source)


def example_scenarios() -> dict[str, Path]:
    """The example scenarios shipped with the package: ``{"example:NAME": path}``."""
    return {f"{EXAMPLE_PREFIX}{p.stem}": p for p in sorted(EXAMPLES_DIR.glob("*.toml"))}


def thesis_scenarios() -> list[str]:
    """The thesis's examples as scenarios: ``["thesis:example-3.1", ...]``."""
    from .thesis_examples import EXAMPLES
    return [f"{THESIS_PREFIX}{name}" for name in EXAMPLES]


def load_scenario(path: str | Path, *, progress: Callable[[str], None] | None = None,
                  overrides: dict[str, Any] | list[str] | tuple[str, ...] | None = None
                  ) -> Scenario:
    """Read and validate a scenario file (``progress`` receives one-line reports of long
    off-line computations, such as the iterations of a contractive set).

    ``path`` is a TOML file, ``example:NAME`` (a scenario shipped with the package, see
    :func:`example_scenarios`) or ``thesis:NAME`` (a thesis example, see
    :func:`thesis_scenarios`).  ``overrides`` sets dotted keys of the file's table before it
    is validated: ``{"controller.strategy": "periodic", "simulation.x0": [1, 0]}`` or
    ``["controller.M=8"]`` (:func:`apmpc.scenario.overrides.apply_overrides`, as ``apmpc run
    --set``)."""
    data, source, base = _read(file_path(path, "path"))
    if overrides:
        from .overrides import apply_overrides
        try:
            data = apply_overrides(data, overrides)
        except InputError as exc:
            raise exc.located(source=source) from None
    return scenario_from_dict(data, source=source, base=base, progress=progress)


def scenario_from_dict(data: dict[str, Any], *, source: str = "<scenario>",
                       base: Path | None = None,
                       progress: Callable[[str], None] | None = None) -> Scenario:
    """Validate a parsed scenario table and build the model, strategy and run settings."""
    instance(data, "data", dict, "a scenario table (dict of sections)")
    try:
        return _build(data, source, base, progress)
    except InputError as exc:
        raise exc.located(source=source) from None


def _read(path: str | Path) -> tuple[dict[str, Any], str, Path | None]:
    """The parsed table of a scenario, its name for messages and the directory its relative
    paths start from (None for a thesis example)."""
    source = str(path)
    if source.startswith(THESIS_PREFIX):
        from .thesis_examples import example
        if source not in thesis_scenarios():
            raise InputError(f"no such thesis example; expected one of "
                             f"{', '.join(thesis_scenarios())}", source=source)
        return example(source[len(THESIS_PREFIX):]), source, None
    p = Path(path)
    if source.startswith(EXAMPLE_PREFIX):
        shipped = example_scenarios()
        if source not in shipped:
            raise InputError(f"no such example scenario; expected one of "
                             f"{', '.join(shipped)}", source=source)
        p = shipped[source]
    if p.is_dir():
        raise InputError("is a directory; expected a scenario file (TOML)", source=source)
    if not p.exists():
        raise InputError("no such file", source=source)
    if not p.is_file():
        raise InputError("is not a regular file; expected a scenario file (TOML)",
                         source=source)
    try:
        raw = p.read_bytes()
    except OSError as exc:
        raise InputError(f"cannot read the file: {exc.strerror}", source=source) from None
    if len(raw) > MAX_FILE_BYTES:
        raise InputError(f"is {len(raw)} bytes; a scenario file is at most {MAX_FILE_BYTES} "
                         "bytes", source=source)
    try:
        text = raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        raise InputError(f"is not UTF-8 text (byte {exc.start}); a scenario file is TOML "
                         "text", source=source) from None
    if "\x00" in text:
        raise InputError("contains NUL bytes; a scenario file is TOML text", source=source)
    try:
        return tomllib.loads(text), source, p.parent
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"not valid TOML: {exc}", source=source) from None
    except RecursionError:
        raise InputError("not valid TOML here: arrays or tables nested too deep",
                         source=source) from None


def _plant_and_constraints(data: dict[str, Any], base: Path | None, required: tuple[str, ...]
                           ) -> tuple[LinearModel | NonlinearModel, Constraints]:
    _check_keys(data, TOP_LEVEL, "(top level)")
    _check_finite(data, "")
    for sec in required:
        if sec not in data:
            raise InputError("this section is required", key=f"[{sec}]")
    with section("plant"), _numerics("[plant]"):
        model = build_model(data["plant"], base)
    with section("constraints"):
        c = _check_keys(data.get("constraints"), CONSTRAINT_KEYS, "[constraints]")
        constraints = Constraints(model.n, model.m, **c)
    return model, constraints


def _positive_number(table: dict[str, Any], key: str) -> float | None:
    v = table.get(key)
    if isinstance(v, bool) or not isinstance(v, int | float):
        return None
    return float(v) if math.isfinite(v) and v > 0 else None


def check_budget(controller: dict[str, Any], simulation: dict[str, Any],
                 disturbance: dict[str, Any], measurement: Any = None) -> None:
    """Refuse scenarios predicted to exhaust memory or time (:data:`BUDGET`), unless
    ``[simulation] allow_large = true``.  Values that are not positive numbers are left to
    the validation of their own key (``measurement``: the ``[measurement]`` table, whose
    ``period`` makes one sensor sample each)."""
    if boolean(simulation.get("allow_large", False), "[simulation] allow_large"):
        return
    ctl, sim = controller, simulation
    checks: list[tuple[float, str, str, str]] = []
    delta = _positive_number(ctl, "delta")
    for hk in ("horizon", "T0"):
        h = _positive_number(ctl, hk)
        if h is not None and delta is not None:
            checks.append((h / delta, "ocp_steps", "[controller] delta", f"{hk} / delta"))
    for key, budget in (("intervals", "ocp_steps"), ("M", "patterns"), ("N", "ocp_steps")):
        v = _positive_number(ctl, key)
        if v is not None:
            checks.append((v, budget, f"[controller] {key}", key))
    horizon, grid = _positive_number(ctl, "horizon"), _positive_number(ctl, "grid")
    if horizon is not None and grid is not None:
        checks.append((horizon / grid, "search_points", "[controller] grid", "horizon / grid"))
    duration = _positive_number(sim, "duration")
    if duration is not None:
        step = _positive_number(sim, "output_step") or 0.01
        checks.append((duration / step, "recorded_points", "[simulation] duration",
                       "duration / output_step"))
        for key in ("delta", "check_period", "delta_l", "period"):
            v = _positive_number(ctl, key)
            if v is not None:
                checks.append((duration / v, "events", "[simulation] duration",
                               f"duration / [controller] {key}"))
        if isinstance(measurement, dict):
            v = _positive_number(measurement, "period")
            if v is not None:
                checks.append((duration / v, "events", "[measurement] period",
                               "duration / [measurement] period"))
        if disturbance and disturbance.get("kind", "uniform") != "none":
            v = _positive_number(disturbance, "step") or 0.01
            checks.append((duration / v, "events", "[simulation] duration",
                           "duration / [disturbance] step"))
    for value, budget, key, what in checks:
        limit = BUDGET[budget]
        if value > limit:
            label = budget.replace("_", " ")
            raise InputError(f"{what} = {value:.3g} exceeds the size budget ({label} "
                             f"<= {limit:g}), which keeps a run within memory and time; "
                             "set [simulation] allow_large = true to run it anyway", key=key)


def _check_terminal_shapes(terminal: dict[str, Any], n: int, m: int) -> None:
    """[terminal] P and K have the plant's sizes, the levels and epsilons are positive, and a
    level is not given twice (``level`` and ``epsilon``); checked before any computation."""
    with section("terminal"):
        if "P" in terminal:
            symmetric_psd(terminal["P"], "P", n, definite=True)
        if "K" in terminal:
            as_matrix(terminal["K"], "K", (m, n))
        for key in ("level", "level_f", "epsilon", "epsilon_f"):
            if key in terminal:
                positive_scalar(terminal[key], key)
        for key in ("level", "level_f"):
            eps_key = key.replace("level", "epsilon")
            if key in terminal and eps_key in terminal:
                phi = "Phi_f" if key.endswith("_f") else "Phi"
                raise InputError(f"is given together with {eps_key}; both set the size of "
                                 f"{phi}: give one ({key}: {phi} = {{x'Px <= {key}}} for every "
                                 f"strategy; {eps_key}: the strategy's chapter's form)", key=key)


def contractive_set_of(path: str | Path, lam: float | None = None, *,
                       progress: Callable[[int, int, int], None] | None = None) -> Any:
    """The lambda-contractive set of a linear scenario's X and U for its [controller] delta
    (``lam`` overrides [controller] lambda); computed, or loaded from the cache.
    ``progress(j, facets, budget)`` follows the iteration (3.31): iterate j, its facets, and
    the iteration budget (``max_iterations``: the iteration stops by then at the latest)."""
    from ..numerics.discretization import zoh
    from ..sets import Polytope
    from ..sets.contractive import lambda_contractive_set
    from .builders import contractive_set_options
    data, source, base = _read(file_path(path, "path"))
    try:
        model, constraints = _plant_and_constraints(data, base, ("plant", "controller"))
        if not isinstance(model, LinearModel):
            raise InputError("the lambda-contractive set needs a linear plant",
                             key="[plant] kind")
        ctl = data["controller"]
        if not isinstance(ctl, dict):
            raise InputError("expected a table", key="[controller]")
        if lam is not None:
            lam = in_interval(lam, "--lambda", 0.0, 1.0, closed="[)")
            ctl = {**ctl, "lambda": lam}
        elif "lambda" not in ctl:
            raise InputError("is required (or give --lambda)", key="[controller] lambda")
        ctx = BuildContext(source=source, model=model, Q=np.eye(model.n), R=np.eye(model.m),
                           constraints=constraints, controller=ctl, terminal={},
                           disturbance={})
        opts = contractive_set_options(ctx)
        Hx, hx = constraints.state_polytope()
        if hx.size == 0:
            raise InputError("a compact state constraint set X is needed", key="[constraints] X")
        with parameters(), _numerics("[controller]"):
            A, B = zoh(model.A, model.B, opts["delta"])
            budget = int(opts["max_iterations"])
            cs = lambda_contractive_set(A, B, Polytope(Hx, hx),
                                        Polytope(*constraints.input_polytope()), opts["lam"],
                                        delta=opts["delta"],
                                        progress=None if progress is None else (
                                            lambda j, facets: progress(j, facets, budget)),
                                        max_iterations=opts["max_iterations"],
                                        max_facets=opts["max_facets"],
                                        method=opts["set_method"])
        cs.state_names = list(model.state_names)
        cs.state_units = model.state_units
        return cs
    except InputError as exc:
        raise exc.located(source=source) from None


@contextmanager
def _numerics(key: str) -> Iterator[None]:
    """Numerical breakdowns while building from (validated) input are bad input: overflow,
    singular matrices, exhausted memory, a solver plugin refusing its options."""
    import warnings
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            yield
    except (InputError, KeyboardInterrupt):
        raise
    except MemoryError:
        raise InputError("not enough memory to build this controller; reduce the problem's "
                         "size (horizon / delta, M, the number of states)", key=key) from None
    except (ArithmeticError, ValueError, np.linalg.LinAlgError, RecursionError) as exc:
        raise InputError(f"numerical failure while building the controller "
                         f"({type(exc).__name__}: {_first_line(exc)}); check the magnitudes of "
                         "the plant, cost and controller values", key=key) from None
    except (SolverFailure, InfeasibleProblem) as exc:
        raise InputError(f"the solver failed before the run ({_first_line(exc)}); check the "
                         "solver options, the horizon and x0", key=key) from None
    except RuntimeError as exc:           # CasADi: unknown options, plugin errors
        raise InputError(f"the solver could not be set up: {_first_line(exc)}",
                         key=key) from None


def _first_line(exc: BaseException, limit: int = 200) -> str:
    text = " ".join(str(exc).split())
    return text if len(text) <= limit else text[:limit] + "..."


def _target_spec(table: dict[str, Any], where: str, n: int, p: int, m: int
                 ) -> dict[str, np.ndarray]:
    """The ``y`` or ``x`` (exactly one) and optional ``u`` of a reference (table or step)."""
    given = [k for k in ("y", "x") if k in table]
    if len(given) != 1:
        raise InputError("give exactly one of y (an output reference) or x (a state "
                         "reference)", key=where)
    size = {"y": p, "x": n}
    spec = {k: as_vector(table[k], f"{where} {k}" if where.endswith("]") else f"{where}.{k}",
                         size[k]) for k in given}
    if "u" in table:
        spec["u"] = as_vector(table["u"], f"{where} u" if where.endswith("]") else f"{where}.u",
                              m)
    return spec


def _steady(model: LinearModel | NonlinearModel, constraints: Constraints,
            spec: dict[str, np.ndarray], where: str) -> SteadyState:
    """The admissible steady state of a reference; its errors located at ``where``."""
    try:
        return steady_state(model, constraints=constraints, **spec)
    except InputError as exc:
        key = exc.key or ""
        label = f"{where} {key}" if where.endswith("]") else f"{where}.{key}"
        raise InputError(exc.message, key=label) from None


def _targets(data: dict[str, Any], model: LinearModel | NonlinearModel,
             constraints: Constraints, duration: float
             ) -> list[tuple[float, SteadyState]] | None:
    """The setpoint segments [(t_start, (x_s, u_s))] of ``[reference]`` (with its ``steps``),
    or of ``[plant] x_op, u_op``; None when the scenario regulates to the origin.

    A nonlinear plant whose origin is not an equilibrium needs one of them (Assumption 2.1
    holds in the error coordinates about the steady state)."""
    plant = data["plant"]
    ref = data.get("reference")
    n, m, p = model.n, model.m, model.C.shape[0]
    if ref is None and "x_op" not in plant and "u_op" not in plant:
        if not model.is_linear:
            residual = float(np.linalg.norm(model.rhs(np.zeros(n), np.zeros(m))))
            if not np.isfinite(residual) or residual > 1e-9:
                raise InputError(f"the origin must be an equilibrium (Assumption 2.1), but "
                                 f"||f(0, 0)|| = {residual:.4g}: give the operating point "
                                 "[plant] x_op (and u_op), or a [reference]",
                                 key="[plant] dynamics")
        return None
    if ref is None:
        if "x_op" not in plant:
            raise InputError("u_op needs the operating state x_op", key="[plant] u_op")
        spec = {"x": as_vector(plant["x_op"], "[plant] x_op", n)}
        if "u_op" in plant:
            spec["u"] = as_vector(plant["u_op"], "[plant] u_op", m)
        target = _steady(model, constraints, spec, "[plant]")
        return [(0.0, target)]
    ref = _check_keys(ref, REFERENCE_KEYS, "[reference]")
    segments = [(0.0, _steady(model, constraints, _target_spec(ref, "[reference]", n, p, m),
                              "[reference]"))]
    steps = ref.get("steps", [])
    if not isinstance(steps, list):
        raise InputError("expected a list of tables {t = ..., y = [...]}",
                         key="[reference] steps")
    for j, step in enumerate(steps):
        where = f"[reference] steps[{j}]"
        step = _check_keys(step, STEP_KEYS, where)
        if "t" not in step:
            raise InputError("is required", key=f"{where}.t")
        t = finite_number(step["t"], f"{where}.t")
        if not segments[-1][0] < t < duration:
            raise InputError(f"a step at t = {t:g} lies outside the run after the previous "
                             f"segment: expected {segments[-1][0]:g} < t < duration = "
                             f"{duration:g}", key=f"{where}.t")
        segments.append((t, _steady(model, constraints, _target_spec(step, where, n, p, m),
                                    where)))
    return segments


def _build(data: dict[str, Any], source: str, base: Path | None,
           progress: Callable[[str], None] | None = None) -> Scenario:
    model, constraints = _plant_and_constraints(data, base, ("plant", "controller",
                                                             "simulation"))
    name = data.get("name", Path(source).stem)
    if not isinstance(name, str):
        raise InputError("expected a string", key="name")
    n, m = model.n, model.m
    with section("cost"):
        cost = _check_keys(data.get("cost"), COST_KEYS, "[cost]")
        if "Q" not in cost or "R" not in cost:
            raise InputError("both Q and R are required", key="[cost]")
        Q = symmetric_psd(cost["Q"], "Q", n, definite=False)
        R = symmetric_psd(cost["R"], "R", m, definite=True)
    with section("simulation"):
        sim = _check_keys(data["simulation"], SIMULATION_KEYS, "[simulation]")
        for key in ("x0", "duration"):
            if key not in sim:
                raise InputError("is required", key=key)
        x0 = as_vector(sim["x0"], "x0", n)
        duration = positive_scalar(sim["duration"], "duration")
        radius = positive_scalar(sim.get("convergence_radius", 1e-3), "convergence_radius")
        output_step = positive_scalar(sim.get("output_step", 0.01), "output_step")
        reltol = (None if "reltol" not in sim else
                  in_interval(sim["reltol"], "reltol", 1e-15, 1e-3, closed="[]"))
        viol = constraints.hard_state_violation(x0)
        if viol > 0:
            hint = ("" if constraints.soft_rows else "; [constraints] soft makes state rows "
                    "soft, and then an x0 outside them is allowed")
            raise InputError(f"x0 = {x0.tolist()} violates the hard state constraints (by "
                             f"{viol:.3g}){hint}", key="x0")
    with section("channel"):
        uplink, downlink, timeout = build_channels(data.get("channel", {}), base)
    terminal = _check_keys(data.get("terminal"), TERMINAL_KEYS, "[terminal]")
    disturbance_table = _check_keys(data.get("disturbance"), DISTURBANCE_KEYS, "[disturbance]")
    controller = data["controller"]
    if not isinstance(controller, dict):
        raise InputError("expected a table", key="[controller]")
    if "strategy" not in controller:
        raise InputError("is required", key="[controller] strategy")
    info = registry.lookup(controller["strategy"])
    _check_keys(controller, ("strategy", *info.keys), "[controller]")
    _check_terminal_shapes(terminal, n, m)
    check_budget(controller, sim, disturbance_table, data.get("measurement"))
    targets = _targets(data, model, constraints, duration)

    def build(target: SteadyState | None, x_start: np.ndarray | None) -> Strategy:
        """The strategy for one target, built on the problem in its error coordinates."""
        shifted = (model, constraints) if target is None else (
            model.about(target.x, target.u), constraints.shifted(target.x, target.u))
        ctx = BuildContext(source=source, model=shifted[0], Q=Q, R=R, constraints=shifted[1],
                           controller=controller, terminal=terminal,
                           disturbance=disturbance_table,
                           delay_bound=uplink.delay_max + downlink.delay_max,
                           progress=progress, x0=x_start)
        with parameters(info.keys), _numerics("[controller]"):
            return info.build(ctx)

    if targets is None:
        strategy = inner = build(None, x0)
    elif len(targets) == 1:                      # a constant setpoint: the scheme steered to it
        target = targets[0][1]
        strategy = inner = build(target, x0 - target.x).steer_to(target,
                                                                  constraints=constraints)
    else:
        segments = [Segment(t, target.x, target.u,
                            build(target, x0 - target.x if j == 0 else None), target.y)
                    for j, (t, target) in enumerate(targets)]
        strategy = Tracking(model, segments, constraints=constraints)
        inner = segments[0].strategy
    with section("disturbance"), _numerics("[disturbance]"):
        disturbance = build_disturbance(disturbance_table, inner.model, inner.terminal,
                                        inner.disturbance_bound, inner.name)
    sensor, estimator, x_hat0 = build_sensing(data, model, strategy.base_interval)
    if sensor is not None and sensor.period > duration:
        raise InputError(f"the sensor's period {sensor.period:g} s is longer than the run "
                         f"({duration:g} s): the estimator would get at most one sample",
                         key="[measurement] period", source=source)
    inform(strategy, sensor, estimator, disturbance, x_hat0=x_hat0, duration=duration)
    return Scenario(name=name, source=source, model=model, strategy=strategy, x0=x0,
                    duration=duration, disturbance=disturbance, uplink=uplink,
                    downlink=downlink, timeout=timeout, convergence_radius=radius,
                    output_step=output_step, data=data, reltol=reltol, sensor=sensor,
                    estimator=estimator, x_hat0=x_hat0)

