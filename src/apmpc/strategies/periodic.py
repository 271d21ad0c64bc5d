"""Periodic MPC, the baseline of every table of the thesis.

* :class:`PeriodicLinearMPC` solves Problem 3.1 with pattern 1 (every input held for delta) at
  t_k = k delta and sends u*(t_k) -- Algorithm 3.1 with i_k = 1 for all k.
* :class:`PeriodicNonlinearMPC` solves the continuous-time OCP of Problem 4.1 at t_k = k delta
  by direct multiple shooting (IPOPT), warm-started from the shifted previous solution.

**Delay (Remarks 3.2 and 4.4).**  With a delay bound tau_d > 0, d = ceil(tau_d / delta), the
packet answering the report of t_k starts at t_k + d delta, when it has surely arrived.  The
controller predicts x(t_k + d delta) with its model under the inputs it has already sent and
the plant applies meanwhile (:class:`~apmpc.strategies.delay.SentInputs`; before the first
packet, the input the plant holds), solves the OCP from the prediction, and sends the first d
periods of its optimal input (d samples u*_0, ..., u*_{d-1} held for delta each, or the
trajectory u*(.) from the packet's start); the plant reports again at t_{k+1} = t_k + d delta,
the packet's start, and the next packet starts at t_k + 2 d delta, when this one's d periods
end.  With d = 1 (tau_d <= delta) the loop keeps its period: a report every delta, each input
decided one period ahead.  With d >= 2 the plant node, which holds one pending packet, cannot
keep d packets in flight, so a packet carries d periods and the reports come every d delta.
Each input is still decided from the prediction of the state at the period it applies to, and
d delta < T_p is required (:func:`~apmpc.strategies.delay.delay_steps`: the d periods must lie
within the horizon).  tau_d = 0 is the scheme without compensation: one period per packet,
starting at t_k.

**The theorem check.**  Every decision records ``theorem``, the MPC decrease between the
previous decision and this one, J*(x_{k+1}) <= J*(x_k) - F_k, where x_k is the state the OCP
is solved from (the predicted x(t_k + d delta); x(t_k) when d = 0) and F_k is the stage cost of
the d periods the packet covers along the optimal prediction.  It is the standard argument: the
tail of the optimal input, extended by the local controller of the terminal ingredients, is
feasible from the state where the next OCP starts, and costs J*(x_k) - F_k.  When the plant
applies the packet from its start and the model is exact, that state is the predicted x*_d:
the nominal prediction is exact for the linear sampled-data model, so for
:class:`PeriodicLinearMPC` the decrease holds exactly with Assumption 3.1's terminal
ingredients (checked to 1e-9 (1 + |J*(x_{k-1})|)).  For :class:`PeriodicNonlinearMPC` it holds
for the exact OCP with Assumption 4.2's terminal ingredients (``decrease = 1``); the NLP is
solved to IPOPT's tolerance on a discretised horizon, so the check has the tolerance of
:class:`~apmpc.numerics.value_bounds.DecreaseCheck`, and it is claimed only where Theorem 2.2's
argument applies: terminal ingredients certified for Assumption 4.2, and a plant that applies
u* itself (``apply = "trajectory"``, or held samples of a piecewise-constant u* on a grid of
multiples of delta); elsewhere ``holds`` is None with the reason.  A report at another time
than planned (a retry; with d >= 1 also a late packet, whose report comes at its arrival) is
not checked (holds None).  A planned report after a fault (with d = 0 a late packet, a lost
one and the fallback) is checked: what the plant applied then is not what the decision
planned, and the certificate's ``faults`` name it.
"""

from __future__ import annotations

import copy
from collections.abc import Mapping
from typing import Any, cast

import numpy as np
from numpy.typing import ArrayLike

