"""The sections of a scenario read after the plant: ``[cost]``, ``[simulation]`` (with the size
budget of a run), the shapes of ``[terminal]``, ``[disturbance]`` and ``[reference]`` (the
setpoints, or ``[plant] x_op``).  Each is validated against its keys in
:mod:`apmpc.scenario.schema`, with one-line messages naming ``[section] key``."""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from .._validation import (
    as_matrix,
    as_vector,
    boolean,
    choice,
    finite_number,
    in_interval,
    positive_scalar,
    seed,
    symmetric_psd,
)
from ..errors import InputError
from ..models import (
    ConstantDisturbance,
    Disturbance,
    LinearModel,
    NonlinearModel,
    SinusoidDisturbance,
    UniformDisturbance,
    worst_case_direction,
)
from ..models.constraints import Constraints
from ..numerics.targets import SteadyState, steady_state
from ..numerics.terminal import TerminalIngredients
from . import schema
from .checks import check_keys, section

REFERENCE_KEYS = schema.keys("reference")
STEP_KEYS = schema.keys("reference.steps")
COST_KEYS = schema.keys("cost")
TERMINAL_KEYS = schema.keys("terminal")
DISTURBANCE_KEYS = schema.keys("disturbance")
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


def cost_weights(table: Any, n: int, m: int) -> tuple[np.ndarray, np.ndarray]:
    """Q (positive semidefinite) and R (positive definite) of ``[cost]``."""
    with section("cost"):
        cost = check_keys(table, COST_KEYS, "[cost]")
        if "Q" not in cost or "R" not in cost:
            raise InputError("both Q and R are required", key="[cost]")
        return (symmetric_psd(cost["Q"], "Q", n, definite=False),
                symmetric_psd(cost["R"], "R", m, definite=True))


@dataclass(frozen=True)
class Simulation:
    """The run settings of ``[simulation]`` (:data:`~apmpc.scenario.schema.SECTIONS`)."""

    table: dict[str, Any]
    x0: np.ndarray
    duration: float
    convergence_radius: float
    output_step: float
    reltol: float | None


def simulation_settings(table: Any, n: int, constraints: Constraints) -> Simulation:
    """``[simulation]``: x0 (inside the hard state constraints), the duration, the recording
    and the integrator's tolerance."""
    with section("simulation"):
        sim = check_keys(table, SIMULATION_KEYS, "[simulation]")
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
    return Simulation(sim, x0, duration, radius, output_step, reltol)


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


def check_terminal_shapes(terminal: dict[str, Any], n: int, m: int) -> None:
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
    check_keys(table, DISTURBANCE_KEYS, "[disturbance]")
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


def _target_spec(table: dict[str, Any], where: str, n: int, p: int, m: int
                 ) -> dict[str, np.ndarray]:
    """The ``y`` or ``x`` (exactly one) and optional ``u`` of a reference (table or step)."""
    given = [k for k in ("y", "x") if k in table]
    if len(given) != 1:
        raise InputError("give exactly one of y (an output reference) or x (a state "
                         "reference)", key=where)
    size = {"y": p, "x": n}
    spec: dict[str, np.ndarray] = {
        k: as_vector(table[k], f"{where} {k}" if where.endswith("]") else f"{where}.{k}",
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


def targets(data: dict[str, Any], model: LinearModel | NonlinearModel,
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
    ref = check_keys(ref, REFERENCE_KEYS, "[reference]")
    segments = [(0.0, _steady(model, constraints, _target_spec(ref, "[reference]", n, p, m),
                              "[reference]"))]
    steps = ref.get("steps", [])
    if not isinstance(steps, list):
        raise InputError("expected a list of tables {t = ..., y = [...]}",
                         key="[reference] steps")
    for j, step in enumerate(steps):
        where = f"[reference] steps[{j}]"
        step = check_keys(step, STEP_KEYS, where)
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
