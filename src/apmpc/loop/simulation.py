"""The closed loop: plant node, channels and controller node wired together.

:func:`simulate` is a discrete-event simulation.  Between two events (a report, a packet
arrival, a plant-side check or sample, a breakpoint of the schedule or of the disturbance grid)
the input law and the disturbance are fixed, and the plant is propagated exactly (LTI) or with
CVODES (nonlinear) by :mod:`apmpc.propagation`.  Everything that happens at one instant
(a report, the controller's answer over a zero-delay channel, the plant applying it) is settled
before time moves on.
"""

from __future__ import annotations

import heapq
import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from .._json import dumps, sanitize, write_text_atomic
from .._validation import Array, as_vector, positive_scalar, symmetric_psd
from ..models import Disturbance, LinearModel, NoDisturbance, NonlinearModel
from .channel import Channel, default_timeout
from .controller_node import ControllerNode, InitialDecisionFailed
from .ledger import Ledger
from .metrics import compute_metrics
from .plant_node import PlantNode
from .propagation import NONLINEAR_TOLERANCES, Recorder, make_propagator
from .protocol import ControlPacket, StateReport
from .strategy import Strategy
from .wire import encode

_EPS = 1e-10


@dataclass
class Result:
    """Everything a run produced (DESIGN.md, "Run result").

    Attributes
    ----------
    metrics : dict
        transmissions, measurements, ocp_solves, convergence_time, terminal_entry_time, cost,
        max_constraint_violation, mean_interval, decision_time, solve_time.
    decisions : list of dict
        One per controller decision: t, x, interval, mode, certificate, ...
    t, x, u : ndarray
        The sampled trajectory (u[j] is applied from t[j] on).
    report_times : list of float
        Every instant the plant reported.
    ledger : Ledger
        Message, measurement and solve counts.
    failures : list of dict
        Decisions at which the strategy failed and what the loop did instead.
    warnings : list of str
        What the strategy reported once per run (a floor applied to its intervals, ...).
    interrupted : bool
        The run was stopped by Ctrl-C or SIGTERM (KeyboardInterrupt); ``completed`` is False.
    """

    scenario: str
    strategy: str
    metrics: dict[str, Any]
    decisions: list[dict[str, Any]]
    t: Array
    x: Array
    u: Array
    report_times: list[float]
    ledger: Ledger
    failures: list[dict[str, Any]]
    terminal: dict[str, Any] | None = None
    constants: dict[str, Any] = field(default_factory=dict)
    settings: dict[str, Any] = field(default_factory=dict)
    completed: bool = True
    warnings: list[str] = field(default_factory=list)
    interrupted: bool = False

    def to_dict(self) -> dict[str, Any]:
        return {
            "scenario": self.scenario,
            "strategy": self.strategy,
            "metrics": self.metrics,
            "decisions": self.decisions,
            "trajectory": {"t": self.t.tolist(), "x": self.x.tolist(), "u": self.u.tolist()},
            "report_times": self.report_times,
            "ledger": self.ledger.as_dict(),
            "terminal": self.terminal,
            "constants": self.constants,
            "failures": self.failures,
            "settings": self.settings,
            "completed": self.completed,
            "interrupted": self.interrupted,
            "warnings": self.warnings,
        }

    def to_json(self, path: str | None = None, *, indent: int | None = 1) -> str:
        """The result as JSON (written whole to ``path`` when given); non-finite numbers are
        written as null (docs/design.md, "JSON encoding")."""
        text = dumps(self.to_dict(), indent=indent)
        if path is not None:
            write_text_atomic(path, text)
        return text


def numeric_law(fn: Any) -> Callable[[Array], Array]:
    """A casadi Function x -> u as a numpy map."""
    return lambda x: np.asarray(fn(x), float).ravel()


