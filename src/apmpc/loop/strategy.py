"""The controller-side strategy interface: ``decide(t, x) -> ControlPacket``.

:class:`Strategy` is the contract the loop reads; :class:`Problem` the ingredients every scheme
starts from, validated once; :class:`DelayMixin`, :class:`FloorMixin` and
:class:`CompositeMixin` the optional parts; :func:`options_of` the one validation path of the
settings dataclasses (:class:`~apmpc.loop.simulation.SimulationOptions`,
:class:`~apmpc.strategies.adaptive_samples.AdaptiveSamplesOptions`).
"""

from __future__ import annotations

import copy
import dataclasses
import math
import time
from abc import ABC, abstractmethod
from collections.abc import Sequence
from typing import Any, ClassVar, Self, TypeVar

import numpy as np
from numpy.typing import ArrayLike

from .._validation import Array, as_vector
from ..errors import InputError
from ..models import Disturbance, LinearModel, NonlinearModel
from ..models.constraints import Constraints
from ..numerics.targets import SteadyState
from ..numerics.terminal import TerminalIngredients
from .coordinates import ErrorCoordinates
from .metrics import active_index
from .protocol import ControlPacket, Fallback, HoldLast, LocalFeedback, ReportAt, SampleAndHold

_Options = TypeVar("_Options")


def options_of(kind: type[_Options], given: _Options | None, keywords: dict[str, Any],
               who: str) -> _Options:
    """A settings dataclass of ``kind`` (its fields validated when it is made, once):
    ``given`` (default: all defaults) with the fields named by ``keywords`` replaced, so that
    ``who(..., options=kind(...))`` and ``who(..., field=value)`` are one validation path.

    Raises
    ------
    TypeError
        A keyword that names no field (as for any Python function).
    InputError
        ``given`` is not a ``kind`` (key ``options``), or a field is bad.
    """
    names = {f.name for f in dataclasses.fields(kind)}  # type: ignore[arg-type]
    unknown = sorted(set(keywords) - names)
    if unknown:
        raise TypeError(f"{who}() got an unexpected keyword argument {unknown[0]!r}")
    if given is None:
        return kind(**keywords)
    if not isinstance(given, kind):
        raise InputError(f"expected apmpc.{kind.__name__}, got {type(given).__name__}",
                         key="options", source="argument")
    return dataclasses.replace(given, **keywords) if keywords else given  # type: ignore[type-var]


def checked_constraints(model: Any, constraints: Constraints | None) -> Constraints:
    """``constraints`` (or none: unconstrained) checked against the model's sizes, for a
    strategy's constructor (:meth:`Problem.build`, :meth:`Strategy.steer_to`).

    Raises
    ------
    InputError
        Not a :class:`~apmpc.models.constraints.Constraints`, or of other sizes (key
        ``constraints``).
    """
    c = Constraints(model.n, model.m) if constraints is None else constraints
    if not isinstance(c, Constraints):
        raise InputError(f"expected apmpc.Constraints, got {type(c).__name__}",
                         key="constraints")
    c.check_dimensions(model.n, model.m)
    return c


class SolveLog:
    """Wall times of the OCP solves made by a strategy since the last :meth:`drain`.

    Parameters
    ----------
    *parts : SolveLog
        Logs of other strategies this one delegates to (a wrapper's inner strategies):
        :meth:`drain` drains them too, so the controller node counts their solves.
    """

    def __init__(self, *parts: SolveLog) -> None:
        self._times: list[float] = []
        self._parts = parts

    def record(self, seconds: float) -> None:
        self._times.append(seconds)

    def timed(self) -> _Timer:
        """Context manager that records the time of the block it wraps."""
        return _Timer(self)

    def drain(self) -> list[float]:
        """The times recorded since the last drain (this log's, then its parts'), forgotten."""
        out, self._times = self._times, []
        for part in self._parts:
            out += part.drain()
        return out


class _Timer:
    def __init__(self, log: SolveLog):
        self.log = log

    def __enter__(self) -> _Timer:
        self.t0 = time.perf_counter()
        return self

    def __exit__(self, *exc: object) -> None:
        self.log.record(time.perf_counter() - self.t0)


