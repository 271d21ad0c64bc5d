"""A scenario built: the model, the strategy of the registry entry ``[controller] strategy``
names, the channels, the disturbance and the run settings (:class:`Scenario`), from a file
(:func:`load_scenario`) or a parsed table (:func:`scenario_from_dict`).

A scenario names the plant, its constraints and cost, the terminal ingredients (optional), the
controller strategy with its keys, an optional disturbance and channel, and the simulation
(docs/design.md, "Scenario file").  Every problem is reported as an :class:`InputError` naming the
file, the ``[section] key`` and what was expected, e.g.::

    cart.toml: [cost] R: must be positive definite, but its smallest eigenvalue is -0.1
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .._validation import file_path, in_interval, instance
from ..errors import Cancellation, InputError
from ..loop.channel import Channel
from ..loop.controller_node import InitialDecisionFailed, InitialInfeasible
from ..loop.result import Result
from ..loop.sensing import inform
from ..loop.simulation import simulate
from ..models import Disturbance, LinearModel, NonlinearModel
from ..models.measurement import Sensor
from ..numerics.estimation import Estimator
from ..numerics.targets import SteadyState
from ..strategies import Strategy
from ..strategies.tracking import Segment, Tracking
from . import registry
from .channels import build_channels
from .checks import check_keys, first_line, numerics, parameters, scenario_key, section
from .context import BuildContext
from .output_feedback import build_sensing
from .plant import plant_and_constraints, plant_kind
from .read import read_file
from .sections import (
    DISTURBANCE_KEYS,
    TERMINAL_KEYS,
    build_disturbance,
    check_budget,
    check_terminal_shapes,
    cost_weights,
    simulation_settings,
    targets,
)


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

    def run(self, progress: Callable[[float, float], None] | None = None, *,
            cancel: Cancellation | None = None) -> Result:
        """Simulate the closed loop.  A first decision that fails (infeasible, or a solver
        failure such as DAQP's or IPOPT's at x0) is bad input: InputError before the run.

        ``progress(t, duration)`` is called as the run advances; ``cancel``, the job's stop
        request (:class:`apmpc.errors.Cancellation`), is looked at every step: once requested,
        the run raises :class:`apmpc.errors.StopRequested` at its next step, even when a
        solver swallowed the KeyboardInterrupt that came with the signal."""
        strategy = self.strategy

        try:
            return simulate(self.model, strategy, self.x0, self.duration,
                            disturbance=self.disturbance, uplink=self.uplink,
                            downlink=self.downlink, timeout=self.timeout,
                            output_step=self.output_step,
                            convergence_radius=self.convergence_radius, reltol=self.reltol,
                            scenario=self.name,
                            settings={"scenario_file": self.source, "scenario": self.data,
                                      "plant_kind": self.plant_kind()},
                            progress=progress, cancel=cancel, strict_start=True,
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
                          f"{first_line(cause)}); {advice}", key=scenario_key(key),
                          source=self.source)


def load_scenario(path: str | Path, *, progress: Callable[[str], None] | None = None,
                  overrides: dict[str, Any] | list[str] | tuple[str, ...] | None = None
                  ) -> Scenario:
    """Read and validate a scenario file (``progress`` receives one-line reports of long
    off-line computations, such as the iterations of a contractive set).

    ``path`` is a TOML file, ``example:NAME`` (a scenario shipped with the package, see
    :func:`~apmpc.scenario.read.example_scenarios`) or ``thesis:NAME`` (a thesis example, see
    :func:`~apmpc.scenario.read.thesis_scenarios`).  ``overrides`` sets dotted keys of the
    file's table before it is validated: ``{"controller.strategy": "periodic",
    "simulation.x0": [1, 0]}`` or ``["controller.M=8"]``
    (:func:`apmpc.scenario.overrides.apply_overrides`, as ``apmpc run --set``)."""
    data, source, base = read_file(file_path(path, "path"))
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


def _controller(data: dict[str, Any]) -> tuple[dict[str, Any], registry.StrategyInfo]:
    """The ``[controller]`` table and the registry entry of its strategy, whose keys
    (:attr:`~apmpc.scenario.registry.StrategyInfo.keys`) are the only ones it may hold."""
    controller = data["controller"]
    if not isinstance(controller, dict):
        raise InputError("expected a table", key="[controller]")
    if "strategy" not in controller:
        raise InputError("is required", key="[controller] strategy")
    info = registry.lookup(controller["strategy"])
    check_keys(controller, ("strategy", *info.keys), "[controller]")
    return controller, info


def _build(data: dict[str, Any], source: str, base: Path | None,
           progress: Callable[[str], None] | None = None) -> Scenario:
    model, constraints = plant_and_constraints(data, base, ("plant", "controller",
                                                            "simulation"))
    name = data.get("name", Path(source).stem)
    if not isinstance(name, str):
        raise InputError("expected a string", key="name")
    n, m = model.n, model.m
    Q, R = cost_weights(data.get("cost"), n, m)
    sim = simulation_settings(data["simulation"], n, constraints)
    x0, duration = sim.x0, sim.duration
    with section("channel"):
        uplink, downlink, timeout = build_channels(data.get("channel", {}), base)
    terminal = check_keys(data.get("terminal"), TERMINAL_KEYS, "[terminal]")
    disturbance_table = check_keys(data.get("disturbance"), DISTURBANCE_KEYS, "[disturbance]")
    controller, info = _controller(data)
    check_terminal_shapes(terminal, n, m)
    check_budget(controller, sim.table, disturbance_table, data.get("measurement"))
    setpoints = targets(data, model, constraints, duration)

    def build(target: SteadyState | None, x_start: np.ndarray | None) -> Strategy:
        """The strategy for one target, built on the problem in its error coordinates."""
        shifted = (model, constraints) if target is None else (
            model.about(target.x, target.u), constraints.shifted(target.x, target.u))
        ctx = BuildContext(source=source, model=shifted[0], Q=Q, R=R, constraints=shifted[1],
                           controller=controller, terminal=terminal,
                           disturbance=disturbance_table,
                           delay_bound=uplink.delay_max + downlink.delay_max,
                           progress=progress, x0=x_start)
        with parameters(info.keys), numerics("[controller]"):
            return info.build(ctx)

    strategy: Strategy
    if setpoints is None:
        strategy = inner = build(None, x0)
    elif len(setpoints) == 1:                   # a constant setpoint: the scheme steered to it
        target = setpoints[0][1]
        strategy = inner = build(target, x0 - target.x).steer_to(target,
                                                                  constraints=constraints)
    else:
        segments = [Segment(t, target.x, target.u,
                            build(target, x0 - target.x if j == 0 else None), target.y)
                    for j, (t, target) in enumerate(setpoints)]
        strategy = Tracking(model, segments, constraints=constraints)
        inner = segments[0].strategy
    with section("disturbance"), numerics("[disturbance]"):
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
                    downlink=downlink, timeout=timeout, convergence_radius=sim.convergence_radius,
                    output_step=sim.output_step, data=data, reltol=sim.reltol, sensor=sensor,
                    estimator=estimator, x_hat0=x_hat0)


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
    data, source, base = read_file(file_path(path, "path"))
    try:
        model, constraints = plant_and_constraints(data, base, ("plant", "controller"))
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
        with parameters(), numerics("[controller]"):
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