from .._validation import Array, choice, positive_int, positive_scalar
from ..errors import InputError
from ..loop.faults import TheoremCheck
from ..loop.protocol import (
    ControlPacket,
    GridTrajectory,
    OpenLoopSchedule,
    ReportAt,
    SampleAndHold,
)
from ..loop.strategy import DelayMixin, Problem, Strategy
from ..models import LinearModel, NonlinearModel
from ..models.constraints import Constraints
from ..numerics.discretization import SampledData
from ..numerics.nlp_solvers import DEFAULT_NLP_SOLVER
from ..numerics.solvers import DEFAULT_SOLVER
from ..numerics.terminal import TerminalIngredients, continuous_terminal, discrete_terminal
from ..numerics.value_bounds import DecreaseCheck
from ..ocp import SampledDataProblem
from ..ocp.nonlinear import ContinuousOCP, OCPSolution, Parametrization
from .delay import Prediction, SentInputs, delay_steps

_QP_TOL = 1e-9

DECREASE = "MPC decrease: J*(x_{k+1}) <= J*(x_k) - F"
"""The name of the periodic schemes' theorem check."""


def horizon_steps(horizon: float, delta: float, key: str = "horizon") -> int:
    """N_p = T_p / delta, which must be a whole number."""
    ratio = horizon / delta
    N_p = round(ratio)
    if N_p < 1 or abs(ratio - N_p) > 1e-9 * max(1.0, ratio):
        raise InputError(f"the horizon T_p = {horizon:g} must be a whole multiple of delta = "
                         f"{delta:g}", key=key)
    return N_p


def decrease_theorem(record: dict[str, Any] | None, uncovered: str | None = None
                     ) -> dict[str, Any]:
    """The certificate's ``theorem`` from a :class:`DecreaseCheck` record: value J*(x_k), bound
    J*(x_{k-1}) - F_{k-1}.  ``holds`` is None, with a ``reason``, at the first decision, after
    an unplanned report, and when the configuration lies outside the theorem (``uncovered``
    says why; the numbers are then kept for inspection)."""
    if record is None:
        return TheoremCheck(DECREASE, None,
                            reason="the first decision: nothing to compare with").as_dict()
    value, bound = record["cost"], record["cost_k"] - record["required_decrease"]
    reason = uncovered if record["holds"] is not None else record["reason"]
    if reason is not None:
        return TheoremCheck(DECREASE, None, value, bound, reason).as_dict()
    return TheoremCheck(DECREASE, record["holds"], value, bound).as_dict()


class DelayCompensation:
    """What the periodic schemes share for a delay bound tau_d: d, the samples per packet,
    the inputs sent, the prediction and the decrease check (see the module docstring).

    Parameters
    ----------
    model : LinearModel or NonlinearModel
        The strategy's model (the prediction).
    tau_d, delta, horizon : float
        The delay bound, the period and T_p.
    check : DecreaseCheck
        The decrease check, with its numerical tolerance.
    uncovered : str, optional
        Why the decrease is not implied by this configuration (None: it is).
    """

    def __init__(self, model: LinearModel | NonlinearModel, tau_d: float, delta: float,
                 horizon: float, check: DecreaseCheck, uncovered: str | None = None):
        self.tau_d = positive_scalar(tau_d, "tau_d", allow_zero=True)
        self.d = delay_steps(self.tau_d, delta, horizon)
        self.samples = max(self.d, 1)
        self.delta = delta
        self.check = check
        self.uncovered = uncovered
        self._sent = SentInputs()
        self._predict = Prediction(model)

    def reset(self) -> None:
        self.check.reset()
        self._sent.reset()

    def session(self) -> DelayCompensation:
        """The same compensation for another plant session: a decrease check, a record of the
        inputs sent and a prediction of its own, empty (the prediction's cache of hold
        matrices is keyed by the hold length rounded to 1e-12, so a shared one would answer
        with the matrices of another session's length, different in the last bits)."""
        new = copy.copy(self)
        new.check = copy.copy(self.check)
        new.check.reset()
        new._sent = SentInputs()
        new._predict = Prediction(self._predict.model)
        return new

    def start(self, t: float) -> float:
        """t_k + d delta, when the packet answering the report of t_k starts."""
        return t + self.d * self.delta

    def predicted(self, t: float, x: Array, held: Array) -> Array:
        """x(t_k + d delta) from x(t_k) under the inputs sent (``held``, the input the plant
        holds, before the first packet); x itself when d = 0."""
        if not self.d:
            return x
        return self._predict(x, self._sent.pieces(t, self.start(t), held))

    def settle(self, strategy: Strategy, t: float, cost: float, stage_cost: float,
               schedule: OpenLoopSchedule, held: Array) -> dict[str, Any]:
        """Check the previous decision against J*(x_k) = ``cost``, expect the decrease of this
        one (``stage_cost`` over its packet) at t_k + samples delta, and remember its
        ``schedule`` (prediction coordinates); returns the certificate's part.  Reports that
        are estimates (``strategy.estimate``, output feedback) lie outside the theorem."""
        record = self.check.verify(t, cost)
        self.check.expect(t, cost, stage_cost, t + self.samples * self.delta)
        if self.d:
            self._sent.sent(self.start(t), schedule, held)
        uncovered = self.uncovered
        if uncovered is None and strategy.estimate is not None:
            uncovered = ("the reported states are estimates (output feedback): the decrease "
                         "is proved for the true state")
        cert: dict[str, Any] = {"theorem": decrease_theorem(record, uncovered)}
        if record is not None and uncovered is None:
            cert["decrease_check"] = record
        return cert

    def settings(self) -> dict[str, Any]:
        out: dict[str, Any] = {"tau_d": self.tau_d, "delay_steps": self.d,
                               "samples_per_packet": self.samples}
        if self.uncovered is not None:
            out["decrease_not_covered"] = self.uncovered
        return out