def _check_arguments(model: Any, strategy: Any, disturbance: Any, uplink: Any, downlink: Any,
                     timeout: Any, convergence_radius: Any, reltol: Any, progress: Any) -> None:
    """simulate()'s arguments, checked before anything runs (InputError, key = the argument)."""
    from .._validation import in_interval
    from ..errors import InputError
    if not isinstance(model, LinearModel | NonlinearModel):
        raise InputError(f"expected a LinearModel or NonlinearModel, got "
                         f"{type(model).__name__}", key="model", source="argument")
    if not isinstance(strategy, Strategy):
        raise InputError(f"expected an apmpc Strategy, got {type(strategy).__name__}",
                         key="strategy", source="argument")
    own = getattr(strategy, "model", None)
    if own is not None and (own.n, own.m) != (model.n, model.m):
        raise InputError(f"the strategy controls a plant with n = {own.n}, m = {own.m}, but "
                         f"the model has n = {model.n}, m = {model.m}", key="strategy",
                         source="argument")
    cons = getattr(strategy, "constraints", None)
    if cons is not None and hasattr(cons, "check_dimensions"):
        cons.check_dimensions(model.n, model.m, key="strategy.constraints")
    if disturbance is not None and not isinstance(disturbance, Disturbance):
        raise InputError(f"expected an apmpc Disturbance, got {type(disturbance).__name__}",
                         key="disturbance", source="argument")
    if disturbance is not None and getattr(disturbance, "n", model.n) != model.n:
        raise InputError(f"acts on {disturbance.n} states, the model has {model.n}",
                         key="disturbance", source="argument")
    for name, ch in (("uplink", uplink), ("downlink", downlink)):
        if ch is not None and not isinstance(ch, Channel):
            raise InputError(f"expected an apmpc Channel, got {type(ch).__name__}", key=name,
                             source="argument")
    if timeout is not None:
        positive_scalar(timeout, "timeout")
    positive_scalar(convergence_radius, "convergence_radius")
    if reltol is not None:
        in_interval(reltol, "reltol", 1e-15, 1e-3)
    if progress is not None and not callable(progress):
        raise InputError("expected a callable progress(t, duration)", key="progress",
                         source="argument")