@dataclasses.dataclass(frozen=True, eq=False)
class Problem:
    """The ingredients every scheme starts from, validated once (:meth:`build`): the model, the
    stage cost x'Qx + u'Ru, the constraints and, when given, the terminal ingredients
    (P_f, K, Phi).  A strategy adopts it in its constructor (:meth:`Strategy._adopt`), which
    sets :attr:`Strategy.model`, :attr:`~Strategy.Q`, :attr:`~Strategy.R`,
    :attr:`~Strategy.constraints` (and :attr:`~Strategy.terminal`); a scheme whose terminal
    ingredients default to its own construction computes them from these.

    Attributes
    ----------
    model : LinearModel or NonlinearModel
    Q, R : ndarray
        Symmetric, positive semi-definite or definite as the scheme asks.
    constraints : Constraints
        Checked against the model's sizes (none: unconstrained).
    terminal : TerminalIngredients or None
        The terminal ingredients given (None: the scheme's default).
    """

    model: LinearModel | NonlinearModel
    Q: Array
    R: Array
    constraints: Constraints
    terminal: TerminalIngredients | None = None

    @classmethod
    def build(cls, model: Any, Q: ArrayLike, R: ArrayLike,
              constraints: Constraints | None = None, terminal: TerminalIngredients | None = None,
              *, who: str, linear: str | None = None, Q_definite: bool = False,
              R_definite: bool = True) -> Problem:
        """The checked problem of a strategy.

        Parameters
        ----------
        model : LinearModel, NonlinearModel or python-control StateSpace
            The plant (:func:`apmpc.models.interop.as_model`, ``who`` naming the scheme).
        Q, R : array_like
            The stage-cost weights (scalars: multiples of I; vectors: diagonals).
        constraints : Constraints, optional
        terminal : TerminalIngredients, optional
        who : str
            The scheme, for the messages.
        linear : str, optional
            The message refusing a plant that is not a :class:`LinearModel` (None: any plant).
        Q_definite, R_definite : bool
            Whether Q and R must be positive definite.

        Raises
        ------
        InputError
            Keys ``model``, ``Q``, ``R``, ``constraints`` or ``terminal``.
        """
        from .._validation import instance, symmetric_psd
        from ..models.interop import as_model
        plant = as_model(model, who=who)
        if linear is not None and not isinstance(plant, LinearModel):
            raise InputError(linear, key="model")
        Q = symmetric_psd(Q, "Q", plant.n, definite=Q_definite)
        R = symmetric_psd(R, "R", plant.m, definite=R_definite)
        if terminal is not None:
            instance(terminal, "terminal", TerminalIngredients, "apmpc.TerminalIngredients")
        return cls(plant, Q, R, checked_constraints(plant, constraints), terminal)


