"""The closed loop in simulation: plant node, channels and controller node wired together.

:func:`simulate` is a discrete-event simulation on a virtual clock: the event engine of
:mod:`apmpc.loop.engine` (the same engine the network's plant process drives on the wall clock)
with a :class:`~apmpc.loop.engine.VirtualNetwork` and the model propagated exactly (LTI) or with
CVODES (nonlinear) by :mod:`apmpc.loop.propagation`.  Everything that happens at one instant (a
report, the controller's answer over a zero-delay channel, the plant applying it) is settled
before time moves on.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from .._validation import Array, as_vector, positive_scalar, symmetric_psd
from ..errors import Cancellation, InputError, StopRequested
from ..models import Disturbance, LinearModel, NoDisturbance, NonlinearModel
from ..models.interop import as_model
from ..models.measurement import Sensor
from ..numerics.estimation import Estimator
from .channel import Channel
from .controller_node import ControllerNode, InitialDecisionFailed
from .engine import ModelDrive, PlantLoop, VirtualNetwork, numeric_law, retry_timeout
from .ledger import Ledger
from .metrics import SoftRows
from .plant_node import PlantNode
from .propagation import NONLINEAR_TOLERANCES
from .result import Result, RunRecord, build_result
from .sensing import ObservedDrive, check_sensing, inform
from .strategy import Strategy, options_of

__all__ = ["ClosedLoop", "SimulationOptions", "simulate"]


@dataclasses.dataclass(frozen=True)
class SimulationOptions:
    """The options of :func:`simulate`, validated once, when they are made (do-mpc's settings,
    acados's options): ``simulate(model, strategy, x0, duration, disturbance=..., ...)`` makes
    one from its keywords; ``simulate(..., options=SimulationOptions(...))`` takes one made
    before (keywords given beside it replace its fields).

    Attributes
    ----------
    disturbance : Disturbance, optional
        Additive w(t) acting on the true plant (default none).
    uplink, downlink : Channel, optional
        Plant -> controller and controller -> plant channels (default ideal).  Each is reset
        to its seed first (:meth:`~apmpc.loop.channel.Channel.reset`): a channel used for
        several runs gives each the same losses and delays.
    timeout : float, optional
        Retransmission timeout of an unanswered report (default: the strategy's base interval,
        and at least twice the worst round trip, when a channel can lose or delay; never
        otherwise).
    output_step : float
        Step of the recorded output grid (event times are recorded too).
    convergence_radius : float
        ||x|| <= this counts as converged (||x - x_s(t)|| for a strategy with a setpoint,
        :meth:`~apmpc.loop.strategy.Strategy.target_at`).
    reltol : float, optional
        Relative tolerance of the nonlinear plant's integrator (CVODES; absolute tolerance
        reltol / 10; default 1e-9).  Tighten it when a scheme's thresholds are finer than
        the plant's integration error (the Chapter 5 examples).
    Q, R : array_like, optional
        Weights of the recorded cost int x'Qx + u'Ru (default the strategy's).
    bounds : dict, optional
        ``u_min``, ``u_max``, ``x_min``, ``x_max`` for the constraint-violation metric (default
        the strategy's constraints).
    scenario : str
        The run's name in its result (default the model's name).
    settings : dict, optional
        Entries added to the result's settings.
    progress : callable, optional
        Called as ``progress(t, duration)`` while the run advances.
    strict_start : bool
        Raise :class:`apmpc.controller_node.InitialDecisionFailed` when the first decision
        fails for any reason (default: only when it is infeasible; other failures are
        recorded and the fallback applies, as at any later decision).
    sensor : Sensor, optional
        Output feedback: what the plant node measures (y = C x + D u + v every
        ``sensor.period``).  Without an estimator C must be the identity: the node reports the
        noisy state.  Default: the node measures the state exactly, whenever it needs it.
    estimator : Estimator, optional
        The plant node's estimator (:mod:`apmpc.numerics.estimation`; its sensor is the run's):
        the node evaluates its rules on, and reports, the estimate x^ (:mod:`apmpc.loop.
        sensing`).  The result's ``metrics.estimation`` and ``estimation`` hold the error.
    x_hat0 : array_like, optional
        The estimator's prior at t_0 (default zero).
    cancel : Cancellation, optional
        The job's stop request (:class:`apmpc.errors.Cancellation`), looked at every step:
        once requested, the run raises :class:`apmpc.errors.StopRequested` (the whole job
        stops, not only this run).  A plain KeyboardInterrupt without it ends this run only,
        which returns its partial result.

    Raises
    ------
    InputError
        An option of the wrong kind or out of range (key: the option).
    """

    disturbance: Disturbance | None = None
    uplink: Channel | None = None
    downlink: Channel | None = None
    timeout: float | None = None
    output_step: float = 0.01
    convergence_radius: float = 1e-3
    reltol: float | None = None
    Q: ArrayLike | None = None
    R: ArrayLike | None = None
    bounds: dict[str, Any] | None = None
    scenario: str = ""
    settings: dict[str, Any] | None = None
    progress: Callable[[float, float], None] | None = None
    strict_start: bool = False
    sensor: Sensor | None = None
    estimator: Estimator | None = None
    x_hat0: ArrayLike | None = None
    cancel: Cancellation | None = None

    def __post_init__(self) -> None:
        from .._validation import in_interval
        if self.disturbance is not None and not isinstance(self.disturbance, Disturbance):
            raise InputError(f"expected an apmpc Disturbance, got "
                             f"{type(self.disturbance).__name__}", key="disturbance",
                             source="argument")
        for name, ch in (("uplink", self.uplink), ("downlink", self.downlink)):
            if ch is not None and not isinstance(ch, Channel):
                raise InputError(f"expected an apmpc Channel, got {type(ch).__name__}",
                                 key=name, source="argument")
        if self.timeout is not None:
            positive_scalar(self.timeout, "timeout")
        positive_scalar(self.convergence_radius, "convergence_radius")
        if self.reltol is not None:
            in_interval(self.reltol, "reltol", 1e-15, 1e-3)
        if self.progress is not None and not callable(self.progress):
            raise InputError("expected a callable progress(t, duration)", key="progress",
                             source="argument")
        if self.cancel is not None and not isinstance(self.cancel, Cancellation):
            raise InputError(f"expected an apmpc Cancellation, got "
                             f"{type(self.cancel).__name__}", key="cancel", source="argument")

    def watched_progress(self) -> Callable[[float, float], None] | None:
        """``progress`` with the stop request looked at first, at every step (None when
        there is neither)."""
        cancel, progress = self.cancel, self.progress
        if cancel is None:
            return progress

        def step(t: float, total: float) -> None:
            cancel.check()
            if progress is not None:
                progress(t, total)
        return step


def _check_loop(model: Any, strategy: Any) -> None:
    """The model and the strategy fit each other (InputError, key = the argument)."""
    if not isinstance(model, LinearModel | NonlinearModel):
        raise InputError(f"expected a LinearModel or NonlinearModel, got "
                         f"{type(model).__name__}", key="model", source="argument")
    if not isinstance(strategy, Strategy):
        raise InputError(f"expected an apmpc Strategy, got {type(strategy).__name__}",
                         key="strategy", source="argument")
    own = strategy.model
    if (own.n, own.m) != (model.n, model.m):
        raise InputError(f"the strategy controls a plant with n = {own.n}, m = {own.m}, but "
                         f"the model has n = {model.n}, m = {model.m}", key="strategy",
                         source="argument")
    strategy.plant_constraints.check_dimensions(model.n, model.m, key="strategy.constraints")


def simulate(model: LinearModel | NonlinearModel, strategy: Strategy, x0: ArrayLike,
             duration: float, *, options: SimulationOptions | None = None,
             **keywords: Any) -> Result:
    """Run the networked closed loop from ``x0`` over ``[0, duration]``.

    Parameters
    ----------
    model : LinearModel or NonlinearModel
        The true plant (the strategy has its own copy of the model).
    strategy : Strategy
        The controller-side scheme.
    x0 : array_like
        Initial state x(t_0), t_0 = 0.
    duration : float
        End of the run.
    options : SimulationOptions, optional
        The run's options, made before (default: all defaults).
    **keywords
        The options by name (:class:`SimulationOptions`: ``disturbance``, ``uplink``,
        ``downlink``, ``timeout``, ``output_step``, ``convergence_radius``, ``reltol``, ``Q``,
        ``R``, ``bounds``, ``scenario``, ``settings``, ``progress``, ``strict_start``,
        ``sensor``, ``estimator``, ``x_hat0``, ``cancel``), replacing those of ``options``.

    Returns
    -------
    Result
        Metrics, decisions, trajectory, ledger and failures.  A run interrupted by an exception
        inside the loop still returns everything computed so far (``completed`` is False and
        the exception is listed in ``failures``).
    """
    model = as_model(model, who="simulate")
    _check_loop(model, strategy)
    opts = options_of(SimulationOptions, options, keywords, "simulate")
    if opts.disturbance is not None and opts.disturbance.n != model.n:
        raise InputError(f"acts on {opts.disturbance.n} states, the model has {model.n}",
                         key="disturbance", source="argument")
    uplink = opts.uplink or Channel()
    downlink = opts.downlink or Channel()
    for channel in {id(uplink): uplink, id(downlink): downlink}.values():
        channel.reset()                   # the same seed gives the same run, every time
    timeout = opts.timeout
    if timeout is None:
        timeout = retry_timeout(uplink, downlink, strategy,
                                reliable=uplink.is_ideal and downlink.is_ideal)
    settings = {"uplink": uplink.describe(), "downlink": downlink.describe(),
                **(opts.settings or {})}
    loop = ClosedLoop(
        model, strategy, x0, duration,
        link=lambda controller, ledger: VirtualNetwork(controller, uplink, downlink, ledger),
        timeout=timeout, options=dataclasses.replace(opts, settings=settings))
    try:
        loop.engine.run(opts.watched_progress())
    except KeyboardInterrupt as exc:
        loop.interrupted_by(exc)
    except Exception as exc:
        loop.failed(exc)
    return loop.result()


class FallbackClock:
    """The time the plant spends on its fallback law: from the engine's ``on_fallback``
    (:class:`~apmpc.loop.engine.PlantLoop`: the schedule ran out before a newer packet) to the
    first settled instant at which the plant node applies a packet again (the time before the
    first packet, under the initial input, is not counted)."""

    def __init__(self) -> None:
        self.starts: list[float] = []
        self.total = 0.0
        self._since: float | None = None

    def start(self, t: float) -> None:
        """The plant switched to its fallback at ``t``."""
        self.starts.append(t)
        if self._since is None:
            self._since = t

    def settled(self, t: float, in_fallback: bool) -> None:
        """The plant has settled at ``t``, in its fallback or not."""
        if self._since is not None and not in_fallback:
            self.total += t - self._since
            self._since = None

    def time(self, t_end: float) -> float:
        """The fallback time up to ``t_end`` (the run's end), in seconds."""
        return self.total + (0.0 if self._since is None else max(0.0, t_end - self._since))


class _TimedPlantLoop(PlantLoop):
    """The event engine, telling its :class:`FallbackClock` after every settled instant."""

    def __init__(self, node: PlantNode, drive: ModelDrive | ObservedDrive, link: Any,
                 duration: float, clock: FallbackClock):
        super().__init__(node, drive, link, duration, on_fallback=clock.start)
        self.clock = clock

    def settle(self) -> None:
        super().settle()
        self.clock.settled(self.t, self.node.in_fallback)


class ClosedLoop:
    """One networked loop assembled for a run: the plant node, the controller node with the
    strategy, the drive (the model propagated exactly) and the event engine, with a link
    between plant and controller; and, at the end, its :class:`~apmpc.loop.result.Result`.

    :func:`simulate` runs one on a :class:`~apmpc.loop.engine.VirtualNetwork`;
    :mod:`apmpc.loop.many_loops` runs several on one shared medium.

    Parameters
    ----------
    link : callable
        ``link(controller_node, ledger)`` -> the :class:`~apmpc.loop.engine.PlantLink` (it
        must also have ``drain()``, which closes the books after the run and returns the
        failures of late decisions).
    timeout : float
        The retransmission timeout, resolved by the caller (:func:`retry_timeout`).
    options : SimulationOptions, optional
        The run's options: its channels, ``timeout`` and ``progress`` are the caller's to use
        (the link, the timeout above, the engine's run); every other field applies here.
    """

    def __init__(self, model: LinearModel | NonlinearModel, strategy: Strategy, x0: ArrayLike,
                 duration: float, *, link: Callable[[ControllerNode, Ledger], Any],
                 timeout: float, options: SimulationOptions | None = None):
        opts = options or SimulationOptions()
        sensor, estimator, x_hat0 = opts.sensor, opts.estimator, opts.x_hat0
        check_sensing(model, sensor, estimator)
        self.model, self.strategy = model, strategy
        self.x0 = as_vector(x0, "x0", model.n).copy()
        self.duration = positive_scalar(duration, "duration")
        self.output_step = positive_scalar(opts.output_step, "output_step")
        self.disturbance = opts.disturbance or NoDisturbance(model.n)
        self.timeout = timeout
        self.convergence_radius = opts.convergence_radius
        self.reltol = opts.reltol
        self.bounds = strategy.plant_constraints.bounds() if opts.bounds is None else opts.bounds
        self.scenario = opts.scenario
        self.cancel = opts.cancel
        self.extra_settings = dict(opts.settings or {})
        Q, R = opts.Q, opts.R
        Qw = symmetric_psd(strategy.Q if Q is None else Q, "Q", model.n, definite=False)
        Rw = symmetric_psd(strategy.R if R is None else R, "R", model.m, definite=False)
        strategy.reset()
        self.ledger = Ledger()
        laws = strategy.local_laws()
        sensor = sensor if estimator is None else estimator.sensor
        self.plant = PlantNode(model.n, model.m, self.ledger, timeout=timeout,
                               local_laws={k: numeric_law(f) for k, f in laws.items()},
                               input_box=strategy.plant_constraints.input_box(),
                               sample_period=None if sensor is None else sensor.period,
                               standing_faults=() if strategy.covers_disturbance(
                                   self.disturbance) else ("disturbance",))
        self.error_bound = inform(strategy, sensor, estimator, self.disturbance,
                                  x_hat0=x_hat0, duration=self.duration)
        self.controller = ControllerNode(strategy, self.ledger, strict_start=opts.strict_start)
        self.link = link(self.controller, self.ledger)
        truth = ModelDrive(model, self.x0.copy(), Qw, Rw, self.output_step, self.disturbance,
                           laws, self.reltol, targets=strategy.target_schedule())
        self.drive: ModelDrive | ObservedDrive = truth
        if sensor is not None:
            prior = None if x_hat0 is None else as_vector(x_hat0, "x_hat0", model.n)
            self.drive = ObservedDrive(truth, sensor, estimator, self.ledger, m=model.m,
                                       x_hat0=prior)
        self.fallback_clock = FallbackClock()
        self.fallbacks = self.fallback_clock.starts
        """When the plant's schedule ran out before a newer packet came (a missed deadline)."""
        self.engine = _TimedPlantLoop(self.plant, self.drive, self.link, self.duration,
                                      self.fallback_clock)
        self.failures: list[dict[str, Any]] = []
        self.completed, self.interrupted = True, False

    def interrupted_by(self, exc: KeyboardInterrupt) -> None:
        """Ctrl-C or SIGTERM during the run: recorded, the trajectory so far kept (a stop of the
        whole job, :class:`apmpc.errors.StopRequested` or the run's cancellation requested, is
        raised on)."""
        if isinstance(exc, StopRequested) or (self.cancel is not None and self.cancel.requested):
            raise exc
        self.completed, self.interrupted = False, True
        self.failures.append({"t": self.engine.t,
                              "reason": "interrupted (Ctrl-C or SIGTERM: KeyboardInterrupt)",
                              "fallback": "run stopped; the trajectory up to t is kept"})

    def failed(self, exc: Exception) -> None:
        """An exception inside the loop: recorded, the trajectory so far kept.  A failed first
        decision is raised on (it is bad input: the run never started)."""
        if isinstance(exc, InitialDecisionFailed) or not self.controller.decisions:
            raise exc
        self.completed = False
        self.failures.append({"t": self.engine.t, "reason": f"{type(exc).__name__}: {exc}",
                              "fallback": "run stopped; the trajectory up to t is kept"})

    def result(self) -> Result:
        """Close the books and build the run's result."""
        model, strategy, plant, controller = self.model, self.strategy, self.plant, \
            self.controller
        self.drive.close(plant.last_u)
        failures = self.failures + self.link.drain()
        rec = self.drive.recorder
        targets = strategy.target_schedule()
        terminal = strategy.terminal if targets is None else None   # about the origin only
        reltol = self.reltol
        run_settings = {
            "x0": self.x0.tolist(), "duration": self.duration,
            "output_step": self.output_step, "convergence_radius": self.convergence_radius,
            "timeout": self.timeout, "disturbance": self.disturbance.describe(),
            "integrator": ("exact (matrix exponential)" if isinstance(model, LinearModel)
                           else {"method": "CVODES (casadi)", **(
                               NONLINEAR_TOLERANCES if reltol is None
                               else {"abstol": reltol / 10.0, "reltol": reltol})}),
            "strategy": strategy.settings(),
            **({} if targets is None else {"targets": targets}),
            "state_names": list(model.state_names), "input_names": list(model.input_names),
            "state_units": model.state_units, "input_units": model.input_units,
            **self.extra_settings,
        }
        estimation = None
        if isinstance(self.drive, ObservedDrive):
            run_settings.update(self.drive.settings())
            estimation = self.drive.metrics(self.error_bound)
        result = build_result(RunRecord(
            scenario=self.scenario or model.name, strategy=strategy.name, t=rec.t, x=rec.x,
            u=rec.u, cost=rec.cost, report_times=[r.t for r in plant.reports],
            duration=self.duration, radius=self.convergence_radius, bounds=self.bounds,
            decisions=[d.as_dict() for d in controller.decisions],
            solve_times=[s for d in controller.decisions for s in d.solve_times],
            ledger=self.ledger, failures=controller.failures + failures,
            terminal=terminal.as_dict() if terminal is not None else None,
            inside=terminal.contains if terminal is not None else None,
            constants=strategy.constants(), settings=run_settings, completed=self.completed,
            warnings=strategy.warnings, interrupted=self.interrupted,
            target=strategy.target_at, inside_at=strategy.in_terminal,
            soft=SoftRows.of(strategy.plant_constraints), estimation=estimation,
            estimates=None if estimation is None else self._estimates()))
        result.metrics["fallback_time"] = self.fallback_clock.time(self.engine.t)
        return result

    def _estimates(self) -> dict[str, Array]:
        """The estimate at every sensor sample (the result's ``estimation`` entry)."""
        assert isinstance(self.drive, ObservedDrive)
        log = self.drive.log
        n = self.model.n
        return {"t": np.asarray(log.t, float),
                "x_hat": np.asarray(log.x_hat, float).reshape(-1, n)}