def simulate(model: LinearModel | NonlinearModel, strategy: Strategy, x0: ArrayLike,
             duration: float, *, disturbance: Disturbance | None = None,
             uplink: Channel | None = None, downlink: Channel | None = None,
             timeout: float | None = None, output_step: float = 0.01,
             convergence_radius: float = 1e-3, reltol: float | None = None,
             Q: ArrayLike | None = None,
             R: ArrayLike | None = None, bounds: dict[str, Any] | None = None,
             scenario: str = "", settings: dict[str, Any] | None = None,
             progress: Callable[[float, float], None] | None = None,
             strict_start: bool = False) -> Result:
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
    disturbance : Disturbance, optional
        Additive w(t) acting on the true plant (default none).
    uplink, downlink : Channel, optional
        Plant -> controller and controller -> plant channels (default ideal).
    timeout : float, optional
        Retransmission timeout of an unanswered report (default: the strategy's base interval,
        and at least twice the worst round trip, when a channel can lose or delay; never
        otherwise).
    output_step : float
        Step of the recorded output grid (event times are recorded too).
    convergence_radius : float
        ||x|| <= this counts as converged.
    reltol : float, optional
        Relative tolerance of the nonlinear plant's integrator (CVODES; absolute tolerance
        reltol / 10; default 1e-9).  Tighten it when a scheme's thresholds are finer than
        the plant's integration error (the Chapter 5 examples).
    Q, R : array_like, optional
        Weights of the recorded cost int x'Qx + u'Ru (default the strategy's).
    bounds : dict, optional
        ``u_min``, ``u_max``, ``x_min``, ``x_max`` for the constraint-violation metric (default
        the strategy's constraints).
    progress : callable, optional
        Called as ``progress(t, duration)`` while the run advances.
    strict_start : bool
        Raise :class:`apmpc.controller_node.InitialDecisionFailed` when the first decision
        fails for any reason (default: only when it is infeasible; other failures are
        recorded and the fallback applies, as at any later decision).

    Returns
    -------
    Result
        Metrics, decisions, trajectory, ledger and failures.  A run interrupted by an exception
        inside the loop still returns everything computed so far (``completed`` is False and
        the exception is listed in ``failures``).
    """
    _check_arguments(model, strategy, disturbance, uplink, downlink, timeout, convergence_radius,
                     reltol, progress)
    x = as_vector(x0, "x0", model.n).copy()
    duration = positive_scalar(duration, "duration")
    output_step = positive_scalar(output_step, "output_step")
    disturbance = disturbance or NoDisturbance(model.n)
    uplink = uplink or Channel()
    downlink = downlink or Channel()
    if timeout is None:
        lossy = not (uplink.is_ideal and downlink.is_ideal)
        timeout = default_timeout(uplink, downlink, strategy.base_interval) if lossy else math.inf
    Qw = symmetric_psd(strategy.Q if Q is None else Q, "Q", model.n, definite=False)
    Rw = symmetric_psd(strategy.R if R is None else R, "R", model.m, definite=False)
    if bounds is None:
        cons = getattr(strategy, "constraints", None)
        bounds = cons.bounds() if cons is not None else {}

    strategy.reset()
    ledger = Ledger()
    laws = strategy.local_laws()
    plant = PlantNode(model.n, model.m, ledger, timeout=timeout,
                      local_laws={k: numeric_law(f) for k, f in laws.items()})
    controller = ControllerNode(strategy, ledger, strict_start=strict_start)
    propagator = make_propagator(model, Qw, Rw, output_step, laws, reltol)
    rec = Recorder(model.n, model.m)
    queue: list[tuple[float, int, str, StateReport | ControlPacket]] = []
    order = 0

    def send_report(r: StateReport) -> None:
        nonlocal order
        ledger.reports_sent += 1
        ledger.bytes_up += len(encode(r))
        ta = uplink.transmit(r.t)
        if ta is None:
            ledger.reports_lost += 1
        else:
            heapq.heappush(queue, (ta, order, "report", r))
            order += 1

    def send_packet(p: ControlPacket, t_send: float) -> None:
        nonlocal order
        ledger.packets_sent += 1
        ledger.bytes_down += len(encode(p))
        ta = downlink.transmit(t_send)
        if ta is None:
            ledger.packets_lost += 1
        else:
            heapq.heappush(queue, (ta, order, "packet", p))
            order += 1

    def deliver(t_now: float, kind: str, msg: StateReport | ControlPacket, apply: bool) -> None:
        if kind == "report":
            ledger.reports_received += 1
            packet = controller.receive(msg, t_now)  # type: ignore[arg-type]
            if packet is not None:
                send_packet(packet, t_now)
        else:
            ledger.packets_received += 1
            if apply:
                plant.receive(msg, t_now)  # type: ignore[arg-type]

    def settle(t_now: float, x_now: Array) -> None:
        """Everything due at t_now, until nothing more happens at that instant."""
        for _ in range(100000):
            moved = False
            while queue and queue[0][0] <= t_now + _EPS:
                _, _, kind, msg = heapq.heappop(queue)
                deliver(t_now, kind, msg, apply=True)
                moved = True
            r = plant.act(t_now, x_now)
            if r is not None:
                send_report(r)
                moved = True
            if not moved:
                return
        raise RuntimeError(f"the loop does not settle at t = {t_now:g}")

    failures: list[dict[str, Any]] = []
    completed, interrupted = True, False
    t = 0.0
    law = None
    try:
        send_report(plant.initial_report(t, x))
        while True:
            settle(t, x)
            if t >= duration - _EPS:
                break
            law, t_law = plant.law(t)
            t_next = min(t_law, plant.next_action(), queue[0][0] if queue else math.inf,
                         duration)
            t_next = max(t_next, t)
            if t_next > t + _EPS:
                a = t
                for b in [*disturbance.breakpoints(t, t_next), t_next]:
                    x = propagator.advance(a, x, b, law, disturbance.value(a), rec)
                    a = b
                if not np.all(np.isfinite(x)):
                    raise FloatingPointError(f"the plant's state became non-finite at t = "
                                             f"{t_next:g}")
                plant.applied(law.value(t_next, x))
            t = t_next
            if progress is not None:
                progress(t, duration)
    except KeyboardInterrupt as exc:
        from ..errors import StopRequested, stop_requested
        if isinstance(exc, StopRequested) or stop_requested():  # stop the whole job
            raise
        completed, interrupted = False, True
        failures.append({"t": t, "reason": "interrupted (Ctrl-C or SIGTERM: KeyboardInterrupt)",
                         "fallback": "run stopped; the trajectory up to t is kept"})
    except Exception as exc:
        if isinstance(exc, InitialDecisionFailed) or not controller.decisions:
            raise
        completed = False
        failures.append({"t": t, "reason": f"{type(exc).__name__}: {exc}",
                         "fallback": "run stopped; the trajectory up to t is kept"})
    if np.all(np.isfinite(x)):
        u_end = law.value(t, x) if law is not None else plant.last_u
        rec.append(t, x, u_end)
    # deliver what is still in flight, so that sent = received + lost
    while queue:
        ta, _, kind, msg = heapq.heappop(queue)
        try:
            deliver(ta, kind, msg, apply=False)
        except Exception as exc:  # a failing late decision must not lose the run
            failures.append({"t": ta, "reason": f"{type(exc).__name__}: {exc}",
                             "fallback": "message in flight at the end dropped"})

    terminal = getattr(strategy, "terminal", None)
    run_settings = {
        "x0": as_vector(x0, "x0", model.n).tolist(), "duration": duration,
        "output_step": output_step, "convergence_radius": convergence_radius,
        "timeout": timeout, "uplink": uplink.describe(), "downlink": downlink.describe(),
        "disturbance": disturbance.describe(),
        "integrator": ("exact (matrix exponential)" if isinstance(model, LinearModel)
                       else {"method": "CVODES (casadi)", **(
                           NONLINEAR_TOLERANCES if reltol is None
                           else {"abstol": reltol / 10.0, "reltol": reltol})}),
        "strategy": strategy.settings(),
        "state_names": list(model.state_names), "input_names": list(model.input_names),
        **(settings or {}),
    }
    return build_result(
        scenario=scenario or model.name, strategy=strategy.name, t=rec.t, x=rec.x, u=rec.u,
        cost=rec.cost, report_times=[r.t for r in plant.reports], duration=duration,
        radius=convergence_radius, bounds=bounds,
        decisions=[d.as_dict() for d in controller.decisions],
        solve_times=[s for d in controller.decisions for s in d.solve_times], ledger=ledger,
        failures=controller.failures + failures,
        terminal=terminal.as_dict() if terminal is not None else None,
        inside=getattr(terminal, "contains", None),
        constants=strategy.constants(), settings=run_settings, completed=completed,
        warnings=strategy.warnings, interrupted=interrupted)


def build_result(*, scenario: str, strategy: str, t: Array, x: Array, u: Array, cost: float,
                 report_times: list[float], duration: float, radius: float,
                 bounds: dict[str, Any], decisions: list[dict[str, Any]],
                 solve_times: list[float], ledger: Ledger, failures: list[dict[str, Any]],
                 terminal: dict[str, Any] | None, inside: Callable[[Array], Array] | None,
                 constants: dict[str, Any], settings: dict[str, Any],
                 completed: bool, warnings: list[str] | None = None,
                 interrupted: bool = False) -> Result:
    """A :class:`Result` with its metrics, from what a run recorded (the simulator's loop, or
    the logs of a run over a real network, :func:`apmpc.net.log.summarize`)."""
    decision_times = [d["decision_time"] for d in decisions if d.get("failure") is None]
    metrics = compute_metrics(t=t, x=x, u=u, cost=cost, report_times=report_times,
                              duration=duration, radius=radius, bounds=bounds,
                              decision_times=decision_times, solve_times=solve_times,
                              ledger=ledger.as_dict(), inside_terminal=inside)
    return Result(
        scenario=scenario, strategy=strategy, metrics=sanitize(metrics),
        decisions=sanitize(decisions), t=t, x=x, u=u, report_times=list(report_times),
        ledger=ledger, failures=sanitize(failures), terminal=sanitize(terminal),
        constants=sanitize(constants), settings=sanitize(settings), completed=completed,
        warnings=list(warnings or []), interrupted=interrupted)