class Strategy(ABC):
    """A controller-side scheme with one job: turn a reported state into a ControlPacket.

    This class is the whole contract between a strategy and the loop (the simulator, the
    network's plant and controller processes, the scenario layer): they read nothing else.

    A subclass implements one abstract method, :meth:`_decide` (:meth:`decide` validates the
    report, calls it, and keeps the last input it scheduled), and sets the attributes below in
    its constructor: the problem through :meth:`_adopt` of a :class:`Problem` (model, Q, R,
    constraints, terminal ingredients, validated once by :meth:`Problem.build`), then its own
    (``base_interval``, ...).  What the loop reads has defaults for regulation to the origin
    without a theorem of its own; a scheme overrides what its theory states
    (:meth:`settings`, :meth:`constants`, :meth:`disturbance_bound`, :meth:`calibrate`, ...).
    The optional mixins add what only some schemes have: :class:`DelayMixin` (delay
    compensation, tau_d), :class:`FloorMixin` (the floor of self-triggered intervals and its
    certificate record) and :class:`CompositeMixin` (a strategy made of inner strategies
    switched by time, setpoint tracking).  A strategy never sees the plant's state except
    through :meth:`decide`.

    **Sessions.**  A strategy is an immutable *problem* (its model, cost, constraints,
    terminal ingredients, matrices, factorisations and solver set-ups, all fixed when it is
    built: by the constructor, :meth:`steer_to`, :meth:`set_state_error`, :meth:`calibrate`)
    and a small *per-session state* (warm starts, the last decision, the decrease ledger, the
    solver workspaces).  :meth:`session` returns a strategy for a new plant session of the same
    scenario that shares the problem and starts its state afresh; a scheme that declares
    :attr:`shares_problem` lists its state in :meth:`_new_session_state`.

    **Target.**  Every scheme of the thesis regulates to the origin of its model.  A strategy
    built for the problem in the error coordinates e = x - x_s, v = u - u_s of a steady state
    (x_s, u_s) (``model.about(x_s, u_s)``, ``constraints.shifted(x_s, u_s)``) steers the plant
    to it after :meth:`steer_to`: :meth:`decide` then takes plant states and answers in plant
    coordinates, and :meth:`target_at`, :meth:`in_terminal` and :attr:`plant_constraints` state
    the target (the run's metrics are measured against them).  Regulation is the same code with
    x_s = 0, u_s = 0: ``_decide`` receives e = x - x_s and builds its packet with
    :attr:`coords` (:class:`~apmpc.loop.coordinates.ErrorCoordinates`: ``plant_input``,
    ``plant_state``, ``local_feedback``), so a decision with a
    setpoint does exactly the work of one without.

    Attributes
    ----------
    name : str
        The registered name (``[controller] strategy``).
    model : LinearModel or NonlinearModel
        The strategy's own model of the plant (n states, m inputs).
    Q, R : ndarray
        The stage cost x'Qx + u'Ru of the scheme (also the recorded cost of a run).
    constraints : Constraints
        The state and input constraints the scheme keeps, in its own (error) coordinates
        (:attr:`plant_constraints`: the same in plant coordinates, the constraint-violation
        metric of a run).
    base_interval : float
        The shortest interval the scheme uses, delta (the fallback's period, the retry
        timeout's default, the decision-rate guard's window).
    terminal : TerminalIngredients or None
        Terminal ingredients (P_f, K, Phi), when the scheme has them: the fallback u = K x and
        the terminal-entry metric.
    tau_d : float
        The delay bound the scheme compensates by forward prediction (Remarks 3.2 and 4.4);
        the plant waits at least 2 tau_d before repeating a report.
    min_interval : float
        Floor of a self-triggered interval t_{k+1} - t_k (see :meth:`apply_floor`).
    state_error : float
        Output feedback: how far (2-norm) a reported state may lie from the true one
        (:meth:`set_state_error`; 0 when the plant measures its state).
    estimate : dict or None
        Output feedback: what the strategy was told about the reported states (the estimator's
        kind and error bound; None: measured), recorded in every decision's certificate.
    target : SteadyState or None
        The steady state (x_s, u_s) the strategy steers the plant to (:meth:`steer_to`; None:
        the origin).
    tightened_constraints : Constraints or None
        Output feedback: the state set, shrunk by the estimation error bound, in which the
        scheme keeps its estimate so that the true state keeps X (in its own coordinates;
        None: the scheme does not tighten, Algorithm 3.1 does).
    """

    name: str = "strategy"
    model: LinearModel | NonlinearModel
    Q: Array
    R: Array
    constraints: Constraints
    base_interval: float
    terminal: TerminalIngredients | None = None
    tau_d: float = 0.0
    min_interval: float = 0.0
    state_error: float = 0.0
    estimate: dict[str, Any] | None = None
    target: SteadyState | None = None
    tightened_constraints: Constraints | None = None
    #: e = x - x_s, v = u - u_s as the decisions use them (the origin until :meth:`steer_to`)
    coords: ErrorCoordinates = ErrorCoordinates()
    #: Whether :meth:`session` is available: the scheme's :meth:`_new_session_state` re-creates
    #: every attribute a decision writes (the others are the shared problem).  A scheme
    #: without it is built anew for every session (:func:`apmpc.net.controller.fresh_strategy`).
    #: A subclass inherits it: one whose decisions write state of their own extends
    #: :meth:`_new_session_state` (or sets this False).
    shares_problem: ClassVar[bool] = False

    def __init__(self) -> None:
        self.solves = SolveLog()
        self._last_u: Array | None = None
        self._warnings: dict[str, str] = {}
        # the default fallback, built once per (fallback gain, base_interval)
        self._fallback: tuple[Array | None, float, Fallback] | None = None
        self._plant_constraints: Constraints | None = None
        self._target_record: dict[str, Any] | None = None

    def _adopt(self, problem: Problem) -> Problem:
        """Take the problem's model, cost, constraints (and terminal ingredients, when given)
        as this strategy's (the constructor's prologue)."""
        self.model, self.Q, self.R = problem.model, problem.Q, problem.R
        self.constraints = problem.constraints
        if problem.terminal is not None:
            self.terminal = problem.terminal
        return problem

    # ---- sessions ------------------------------------------------------------------------
    def session(self) -> Self:
        """A strategy for a new plant session of the same problem: a shallow copy of this one
        (the matrices, factorisations and set-ups are the same objects) with the per-session
        state of :meth:`_new_session_state` created afresh, as after :meth:`reset` of a new
        strategy.  It decides exactly as a strategy built anew would (the same packets for
        the same reports), whatever this one has decided before or decides meanwhile.

        Raises
        ------
        InputError
            When the scheme does not declare :attr:`shares_problem` (key ``strategy``): build
            a new strategy instead.
        """
        if not self.shares_problem:
            raise InputError(f"the {self.name} strategy does not share its problem between "
                             "sessions: build one strategy per session", key="strategy")
        new = copy.copy(self)
        new._new_session_state()
        return new

    def _new_session_state(self) -> None:
        """Give this copy (:meth:`session`) per-session state of its own, as the constructor
        left it: new objects, never shared ones reset.  A subclass that declares
        :attr:`shares_problem` extends it with every attribute its decisions write, calling
        ``super()._new_session_state()`` first."""
        self.solves = SolveLog()
        self._last_u = None
        self._warnings = {}

    @property
    def last_input(self) -> Array | None:
        """The input the plant holds at the end of the last schedule this strategy sent, in
        plant coordinates (the last sample of a sample-and-hold or grid schedule; unchanged by
        a local-feedback schedule; None before the first decision)."""
        return self._last_u

    def held_error_input(self) -> Array:
        """v = u - u_s of :attr:`last_input`, what the plant holds in error coordinates (zero
        before the first decision: the plant rests at u_s)."""
        if self._last_u is None:
            return np.zeros(self.model.m)
        return self.coords.error_input(self._last_u)

    # ---- the target (x_s, u_s) ---------------------------------------------------------------
    def steer_to(self, target: SteadyState, *, constraints: Constraints | None = None) -> Self:
        """Steer the plant to the steady state ``target`` = (x_s, u_s): this strategy must have
        been built for the problem in its error coordinates e = x - x_s, v = u - u_s (its
        :attr:`model`, :attr:`constraints` and terminal ingredients those of the shifted
        problem).  From now on :meth:`decide` takes plant states and answers in plant
        coordinates, and every certificate carries ``target = {x_s, u_s, y}``.

        Parameters
        ----------
        target : SteadyState
            (x_s, u_s) and the output y it was computed for.
        constraints : Constraints, optional
            The plant's own constraints, X and U (:attr:`plant_constraints`; default
            :attr:`constraints` moved back by the target, to within rounding).

        Raises
        ------
        InputError
            ``target`` is not a SteadyState of the strategy's sizes, or the strategy already
            steers to another steady state.
        """
        n, m = self.model.n, self.model.m
        if not isinstance(target, SteadyState) or target.x.shape != (n,) \
                or target.u.shape != (m,) or not np.all(np.isfinite(target.x)) \
                or not np.all(np.isfinite(target.u)):
            raise InputError(f"expected a finite SteadyState with {n} states and {m} inputs",
                             key="target")
        if self.target is not None and not (np.array_equal(self.target.x, target.x)
                                            and np.array_equal(self.target.u, target.u)):
            raise InputError(f"this strategy already steers to x_s = {self.target.x.tolist()}, "
                             f"u_s = {self.target.u.tolist()}: build one strategy per steady "
                             "state", key="target")
        if constraints is not None:
            constraints = checked_constraints(self.model, constraints)
        self.target, self.coords = target, ErrorCoordinates(target)
        self._target_record = {"x_s": target.x.tolist(), "u_s": target.u.tolist(),
                               "y": None if target.y is None else target.y.tolist()}
        self._fallback, self._plant_constraints = None, constraints
        return self

    def _take_over(self, held: Array | None) -> None:
        """Take over a plant that holds the input ``held`` (plant coordinates; None: unknown)
        from another strategy: what :meth:`held_error_input` predicts with at the first
        decision (a setpoint step, :class:`CompositeMixin`)."""
        self._last_u = None if held is None else np.asarray(held, float)

    @property
    def plant_constraints(self) -> Constraints:
        """:attr:`constraints` in plant coordinates: X and U themselves (X - x_s and U - u_s
        moved back by the target)."""
        if self.target is None:
            return self.constraints
        if self._plant_constraints is None:
            self._plant_constraints = self.constraints.shifted(-self.target.x, -self.target.u)
        return self._plant_constraints

    def reset(self) -> None:
        """Forget everything learnt in a previous run."""
        self.solves.drain()
        self._last_u = None
        self._warnings = {}

    def set_state_error(self, bound: float, estimate: dict[str, Any] | None = None) -> None:
        """Output feedback: the reported states are estimates within ``bound`` (2-norm) of the
        true ones (:meth:`apmpc.numerics.estimation.Estimator.error_bound`; 0 and None: the
        plant measures its state).  A scheme whose theory has a term for a measurement error
        takes it into its conditions (Algorithm 3.1: Remark 3.3's term; the Chapter 2 event
        rule: an absolute term); the others keep it as :attr:`state_error` only (their
        guarantees are then stated for the estimated state).  ``estimate`` describes the
        estimator (:attr:`estimate`)."""
        from .._validation import positive_scalar
        self.state_error = positive_scalar(bound, "state_error", allow_zero=True)
        self.estimate = None if estimate is None else dict(estimate)

    def warn_once(self, key: str, message: str) -> None:
        """Record a warning for the run result, once per ``key`` and run (for example: a floor
        applied to a self-triggered interval)."""
        self._warnings.setdefault(key, message)

    @property
    def warnings(self) -> list[str]:
        """The warnings recorded since the last :meth:`reset`, in order."""
        return list(self._warnings.values())

    def restart(self) -> None:
        """Start again from the initialisation within the same run (after a failure).  By
        default the same as :meth:`reset`; a strategy whose run-wide constants are fixed at
        t_0 (Chapter 5's T_0*) keeps them."""
        self.reset()

    def decide(self, t: float, x: ArrayLike) -> ControlPacket:
        """The packet answering the state ``x`` measured at ``t``.

        Raises
        ------
        InputError
            When ``t`` is not a finite number or ``x`` is not a finite state of the model's
            size (key ``t`` or ``x``); a strategy never answers a state it cannot read.
        """
        if isinstance(t, bool) or not isinstance(t, int | float) or not math.isfinite(t):
            raise InputError(f"expected a finite time, got {t!r}", key="t")
        n = self.model.n
        if type(x) is np.ndarray and x.dtype == np.float64 and x.shape == (n,) \
                and math.isfinite(x @ x):      # finite entries (x'x is NaN or inf otherwise)
            return self._decide_checked(float(t), x.copy())
        state = as_vector(x, "x", n)
        if not np.all(np.isfinite(state)):
            raise InputError(f"expected a finite state, got {state.tolist()}", key="x")
        return self._decide_checked(float(t), state)

    def _decide_checked(self, t: float, x: Array) -> ControlPacket:
        """:meth:`decide` for a (t, x) already checked: a finite float time and a finite float
        plant state of the model's size (a composite passing on what its own :meth:`decide`
        checked, :class:`CompositeMixin`).  ``_decide`` sees the error e = x - x_s."""
        packet = self._decide(t, self.coords.error_state(x))
        self._remember(packet)
        return self._with_target(packet)

    def _with_target(self, packet: ControlPacket) -> ControlPacket:
        """The packet, its certificate stating the target when there is one."""
        if self._target_record is not None:
            packet.certificate["target"] = self._target_record
        return packet

    def _remember(self, packet: ControlPacket) -> None:
        u = packet.schedule.last_input()
        if u is not None:
            self._last_u = np.asarray(u, float)

    @abstractmethod
    def _decide(self, t: float, x: Array) -> ControlPacket:
        """The strategy's decision at a validated time t and error state x = x(t) - x_s (the
        plant state itself about the origin): what :meth:`decide` returns, in plant
        coordinates (built with :attr:`coords`: ``plant_input``, ``plant_state``,
        ``local_feedback``)."""

    @property
    def fallback_gain(self) -> Array | None:
        """The gain K of the plant's fallback u = u_s + K (x - x_s) (:meth:`fallback`): the
        local controller of the terminal ingredients by default; None: the scheme has none."""
        return None if self.terminal is None else self.terminal.K

    def fallback(self) -> Fallback:
        """What the plant applies when a schedule runs out (a packet lost or late): the local
        law u = u_s + K (x - x_s) of :attr:`fallback_gain`, sampled every ``base_interval``
        and clipped by the plant to U (its ``input_box``), when there is one; else hold the
        input."""
        K = self.fallback_gain
        cached = self._fallback
        if cached is None or cached[0] is not K \
                or cached[1] != self.base_interval:       # one (immutable) object while they hold
            fallback = (self.coords.local_feedback(K, period=self.base_interval)
                        if K is not None else HoldLast())
            cached = self._fallback = (K, self.base_interval, fallback)
        return cached[2]

    def failure_packet(self, t: float, x: Array) -> ControlPacket:
        """The packet sent when :meth:`decide` failed at the plant state ``x``: the fallback
        for one base interval, then report again.  The strategy restarts from its
        initialisation at the next decision."""
        fb = self.fallback()
        interval = self.base_interval
        schedule: LocalFeedback | SampleAndHold
        if isinstance(fb, LocalFeedback):
            schedule = dataclasses.replace(fb, duration=interval)
        else:
            u = self.coords.plant_input(self.held_error_input())
            schedule = SampleAndHold(u[None, :], np.array([interval]))
        return self._with_target(ControlPacket(
            t=t, schedule=schedule, next_report=ReportAt(t + interval), fallback=fb,
            mode="local", certificate={"failure": True}))

    def target_at(self, t: float) -> Array | None:
        """The steady state x_s(t) the scheme steers the plant to at time ``t`` (None: the
        origin, the regulation problem of the thesis).  The run's convergence metrics are
        measured against it (:func:`apmpc.loop.metrics.compute_metrics`)."""
        return None if self.target is None else self.target.x

    def _target_entry(self, t: float) -> dict[str, Any]:
        """The record of :meth:`target_schedule` for a segment that starts at ``t`` with this
        strategy: ``t``, ``x_s``, ``u_s``, ``y`` and ``terminal`` ({P, level} of Phi around
        x_s, or None)."""
        target = self.target if self.target is not None else SteadyState(
            np.zeros(self.model.n), np.zeros(self.model.m))
        term = self.terminal
        return {"t": float(t), "x_s": target.x.tolist(), "u_s": target.u.tolist(),
                "y": None if target.y is None else target.y.tolist(),
                "terminal": None if term is None else {"P": term.P.tolist(),
                                                       "level": term.level}}

    def target_schedule(self) -> list[dict[str, Any]] | None:
        """The setpoints of a run as data, for a record that outlives the strategy (the plant's
        log over a real network, the run's settings): one :meth:`_target_entry` per segment,
        consistent with :meth:`target_at` and :meth:`in_terminal`.  None: the origin and
        :attr:`terminal`, the regulation problem."""
        return None if self.target is None else [self._target_entry(0.0)]

    def in_terminal(self, t: float, x: Array) -> bool | None:
        """Whether the plant state ``x`` at time ``t`` is in the terminal set Phi of the
        scheme's target, x - x_s in Phi of :attr:`terminal` (None: the scheme has no terminal
        set)."""
        if self.terminal is None:
            return None
        return bool(self.terminal.contains(self.coords.error_state(x)))

    def calibrate(self, x0: ArrayLike) -> float | None:
        """Fix the run-wide constants at the initial plant state ``x0`` (its error x0 - x_s
        once steered) before a run (Chapter 5's T_0*, which it returns); by default there are
        none (None).  The scenario layer calls it while building, before :meth:`steer_to`,
        with the error x0 - x_s of the scenario's x0."""
        return None

    def disturbance_bound(self, norm: str) -> float | None:
        """The largest disturbance bound ||w|| (in ``norm``: "2", "inf" or "P") for which the
        scheme's theory holds, or None when it states none (``[disturbance] bound = "auto"``)."""
        return None

    def covers_disturbance(self, disturbance: Disturbance) -> bool:
        """Whether the scheme's theorem accounts for ``disturbance`` acting on the plant: by
        default only no disturbance, or one within :meth:`disturbance_bound` in its own norm
        (a run with another one names the fault "disturbance" at every decision,
        :mod:`apmpc.loop.faults`)."""
        if disturbance.is_zero or disturbance.bound == 0:
            return True
        try:
            bound = self.disturbance_bound(disturbance.norm)
        except InputError:              # not known yet (Chapter 5's before T_0*): not covered
            return False
        return bound is not None and disturbance.bound <= bound * (1.0 + 1e-9)

    def settings(self) -> dict[str, Any]:
        """Every parameter of the strategy as resolved (for results)."""
        return {}

    def local_laws(self) -> dict[str, Any]:
        """Nonlinear local controllers the plant must have installed, by name (casadi
        Functions x -> u); empty for strategies whose local controller is u = K x."""
        return {}

    def infeasible_start_hint(self) -> tuple[str, str]:
        """(parameter, advice) reported when the first decision is infeasible (the scenario
        layer names the parameter's key in the file)."""
        advice = "try a longer horizon or a smaller initial state"
        if self.constraints.has_state_constraints and not self.constraints.soft_rows:
            advice += ", or make the state constraints soft"
        return "horizon", advice

    def constants(self) -> dict[str, Any]:
        """Derived constants the strategy uses (Lipschitz constants, bounds...)."""
        return {}


