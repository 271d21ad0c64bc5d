"""Periodic MPC, the baseline of every table of the thesis.

* :class:`PeriodicLinearMPC` solves Problem 3.1 with pattern 1 (every input held for delta) at
  t_k = k delta and sends u*(t_k) -- Algorithm 3.1 with i_k = 1 for all k.
* :class:`PeriodicNonlinearMPC` solves the continuous-time OCP of Problem 4.1 at t_k = k delta
  by direct multiple shooting (IPOPT), warm-started from the shifted previous solution.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from .._validation import Array, choice, positive_int, positive_scalar, symmetric_psd
from ..errors import InputError
from ..loop.protocol import ControlPacket, GridTrajectory, ReportAt, hold_packet
from ..loop.strategy import Strategy
from ..models import LinearModel, NonlinearModel
from ..models.constraints import Constraints
from ..numerics.discretization import SampledData
from ..numerics.solvers import DEFAULT_SOLVER
from ..numerics.terminal import TerminalIngredients, continuous_terminal, discrete_terminal
from ..ocp import SampledDataProblem
from ..ocp.nonlinear import ContinuousOCP, OCPSolution


def horizon_steps(horizon: float, delta: float, key: str = "horizon") -> int:
    """N_p = T_p / delta, which must be a whole number."""
    ratio = horizon / delta
    N_p = round(ratio)
    if N_p < 1 or abs(ratio - N_p) > 1e-9 * max(1.0, ratio):
        raise InputError(f"the horizon T_p = {horizon:g} must be a whole multiple of delta = "
                         f"{delta:g}", key=key)
    return N_p


class LinearMPCBase(Strategy):
    """What the sampled-data linear schemes share: plant, cost, constraints, terminal
    ingredients (Assumption 3.1) and the QPs of Problem 3.1."""

    def __init__(self, model: LinearModel, Q: ArrayLike, R: ArrayLike, *, horizon: float,
                 delta: float, constraints: Constraints | None = None,
                 terminal: TerminalIngredients | None = None, solver: str = DEFAULT_SOLVER,
                 solver_options: Mapping[str, Any] | None = None):
        super().__init__()
        if not isinstance(model, LinearModel):
            raise InputError(f"the {self.name} strategy needs a linear plant", key="model")
        self.model = model
        self.Q = symmetric_psd(Q, "Q", model.n, definite=False)
        self.R = symmetric_psd(R, "R", model.m, definite=True)
        self.delta = positive_scalar(delta, "delta")
        self.horizon = positive_scalar(horizon, "horizon")
        self.N_p = horizon_steps(self.horizon, self.delta)
        self.base_interval = self.delta
        self.constraints = self.own_constraints(model, constraints)
        self.terminal = terminal or discrete_terminal(model, self.Q, self.R, self.delta,
                                                      self.constraints)
        self.sampled = SampledData(model.A, model.B, self.Q, self.R)
        self.problem = SampledDataProblem(self.sampled, self.terminal, self.delta, self.N_p,
                                          self.constraints, solver=solver,
                                          solver_options=solver_options)
        self.problem.qp(1)

    def settings(self) -> dict[str, Any]:
        return {"name": self.name, "horizon": self.horizon, "delta": self.delta,
                "N_p": self.N_p,
                "solver": f"{self.problem.qp(1).solver_description} (condensed, pre-stabilised "
                          "with K)",
                "constraints": self.constraints.as_dict()}


class PeriodicLinearMPC(LinearMPCBase):
    """Periodic sampled-data MPC: Problem 3.1 with pattern 1 at every t_k = k delta.

    Parameters
    ----------
    model : LinearModel
        The plant (3.1).
    Q, R : array_like
        Stage-cost weights of (3.2).
    horizon : float
        T_p (a whole multiple of delta).
    delta : float
        The sampling interval (and the OCP's grid).
    constraints : Constraints, optional
        U and X.
    terminal : TerminalIngredients, optional
        Default: :func:`apmpc.numerics.terminal.discrete_terminal` for delta.
    solver : str
        The QP solver of Problem 3.1 (default "daqp"; "osqp", "piqp", "highs", "clarabel"
        where installed: :mod:`apmpc.numerics.solvers`).
    solver_options : mapping, optional
        The solver's own settings.
    """

    name = "periodic"

    def _decide(self, t: float, x: Array) -> ControlPacket:
        qp = self.problem.qp(1)
        with self.solves.timed():
            sol = qp.solve(x)
        u0 = sol.u0
        cert = {"pattern": 1, "cost": sol.cost, "stage_cost": self.problem.stage_cost(x, u0, 1),
                "terminal_value": sol.terminal_value, "terminal_active": sol.terminal_active}
        return hold_packet(t, self.plant_input(u0), self.delta, fallback=self.fallback(),
                           certificate=cert)



class PeriodicNonlinearMPC(Strategy):
    """Periodic continuous-time MPC: Problem 4.1 solved at every t_k = k delta.

    Parameters
    ----------
    model : LinearModel or NonlinearModel
        The plant (2.5) / (4.1).
    Q, R : array_like
        Stage cost (4.3).
    horizon : float
        T_p.
    delta : float
        The update interval.
    constraints : Constraints, optional
        Input bounds, state bounds, slope bound du_max (K_u of (4.7)).
    terminal : TerminalIngredients, optional
        V_f = x'Px and the terminal constraint V_f <= epsilon_f (Phi_f, (4.6)); default
        :func:`apmpc.numerics.terminal.continuous_terminal` (Assumption 4.2).
    intervals : int, optional
        Shooting intervals (default T_p / delta).
    parametrization : {"hold", "linear"}, optional
        Input between nodes (default "linear" when du_max is given, else "hold").
    apply : {"hold", "trajectory"}
        What the packet carries: u*(t_k) held for delta (sample-and-hold, Chapter 4), or the
        optimal input trajectory u*(.) on the OCP grid (Chapter 5, (5.12)).
    substeps, solver, solver_options :
        See :class:`apmpc.ocp.nonlinear.ContinuousOCP`.
    """

    name = "periodic"

    def __init__(self, model: LinearModel | NonlinearModel, Q: ArrayLike, R: ArrayLike, *,
                 horizon: float, delta: float, constraints: Constraints | None = None,
                 terminal: TerminalIngredients | None = None, intervals: int | None = None,
                 parametrization: str | None = None, apply: str = "hold", substeps: int = 4,
                 solver: str = "ipopt", solver_options: dict[str, Any] | None = None):
        super().__init__()
        self.model = model
        self.Q = symmetric_psd(Q, "Q", model.n, definite=False)
        self.R = symmetric_psd(R, "R", model.m, definite=True)
        self.delta = positive_scalar(delta, "delta")
        self.horizon = positive_scalar(horizon, "horizon")
        self.base_interval = self.delta
        self.constraints = self.own_constraints(model, constraints)
        self.apply = choice(apply, "apply", ("hold", "trajectory"))
        if terminal is None:
            terminal = continuous_terminal(model, self.Q, self.R, self.constraints, decrease=1.0,
                                           convention="x'Px <= epsilon")
        self.terminal = terminal
        self.intervals = (horizon_steps(self.horizon, self.delta) if intervals is None
                          else positive_int(intervals, "intervals"))
        if parametrization is None:
            parametrization = "linear" if self.constraints.du_max is not None else "hold"
        self.parametrization = choice(parametrization, "parametrization", ("hold", "linear"))
        level = terminal.level_f if terminal.level_f is not None else terminal.level
        self.ocp = ContinuousOCP(model, self.Q, self.R, terminal.P, horizon=self.horizon,
                                 intervals=self.intervals, constraints=self.constraints,
                                 terminal_level=level, parametrization=self.parametrization,
                                 substeps=substeps, solver=solver, solver_options=solver_options)
        self._previous: tuple[float, OCPSolution] | None = None

    def reset(self) -> None:
        super().reset()
        self.ocp.reset()
        self._previous = None

    def _decide(self, t: float, x: Array) -> ControlPacket:
        if self._previous is not None:
            self.ocp.warm_start(self._previous[1], t - self._previous[0])
        with self.solves.timed():
            sol = self.ocp.solve(x)
        self._previous = (t, sol)
        cert = {"cost": sol.cost, "status": sol.status, "iterations": sol.iterations,
                "terminal_value": float(self.terminal.value(sol.x[-1]))}
        if self.apply == "hold":
            return hold_packet(t, self.plant_input(sol.input_at(0.0)), self.delta,
                               fallback=self.fallback(),
                               certificate=cert)
        values = sol.u if sol.parametrization == "linear" else np.vstack([sol.u, sol.u[-1:]])
        schedule = GridTrajectory(sol.nodes, self.plant_input(values), sol.parametrization)
        return ControlPacket(t=t, schedule=schedule, next_report=ReportAt(t + self.delta),
                             fallback=self.fallback(), certificate=cert)

    def settings(self) -> dict[str, Any]:
        return {"name": self.name, "horizon": self.horizon, "delta": self.delta,
                "intervals": self.intervals, "parametrization": self.parametrization,
                "apply": self.apply, "substeps": self.ocp.substeps,
                "solver": self.ocp.solver_name,
                "constraints": self.constraints.as_dict()}