class LinearMPCBase(Strategy):
    """What the sampled-data linear schemes share: plant, cost, constraints, terminal
    ingredients (Assumption 3.1) and the QPs of Problem 3.1."""

    model: LinearModel

    def __init__(self, model: LinearModel, Q: ArrayLike, R: ArrayLike, *, horizon: float,
                 delta: float, constraints: Constraints | None = None,
                 terminal: TerminalIngredients | None = None, solver: str = DEFAULT_SOLVER,
                 solver_options: Mapping[str, Any] | None = None):
        super().__init__()
        problem = self._adopt(Problem.build(
            model, Q, R, constraints, terminal, who=f"the {self.name} strategy",
            linear=f"the {self.name} strategy needs a linear plant"))
        model = self.model
        self.delta = positive_scalar(delta, "delta")
        self.horizon = positive_scalar(horizon, "horizon")
        self.N_p = horizon_steps(self.horizon, self.delta)
        self.base_interval = self.delta
        self.terminal = problem.terminal or discrete_terminal(model, self.Q, self.R, self.delta,
                                                              self.constraints)
        self.sampled = SampledData(model.A, model.B, self.Q, self.R)
        self.problem = SampledDataProblem(self.sampled, self.terminal, self.delta, self.N_p,
                                          self.constraints, solver=solver,
                                          solver_options=solver_options)
        self.problem.qp(1)

    def _new_session_state(self) -> None:
        """The QPs of Problem 3.1 with this session's buffers and solver workspaces (their
        matrices shared, :meth:`SampledDataProblem.session`)."""
        super()._new_session_state()
        self.problem = self.problem.session()

    def settings(self) -> dict[str, Any]:
        return {"name": self.name, "horizon": self.horizon, "delta": self.delta,
                "N_p": self.N_p,
                "solver": f"{self.problem.qp(1).solver_description} (condensed, pre-stabilised "
                          "with K)",
                "constraints": self.constraints.as_dict()}