# ---- optional mixins ---------------------------------------------------------------------------
class DelayMixin(Strategy):
    """Optional: delay compensation by forward prediction (Remarks 3.2 and 4.4).  A scheme that
    compensates a delay bound tau_d takes it with :meth:`_take_delay` (validated once) and
    counts the whole base periods it spans with :meth:`delay_periods`; the prediction itself
    is :mod:`apmpc.strategies.delay`'s.  A scheme without it has tau_d = 0: the plant applies
    each packet when it arrives."""

    tau_d: float = 0.0

    def _take_delay(self, tau_d: float) -> float:
        """Set and return :attr:`tau_d`, a delay bound >= 0 (key ``tau_d``)."""
        from .._validation import positive_scalar
        self.tau_d = positive_scalar(tau_d, "tau_d", allow_zero=True)
        return self.tau_d

    def delay_periods(self, delta: float) -> int:
        """d = ceil(tau_d / delta), the whole periods delta a packet starts after its report."""
        return math.ceil(self.tau_d / delta - 1e-9)


class FloorMixin(Strategy):
    """Optional: a floor on self-triggered intervals, :attr:`min_interval`, and the
    certificate's ``floor`` record of a decision it lengthened (Chapter 2's self-triggered
    feedback, Algorithms 4.2 and 5.2)."""

    def apply_floor(self, t: float, requested: float) -> tuple[float, dict[str, float] | None]:
        """A self-triggered interval after the floor :attr:`min_interval`: the interval to use,
        and the certificate's ``floor`` record {requested, applied} when the floor lengthened
        it (warned about once per run)."""
        if requested >= self.min_interval:
            return requested, None
        self.warn_once("floor", f"the self-triggered condition admitted only {requested:.3g} s "
                       f"at t = {t:g}; the floor min_interval = {self.min_interval:g} s was "
                       "applied (every floored decision is marked in its certificate)")
        return self.min_interval, {"requested": requested, "applied": self.min_interval}


