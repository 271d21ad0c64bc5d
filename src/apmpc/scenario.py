"""Scenario files (TOML): schema, validation with one-line messages, and building the run.

A scenario names the plant, its constraints and cost, the terminal ingredients (optional), the
controller strategy with its keys, an optional disturbance and channel, and the simulation
(DESIGN.md, "Scenario file").  Every problem is reported as an :class:`InputError` naming the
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
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

from . import strategies
from ._validation import (
    as_vector,
    choice,
    in_interval,
    positive_int,
    positive_scalar,
    symmetric_psd,
)
from .channel import Channel
from .constraints import Constraints
from .errors import InputError
from .models import (
    ConstantDisturbance,
    Disturbance,
    InputAffineModel,
    LinearModel,
    NonlinearModel,
    SinusoidDisturbance,
    UniformDisturbance,
    cart_pendulum,
    spring_mass_damper,
    unicycle,
    worst_case_direction,
)
from .simulate import Result, simulate
from .strategies import Strategy
from .terminal import TerminalIngredients, continuous_terminal, discrete_terminal

SECTIONS = ("plant", "constraints", "cost", "terminal", "controller", "disturbance", "channel",
            "simulation")
TOP_LEVEL = ("name", "description", *SECTIONS)
PLANT_KEYS = ("kind", "model", "parameters", "A", "B", "dynamics", "state_dim", "input_dim",
              "input_affine", "state_names", "input_names")
CONSTRAINT_KEYS = ("u_min", "u_max", "x_min", "x_max", "du_max", "X", "U")
COST_KEYS = ("Q", "R")
TERMINAL_KEYS = ("P", "K", "epsilon", "epsilon_f", "verify")
DISTURBANCE_KEYS = ("kind", "bound", "norm", "seed", "step", "direction", "frequency", "phase")
CHANNEL_KEYS = ("delay", "loss", "seed", "timeout", "uplink", "downlink")
LINK_KEYS = ("delay", "loss", "seed")
SIMULATION_KEYS = ("x0", "duration", "convergence_radius", "output_step", "reltol")
PRESETS: dict[str, Callable[..., Any]] = {
    "spring-mass-damper": spring_mass_damper,
    "cart-pendulum": cart_pendulum,
    "unicycle": unicycle,
}


@contextmanager
def section(name: str) -> Iterator[None]:
    """Prefix keys of the InputErrors raised inside with ``[name]``."""
    try:
        yield
    except InputError as exc:
        key = exc.key
        if key is None:
            key = f"[{name}]"
        elif not key.startswith("["):
            key = f"[{name}] {key}"
        raise InputError(exc.message, key=key, source=exc.source) from None


def _check_keys(table: Any, allowed: tuple[str, ...], where: str) -> dict[str, Any]:
    if table is None:
        return {}
    if not isinstance(table, dict):
        raise InputError(f"expected a table, got {type(table).__name__}", key=where)
    for key in table:
        if key not in allowed:
            raise InputError(f"unknown key {key!r}; valid keys: {', '.join(allowed)}",
                             key=f"{where} {key}" if where != "(top level)" else key)
    return table


def _check_finite(obj: Any, path: str) -> None:
    if isinstance(obj, float) and not math.isfinite(obj):
        raise InputError("is NaN or inf; every number must be finite (leave a bound out "
                         "instead of writing inf)", key=path)
    if isinstance(obj, dict):
        for k, v in obj.items():
            if not path:
                sub = f"[{k}]"
            elif path.endswith("]"):
                sub = f"{path} {k}"
            else:
                sub = f"{path}.{k}"
            _check_finite(v, sub)
    elif isinstance(obj, list):
        for v in obj:
            _check_finite(v, path)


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
        try:
            mod_spec.loader.exec_module(module)
        except Exception as exc:
            raise InputError(f"importing {str(path)!r} failed: {exc}", key=key) from None
    else:
        try:
            module = importlib.import_module(target)
        except ImportError as exc:
            raise InputError(f"cannot import module {target!r}: {exc}", key=key) from None
    fn = getattr(module, func, None)
    if not callable(fn):
        raise InputError(f"{target!r} has no function {func!r}", key=key)
    return fn


def build_model(plant: dict[str, Any], base: Path | None) -> LinearModel | NonlinearModel:
    """The plant of a ``[plant]`` table."""
    _check_keys(plant, PLANT_KEYS, "[plant]")
    names = {k: plant[k] for k in ("state_names", "input_names") if k in plant}
    if "model" in plant:
        preset = choice(plant["model"], "model", tuple(PRESETS))
        params = plant.get("parameters", {})
        if not isinstance(params, dict):
            raise InputError("expected a table of the model's parameters", key="parameters")
        try:
            model = PRESETS[preset](**params)
        except TypeError as exc:
            raise InputError(f"{exc}", key="parameters") from None
        kind = plant.get("kind")
        expect = "nonlinear" if preset == "unicycle" else "linear"
        if kind is not None and kind != expect:
            raise InputError(f"model {preset!r} is {expect}, but kind = {kind!r}", key="kind")
        return model
    kind = choice(plant.get("kind"), "kind", ("linear", "nonlinear"))
    if kind == "linear":
        for key in ("A", "B"):
            if key not in plant:
                raise InputError("is required for a linear plant", key=key)
        return LinearModel(plant["A"], plant["B"], name="linear", **names)
    for key in ("dynamics", "state_dim", "input_dim"):
        if key not in plant:
            raise InputError("is required for a nonlinear plant", key=key)
    fn = load_callable(plant["dynamics"], base)
    n = positive_int(plant["state_dim"], "state_dim")
    m = positive_int(plant["input_dim"], "input_dim")
    name = plant["dynamics"].rsplit(":", 1)[-1]
    model: NonlinearModel = NonlinearModel(fn, n, m, name=name, **names)
    if plant.get("input_affine", False):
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
        return validator(raw, label) if validator is not None else raw

    def discrete_terminal(self, delta: float) -> TerminalIngredients:
        """Assumption 3.1 ingredients for the hold delta (Chapter 3 convention)."""
        t = self.terminal
        with section("terminal"):
            if "epsilon_f" in t:
                raise InputError("is not used by the Chapter 3 strategies", key="epsilon_f")
            if not isinstance(self.model, LinearModel):
                raise InputError("the Chapter 3 strategies need a linear plant",
                                 key="[plant] kind")
            verify = t.get("verify", True)
            if not isinstance(verify, bool):
                raise InputError("expected true or false", key="verify")
            return discrete_terminal(self.model, self.Q, self.R, delta, self.constraints,
                                     P=t.get("P"), K=t.get("K"), epsilon=t.get("epsilon"),
                                     verify=verify)

    def continuous_terminal(self, *, decrease: float, convention: str) -> TerminalIngredients:
        """Assumption 2.2 / 4.2 (decrease = 1) or Lemma 5.1 (decrease = 1/2) ingredients.

        With ``epsilon`` given in the scenario's convention, the level is epsilon (or
        epsilon^2).  When P is given without K the region is taken as given (a non-linear
        local controller, e.g. the unicycle's, is not checked here).
        """
        t = self.terminal
        sq = convention == "x'Px <= epsilon^2"

        def level(key: str) -> float | None:
            if key not in t:
                return None
            v = positive_scalar(t[key], key)
            return v * v if sq else v

        with section("terminal"):
            if "verify" in t:
                raise InputError("is defined for the Chapter 3 terminal check only",
                                 key="verify")
            eps, eps_f = level("epsilon"), level("epsilon_f")
            if "P" in t and "K" not in t:
                P = symmetric_psd(t["P"], "P", self.model.n, definite=True)
                if eps is None:
                    raise InputError("is required when P is given without K", key="epsilon")
                if eps_f is not None and not eps_f < eps:
                    raise InputError("must be smaller than epsilon (Phi_f inside Phi)",
                                     key="epsilon_f")
                return TerminalIngredients(P=P, K=None, level=eps, level_f=eps_f,
                                           convention=convention,  # type: ignore[arg-type]
                                           certificate={"kind": "given", "verified": False})
            return continuous_terminal(self.model, self.Q, self.R, self.constraints,
                                       decrease=decrease, K=t.get("K"), P=t.get("P"),
                                       level=eps, level_f=eps_f,
                                       convention=convention)  # type: ignore[arg-type]


# ---------------------------------------------------------------------------------------------
# disturbance and channels


def build_disturbance(table: dict[str, Any], n: int, strategy: Strategy) -> Disturbance | None:
    """The ``[disturbance]`` table as a Disturbance (None when absent or kind = "none")."""
    _check_keys(table, DISTURBANCE_KEYS, "[disturbance]")
    if not table:
        return None
    kind = choice(table.get("kind", "uniform"), "kind", ("uniform", "constant", "sinusoid",
                                                         "none"))
    if kind == "none":
        return None
    norm = choice(str(table.get("norm", "2")), "norm", ("2", "inf", "P"))
    terminal = getattr(strategy, "terminal", None)
    P = terminal.P if (norm == "P" and terminal is not None) else None
    if "bound" not in table:
        raise InputError("is required (a number, or \"auto\")", key="bound")
    bound = table["bound"]
    if bound == "auto":
        auto = getattr(strategy, "disturbance_bound", None)
        if auto is None:
            raise InputError("\"auto\" is the largest bound the theory of Chapter 5 allows; "
                             f"strategy {strategy.name!r} defines none, give a number",
                             key="bound")
        bound = auto(norm)
    bound = positive_scalar(bound, "bound", allow_zero=True)
    step = positive_scalar(table.get("step", 0.01), "step")
    if kind == "uniform":
        return UniformDisturbance(n, bound, norm, P=P, seed=int(table.get("seed", 0)), step=step)
    if "direction" in table:
        direction = as_vector(table["direction"], "direction", n)
    else:
        K = getattr(terminal, "K", None)
        if K is None:
            raise InputError(f"a {kind} disturbance needs a direction here (the default worst "
                             "case uses the local gain K)", key="direction")
        Af, Bf = strategy.model.linearization()
        direction = worst_case_direction(Af + Bf @ K, norm, P)
    if kind == "constant":
        return ConstantDisturbance(n, bound, direction, norm, P=P)
    return SinusoidDisturbance(n, bound, direction, norm, P=P,
                               frequency=table.get("frequency", 0.5),
                               phase=float(table.get("phase", 0.0)), step=step)


def build_channels(table: dict[str, Any]) -> tuple[Channel, Channel, float | None]:
    """(uplink, downlink, timeout) of a ``[channel]`` table."""
    _check_keys(table, CHANNEL_KEYS, "[channel]")
    seed = int(table.get("seed", 0))
    common = {k: table[k] for k in ("delay", "loss") if k in table}
    links = []
    for i, direction in enumerate(("uplink", "downlink")):
        sub = _check_keys(table.get(direction), LINK_KEYS, f"[channel.{direction}]")
        spec = {**common, **{k: sub[k] for k in ("delay", "loss") if k in sub}}
        with section(f"channel.{direction}" if sub else "channel"):
            links.append(Channel(spec.get("delay", 0.0), spec.get("loss", 0.0),
                                 int(sub.get("seed", seed + i))))
    timeout = None
    if "timeout" in table:
        timeout = positive_scalar(table["timeout"], "timeout")
    return links[0], links[1], timeout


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

    def run(self, progress: Callable[[float, float], None] | None = None) -> Result:
        """Simulate the closed loop."""
        from .controller_node import InitialInfeasible
        try:
            return simulate(self.model, self.strategy, self.x0, self.duration,
                            disturbance=self.disturbance, uplink=self.uplink,
                            downlink=self.downlink, timeout=self.timeout,
                            output_step=self.output_step,
                            convergence_radius=self.convergence_radius, reltol=self.reltol,
                            scenario=self.name,
                            settings={"scenario_file": self.source, "scenario": self.data},
                            progress=progress)
        except InitialInfeasible as exc:
            key, advice = self.strategy.infeasible_start_hint()
            raise InputError(f"the first decision is infeasible at x0 ({exc}); {advice}",
                             key=key, source=self.source) from None


def load_scenario(path: str | Path, *, progress: Callable[[str], None] | None = None
                  ) -> Scenario:
    """Read and validate a scenario file (``progress`` receives one-line reports of long
    off-line computations, such as the iterations of a contractive set)."""
    data, source, base = _read(path)
    return scenario_from_dict(data, source=source, base=base, progress=progress)


def scenario_from_dict(data: dict[str, Any], *, source: str = "<scenario>",
                       base: Path | None = None,
                       progress: Callable[[str], None] | None = None) -> Scenario:
    """Validate a parsed scenario table and build the model, strategy and run settings."""
    try:
        return _build(data, source, base, progress)
    except InputError as exc:
        raise exc.located(source=source) from None


def _read(path: str | Path) -> tuple[dict[str, Any], str, Path]:
    p = Path(path)
    source = str(path)
    if not p.is_file():
        raise InputError("no such file", source=source)
    try:
        with p.open("rb") as fh:
            return tomllib.load(fh), source, p.parent
    except tomllib.TOMLDecodeError as exc:
        raise InputError(f"not valid TOML: {exc}", source=source) from None
    except OSError as exc:
        raise InputError(f"cannot read the file: {exc.strerror}", source=source) from None


def _plant_and_constraints(data: dict[str, Any], base: Path | None, required: tuple[str, ...]
                           ) -> tuple[LinearModel | NonlinearModel, Constraints]:
    _check_keys(data, TOP_LEVEL, "(top level)")
    _check_finite(data, "")
    for sec in required:
        if sec not in data:
            raise InputError("this section is required", key=f"[{sec}]")
    with section("plant"):
        model = build_model(data["plant"], base)
    with section("constraints"):
        c = _check_keys(data.get("constraints"), CONSTRAINT_KEYS, "[constraints]")
        constraints = Constraints(model.n, model.m, **c)
    return model, constraints


def contractive_set_of(path: str | Path, lam: float | None = None, *,
                       progress: Callable[[int, int], None] | None = None) -> Any:
    """The lambda-contractive set of a linear scenario's X and U for its [controller] delta
    (``lam`` overrides [controller] lambda); computed, or loaded from the cache."""
    from .discretization import zoh
    from .sets import Polytope
    from .sets.contractive import lambda_contractive_set
    data, source, base = _read(path)
    try:
        model, constraints = _plant_and_constraints(data, base, ("plant", "controller"))
        if not isinstance(model, LinearModel):
            raise InputError("the lambda-contractive set needs a linear plant",
                             key="[plant] kind")
        ctl = data["controller"]
        delta = positive_scalar(ctl.get("delta"), "[controller] delta") \
            if "delta" in ctl else None
        if delta is None:
            raise InputError("is required", key="[controller] delta")
        if lam is None:
            if "lambda" not in ctl:
                raise InputError("is required (or give --lambda)", key="[controller] lambda")
            lam = ctl["lambda"]
        lam = float(lam)
        Hx, hx = constraints.state_polytope()
        if hx.size == 0:
            raise InputError("a compact state constraint set X is needed", key="[constraints] X")
        A, B = zoh(model.A, model.B, delta)
        return lambda_contractive_set(A, B, Polytope(Hx, hx),
                                      Polytope(*constraints.input_polytope()), lam,
                                      delta=delta, progress=progress,
                                      max_iterations=int(ctl.get("max_iterations", 200)),
                                      max_facets=int(ctl.get("max_facets", 4000)))
    except InputError as exc:
        raise exc.located(source=source) from None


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
        viol = constraints.state_violation(x0)
        if viol > 0:
            raise InputError(f"x0 = {x0.tolist()} violates the state constraints (by "
                             f"{viol:.3g})", key="x0")
    with section("channel"):
        uplink, downlink, timeout = build_channels(data.get("channel", {}))
    terminal = _check_keys(data.get("terminal"), TERMINAL_KEYS, "[terminal]")
    disturbance_table = _check_keys(data.get("disturbance"), DISTURBANCE_KEYS, "[disturbance]")
    controller = data["controller"]
    if not isinstance(controller, dict):
        raise InputError("expected a table", key="[controller]")
    if "strategy" not in controller:
        raise InputError("is required", key="[controller] strategy")
    info = strategies.lookup(controller["strategy"])
    _check_keys(controller, ("strategy", *info.keys), "[controller]")
    ctx = BuildContext(source=source, model=model, Q=Q, R=R, constraints=constraints,
                       controller=controller, terminal=terminal, disturbance=disturbance_table,
                       delay_bound=uplink.delay_max + downlink.delay_max, progress=progress,
                       x0=x0)
    with section("controller"):
        strategy = info.build(ctx)
    with section("disturbance"):
        disturbance = build_disturbance(disturbance_table, n, strategy)
    return Scenario(name=name, source=source, model=model, strategy=strategy, x0=x0,
                    duration=duration, disturbance=disturbance, uplink=uplink,
                    downlink=downlink, timeout=timeout, convergence_radius=radius,
                    output_step=output_step, data=data, reltol=reltol)