class PeriodicLinearMPC(DelayMixin, LinearMPCBase):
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
    tau_d : float
        Delay bound of Remark 3.2 (0: no compensation; see the module docstring), with
        ceil(tau_d / delta) delta < T_p.
    solver : str
        The QP solver of Problem 3.1 (default "daqp"; "osqp", "piqp", "highs", "clarabel"
        where installed: :mod:`apmpc.numerics.solvers`).
    solver_options : mapping, optional
        The solver's own settings.
    """

    name = "periodic"
    shares_problem = True

    def __init__(self, model: LinearModel, Q: ArrayLike, R: ArrayLike, *, horizon: float,
                 delta: float, constraints: Constraints | None = None,
                 terminal: TerminalIngredients | None = None, tau_d: float = 0.0,
                 solver: str = DEFAULT_SOLVER, solver_options: Mapping[str, Any] | None = None):
        super().__init__(model, Q, R, horizon=horizon, delta=delta, constraints=constraints,
                         terminal=terminal, solver=solver, solver_options=solver_options)
        self.delay = DelayCompensation(model, tau_d, self.delta, self.horizon,
                                       DecreaseCheck(0.0, rtol=_QP_TOL, atol=_QP_TOL))
        self.tau_d = self.delay.tau_d

    def reset(self) -> None:
        super().reset()
        self.delay.reset()

    def _new_session_state(self) -> None:
        """Also the decrease check and the inputs sent (:meth:`DelayCompensation.session`)."""
        super()._new_session_state()
        self.delay = self.delay.session()

    def _decide(self, t: float, x: Array) -> ControlPacket:
        delay, held = self.delay, self.held_error_input()
        x = delay.predicted(t, x, held)
        qp = self.problem.qp(1)
        with self.solves.timed():
            sol = qp.solve(x)
        s = delay.samples
        if s == 1:
            u, F = sol.u0[None, :], self.problem.stage_cost(x, sol.u0, 1)
        else:
            u = sol.u[:s]
            F = float(sum(self.problem.stage_cost(sol.x[j], u[j], 1) for j in range(s)))
        durations = np.full(s, self.delta)
        cert = {"pattern": 1, "cost": sol.cost, "stage_cost": F,
                "terminal_value": sol.terminal_value, "terminal_active": sol.terminal_active,
                **delay.settle(self, t, sol.cost, F, SampleAndHold(u, durations), held)}
        if delay.d:
            cert["start"] = delay.start(t)
            cert["predicted_state"] = self.coords.plant_state(x).tolist()
        return ControlPacket(t=t, start=delay.start(t) if delay.d else None,
                             schedule=SampleAndHold(self.coords.plant_input(u), durations),
                             next_report=ReportAt(t + s * self.delta), fallback=self.fallback(),
                             certificate=cert)

    def settings(self) -> dict[str, Any]:
        return {**super().settings(), **self.delay.settings()}


class PeriodicNonlinearMPC(DelayMixin, Strategy):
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
    tau_d : float
        Delay bound of Remark 4.4 (0: no compensation; see the module docstring), with
        ceil(tau_d / delta) delta < T_p.
    substeps, solver, solver_options :
        See :class:`apmpc.ocp.nonlinear.ContinuousOCP`.
    """

    name = "periodic"
    terminal: TerminalIngredients

    def __init__(self, model: LinearModel | NonlinearModel, Q: ArrayLike, R: ArrayLike, *,
                 horizon: float, delta: float, constraints: Constraints | None = None,
                 terminal: TerminalIngredients | None = None, intervals: int | None = None,
                 parametrization: str | None = None, apply: str = "hold", tau_d: float = 0.0,
                 substeps: int = 4, solver: str = DEFAULT_NLP_SOLVER,
                 solver_options: dict[str, Any] | None = None):
        super().__init__()
        self._adopt(Problem.build(model, Q, R, constraints, terminal, who="periodic MPC"))
        model = self.model
        self.delta = positive_scalar(delta, "delta")
        self.horizon = positive_scalar(horizon, "horizon")
        self.base_interval = self.delta
        self.apply = choice(apply, "apply", ("hold", "trajectory"))
        if terminal is None:
            terminal = self.terminal = continuous_terminal(
                model, self.Q, self.R, self.constraints, decrease=1.0,
                convention="x'Px <= epsilon")
        self.intervals = (horizon_steps(self.horizon, self.delta) if intervals is None
                          else positive_int(intervals, "intervals"))
        if parametrization is None:
            parametrization = "linear" if self.constraints.du_max is not None else "hold"
        self.parametrization = cast(Parametrization, choice(parametrization, "parametrization",
                                                            ("hold", "linear")))
        level = terminal.level_f if terminal.level_f is not None else terminal.level
        self.ocp = ContinuousOCP(model, self.Q, self.R, terminal.P, horizon=self.horizon,
                                 intervals=self.intervals, constraints=self.constraints,
                                 terminal_level=level, parametrization=self.parametrization,
                                 substeps=substeps, solver=solver, solver_options=solver_options)
        self.delay = DelayCompensation(model, tau_d, self.delta, self.horizon, DecreaseCheck(0.0),
                                       self._uncovered())
        self.tau_d = self.delay.tau_d
        self._previous: tuple[float, OCPSolution] | None = None

    def reset(self) -> None:
        super().reset()
        self.ocp.reset()
        self.delay.reset()
        self._previous = None

    def _uncovered(self) -> str | None:
        """Why the MPC decrease is not implied here (None: it is).  It needs Assumption 4.2's
        terminal ingredients, certified with decrease = 1 (dV_f/dt <= -F on Phi under K x), and
        a plant that applies the optimal input itself: the trajectory, or samples held over
        grid intervals on which u* is constant."""
        cert = self.terminal.certificate
        if self.terminal.K is None or "decrease_check" not in cert \
                or cert.get("decrease", 0.0) < 1.0:
            return ("the terminal ingredients are not certified for Assumption 4.2 "
                    "(dV_f/dt <= -F on Phi under a local gain K)")
        step = self.horizon / self.intervals
        ratio = step / self.delta
        if self.apply == "hold" and (self.parametrization != "hold"
                                     or abs(ratio - round(ratio)) > 1e-9 or round(ratio) < 1):
            return ("the plant holds samples of u*, which is not constant over each period "
                    "(apply = \"trajectory\", or parametrization = \"hold\" on a grid of "
                    "multiples of delta, applies u* itself)")
        return None

    def _decide(self, t: float, x: Array) -> ControlPacket:
        delay, held = self.delay, self.held_error_input()
        start = delay.start(t)
        x = delay.predicted(t, x, held)
        if self._previous is not None:
            self.ocp.warm_start(self._previous[1], start - self._previous[0])
        with self.solves.timed():
            sol = self.ocp.solve(x)
        self._previous = (start, sol)
        s = delay.samples
        if self.apply == "hold":
            values = sol.input_at(self.delta * np.arange(s))
            durations = np.full(s, self.delta)
            schedule: SampleAndHold | GridTrajectory = SampleAndHold(values, durations)
            sent: SampleAndHold | GridTrajectory = SampleAndHold(self.coords.plant_input(values),
                                                                 durations)
        else:
            values = sol.u if sol.parametrization == "linear" else np.vstack([sol.u, sol.u[-1:]])
            schedule = GridTrajectory(sol.nodes, values, sol.parametrization)
            sent = GridTrajectory(sol.nodes, self.coords.plant_input(values), sol.parametrization)
        F = float(sol.running_cost(s * self.delta))
        cert = {"cost": sol.cost, "status": sol.status, "iterations": sol.iterations,
                "terminal_value": float(self.terminal.value(sol.x[-1])), "stage_integral": F,
                **delay.settle(self, t, sol.cost, F, schedule, held)}
        if delay.d:
            cert["start"] = start
            cert["predicted_state"] = self.coords.plant_state(x).tolist()
        return ControlPacket(t=t, start=start if delay.d else None, schedule=sent,
                             next_report=ReportAt(t + s * self.delta), fallback=self.fallback(),
                             certificate=cert)

    def settings(self) -> dict[str, Any]:
        return {"name": self.name, "horizon": self.horizon, "delta": self.delta,
                "intervals": self.intervals, "parametrization": self.parametrization,
                "apply": self.apply, "substeps": self.ocp.substeps,
                "solver": self.ocp.solver_name, **self.delay.settings(),
                "constraints": self.constraints.as_dict()}