class CompositeMixin(Strategy):
    """Optional: a strategy composed of parts, inner strategies of which one is active at a
    time: part i from its start t_i until t_{i+1} (setpoint tracking,
    :class:`apmpc.strategies.tracking.Tracking`).  The composite answers the contract once for
    every such scheme, from its parts, instead of each wrapper forwarding it:

    * a report goes to the part active at its time, reset when the run has just moved into it
      (taking over the input the plant holds, its warnings kept); its packets and failure
      packets report by the next part's start at the latest (``capped(t_{i+1})``);
    * the fallback, :attr:`last_input`, the target and the terminal set are the active part's;
      the target schedule is every part's :meth:`~Strategy._target_entry`;
    * :meth:`reset`, :meth:`restart`, :meth:`set_state_error`, the warnings and the solve log
      cover every part; the local laws and the disturbance bound combine theirs; the
      calibration and the infeasible-start hint are the first part's.

    A subclass calls :meth:`_compose` in its constructor, after its own checks, and keeps its
    own :meth:`settings` and :meth:`constants` (how it records its parts).
    """

    inner: list[Strategy]

    def _compose(self, starts: Sequence[float], parts: Sequence[Strategy]) -> None:
        """Part ``parts[i]`` from ``starts[i]`` (increasing, the first 0; one strategy may be
        the part of several starts).  The name is the parts' distinct names joined by "+";
        the base interval and the floor are the parts' smallest, tau_d their largest.

        Raises
        ------
        InputError
            Two parts install different local controllers under one name (key
            ``segments``).
        """
        self._starts = list(starts)
        self._ends: list[float | None] = [*self._starts[1:], None]  # report by the next start
        self._parts = list(parts)
        self.inner = list({id(part): part for part in self._parts}.values())
        self.base_interval = min(s.base_interval for s in self.inner)
        self.tau_d = max(s.tau_d for s in self.inner)
        self.min_interval = min(s.min_interval for s in self.inner)
        self.name = "+".join(dict.fromkeys(s.name for s in self.inner))
        self.solves = SolveLog(*(s.solves for s in self.inner))
        self._laws: dict[str, Any] = {}
        for inner in self.inner:
            for name, law in inner.local_laws().items():
                if self._laws.setdefault(name, law) is not law:
                    raise InputError(f"two segments install different local controllers "
                                     f"named {name!r} at the plant", key="segments")
        self._active: int | None = None

    # ---- the active part -----------------------------------------------------------------
    def part_index(self, t: float) -> int:
        """The index of the part active at ``t`` (the last one started by t, to within
        :data:`~apmpc.loop.protocol.TIME_TOLERANCE`)."""
        return active_index(self._starts, t)

    def _current(self) -> Strategy:
        return self._parts[self._active or 0]

    def _enter(self, i: int) -> Strategy:
        """Part i, reset when the run has just moved into it."""
        part = self._parts[i]
        if self._active is not None and i != self._active:
            for message in part.warnings:          # kept across the reset
                self.warn_once(message, message)
            held = self._parts[self._active].last_input
            part.reset()
            part._take_over(held)                    # the plant still holds the last input
        self._active = i
        return part

    def _capped(self, i: int, packet: ControlPacket) -> ControlPacket:
        """A packet of part i reporting by the next part's start at the latest."""
        end = self._ends[i]
        if end is None:
            return packet
        rule = packet.next_report.capped(end)
        return packet if rule is packet.next_report else \
            dataclasses.replace(packet, next_report=rule)

    def _decide(self, t: float, x: Array) -> ControlPacket:
        i = self.part_index(t)
        return self._capped(i, self._enter(i)._decide_checked(t, x))

    def _decide_checked(self, t: float, x: Array) -> ControlPacket:
        """The checked report passed on to the active part, which subtracts its x_s,
        remembers its input and adds its target to the certificate (the composite has no
        target and remembers nothing of its own: :attr:`last_input` is the part's)."""
        return self._decide(t, x)

    def failure_packet(self, t: float, x: Array) -> ControlPacket:
        """The failure packet of the part active at ``t`` (reporting by the next part's
        start)."""
        i = self.part_index(t)
        return self._capped(i, self._parts[i].failure_packet(t, x))

    def fallback(self) -> Fallback:
        """The active part's fallback (in plant coordinates)."""
        return self._current().fallback()

    @property
    def last_input(self) -> Array | None:
        """The last input of the active part (plant coordinates)."""
        return self._current().last_input

    def steer_to(self, target: SteadyState, *, constraints: Constraints | None = None) -> Self:
        """Refused: the parts are steered to their own steady states."""
        raise InputError(f"a {type(self).__name__} run steers each segment's strategy to its "
                         "steady state: give the setpoints as segments", key="target")

    def target_at(self, t: float) -> Array | None:
        """x_s of the part active at ``t``."""
        return self._parts[self.part_index(t)].target_at(t)

    def target_schedule(self) -> list[dict[str, Any]]:
        """Every part's :meth:`~Strategy._target_entry` from its start: x_s, u_s, y and the
        terminal set around x_s (its Phi)."""
        return [part._target_entry(t) for t, part in zip(self._starts, self._parts, strict=True)]

    def in_terminal(self, t: float, x: Array) -> bool | None:
        """Whether x is in the active part's terminal set around its x_s (None when it has
        none)."""
        return self._parts[self.part_index(t)].in_terminal(t, x)

    # ---- every part ----------------------------------------------------------------------
    def reset(self) -> None:
        super().reset()
        for inner in self.inner:
            inner.reset()
        self._active = None

    def restart(self) -> None:
        """Every part restarts (the active one from the current error)."""
        for inner in self.inner:
            inner.restart()
        self._active = None

    @property
    def warnings(self) -> list[str]:
        """The composite's and every part's warnings, once each, in order."""
        return list(dict.fromkeys([*super().warnings,
                                   *(w for inner in self.inner for w in inner.warnings)]))

    def set_state_error(self, bound: float, estimate: dict[str, Any] | None = None) -> None:
        """Every part takes the estimation error bound."""
        super().set_state_error(bound, estimate)
        for inner in self.inner:
            inner.set_state_error(bound, estimate)

    def local_laws(self) -> dict[str, Any]:
        """The parts' local controllers (one implementation per name)."""
        return dict(self._laws)

    def disturbance_bound(self, norm: str) -> float | None:
        """The smallest of the parts' bounds (None when a part states none)."""
        bounds = [inner.disturbance_bound(norm) for inner in self.inner]
        known = [b for b in bounds if b is not None]
        return min(known) if len(known) == len(bounds) else None

    def calibrate(self, x0: ArrayLike) -> float | None:
        """The first part's calibration at x0 (its error x0 - x_s)."""
        return self._parts[0].calibrate(as_vector(x0, "x0", self.model.n))

    def infeasible_start_hint(self) -> tuple[str, str]:
        return self._parts[0].infeasible_start_hint()
