"""What crosses the network: StateReport (plant -> controller) and ControlPacket
(controller -> plant), with the schedules and next-report rules a packet can carry.

A packet carries only what a real packet could carry (DESIGN.md):

* a **schedule** -- :class:`SampleAndHold` values with their hold times (Algorithms 3.x, 4.2), a
  :class:`GridTrajectory` of the input on a grid (Algorithms 5.x), or :class:`LocalFeedback`
  (dual mode: ``u = K x`` computed at the plant);
* a **next-report rule** -- :class:`ReportAt` (self-triggered), an event rule the plant
  evaluates itself at its check times (:class:`RelativeErrorRule`, eq. (2.3)), or
  :class:`NoReport` (the plant runs its local controller without communication);
* a **fallback** -- what the plant applies when the schedule runs out before a newer packet
  arrives (local feedback where the strategy has one, else hold the last input);
* a **certificate** -- the numbers that justify the decision (kept with the decision; see
  :mod:`apmpc.wire` for what is encoded on the wire).

The plant side turns a schedule into *input laws* over time intervals: :class:`Hold` (constant),
:class:`Ramp` (affine in time) and :class:`Feedback` (``u = K x`` continuously).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Collection
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from numpy.typing import ArrayLike

from .._validation import Array

# --------------------------------------------------------------------------------------------
# Input laws: what the plant's actuator does on an interval on which nothing else changes.


@dataclass(frozen=True, eq=False)
class Hold:
    """u(t) = u (zero-order hold)."""

    u: Array

    def value(self, t: float, x: Array) -> Array:
        return self.u


@dataclass(frozen=True, eq=False)
class Ramp:
    """u(t) = u0 + slope (t - t0): first-order hold between two grid values."""

    t0: float
    u0: Array
    slope: Array

    def value(self, t: float, x: Array) -> Array:
        return self.u0 + self.slope * (t - self.t0)


@dataclass(frozen=True, eq=False)
class Feedback:
    """u(t) = K x(t), or u(t) = kappa(x(t)) for a plant-side controller ``name`` with the
    numeric map ``fn``, evaluated continuously at the plant (Remark 4.1, second option)."""

    K: Array | None
    fn: Callable[[Array], Array] | None = None
    name: str | None = None

    def value(self, t: float, x: Array) -> Array:
        return self.fn(x) if self.fn is not None else self.K @ x  # type: ignore[operator]


InputLaw = Hold | Ramp | Feedback

# --------------------------------------------------------------------------------------------
# Schedules


@dataclass(frozen=True, eq=False)
class SampleAndHold:
    """Input samples ``values[j]`` held for ``durations[j]``, one after the other (eq. (4.34)).

    Parameters
    ----------
    values : array_like, shape (N, m)
        The samples u*(t_k), u*(t_k + delta_1), ...
    durations : array_like, shape (N,)
        Their hold times delta_1, ..., delta_N (> 0).
    """

    values: Array
    durations: Array

    def __post_init__(self) -> None:
        object.__setattr__(self, "values", np.atleast_2d(np.asarray(self.values, float)))
        object.__setattr__(self, "durations", np.atleast_1d(np.asarray(self.durations, float)))

    @property
    def length(self) -> float:
        """Total time the schedule covers."""
        return float(np.sum(self.durations))

    def pieces(self, start: float) -> list[tuple[float, float, InputLaw]]:
        """[(t_a, t_b, law)] covering [start, start + length]."""
        out = []
        t = start
        for u, d in zip(self.values, self.durations, strict=True):
            out.append((t, t + float(d), Hold(u)))
            t += float(d)
        return out

    def last_input(self) -> Array:
        """The input held at the end of the schedule."""
        return self.values[-1]


@dataclass(frozen=True, eq=False)
class GridTrajectory:
    """An input trajectory on a grid: u(start + times[j]) = values[j], linear or held between.

    Parameters
    ----------
    times : array_like, shape (K + 1,)
        Grid times relative to the schedule's start (increasing, times[0] = 0).
    values : array_like, shape (K + 1, m)
        Input values at the grid times.
    interpolation : {"linear", "hold"}
        First-order hold (the piecewise-linear input of Problem 4.1) or zero-order hold.
    """

    times: Array
    values: Array
    interpolation: Literal["linear", "hold"] = "linear"

    def __post_init__(self) -> None:
        object.__setattr__(self, "times", np.asarray(self.times, float).ravel())
        object.__setattr__(self, "values", np.atleast_2d(np.asarray(self.values, float)))

    @property
    def length(self) -> float:
        return float(self.times[-1])

    def pieces(self, start: float) -> list[tuple[float, float, InputLaw]]:
        out: list[tuple[float, float, InputLaw]] = []
        for j in range(self.times.size - 1):
            ta, tb = start + self.times[j], start + self.times[j + 1]
            if tb <= ta:
                continue
            if self.interpolation == "hold":
                out.append((ta, tb, Hold(self.values[j])))
            else:
                slope = (self.values[j + 1] - self.values[j]) / (tb - ta)
                out.append((ta, tb, Ramp(ta, self.values[j], slope)))
        return out

    def last_input(self) -> Array:
        """The input held at the end of the schedule."""
        return self.values[-1]


@dataclass(frozen=True, eq=False)
class LocalFeedback:
    """The local controller kappa(x) = K x run at the plant (dual mode, Remark 4.1).

    Parameters
    ----------
    K : array_like, shape (m, n), or None
        The local gain (None when ``law`` names a nonlinear local controller).
    period : float or None
        Sample-and-hold period delta_l of the plant-side controller (each sample is a plant-side
        measurement, no communication); None applies ``u = K x`` continuously.
    duration : float
        How long the schedule lasts (inf: until a newer packet arrives).
    law : str, optional
        Name of a nonlinear local controller kappa installed at the plant (the packet carries
        the name, the plant its implementation), used instead of K.
    """

    K: Array | None
    period: float | None = None
    duration: float = math.inf
    law: str | None = None

    def __post_init__(self) -> None:
        if self.K is None and self.law is None:
            raise ValueError("a local feedback needs a gain K or a named law")
        if self.K is not None:
            object.__setattr__(self, "K", np.atleast_2d(np.asarray(self.K, float)))

    @property
    def length(self) -> float:
        return self.duration

    def last_input(self) -> None:
        """None: the input at the end depends on the state (computed at the plant)."""
        return None


@dataclass(frozen=True)
class HoldLast:
    """Fallback: keep applying the last input the plant applied."""


Schedule = SampleAndHold | GridTrajectory | LocalFeedback
Fallback = LocalFeedback | HoldLast

# --------------------------------------------------------------------------------------------
# Next-report rules


@dataclass(frozen=True)
class ReportAt:
    """Self-triggered: report x(t) at the absolute time ``t`` (eq. (2.4), Algorithms 3.x, 4.2)."""

    t: float


@dataclass(frozen=True)
class NoReport:
    """Do not report again (the plant runs its local controller with no communication)."""


@dataclass(frozen=True, eq=False)
class RelativeErrorRule:
    """Event-triggered rule (2.3): report when ``||x(t) - x_ref|| > sigma ||x_ref||``.

    The plant measures x at ``start + j * check_period`` (j >= 1) and reports at the first check
    that violates (2.3), or at ``start + max_interval``, whichever comes first.
    """

    x_ref: Array
    sigma: float
    check_period: float
    max_interval: float = math.inf
    kind: str = field(default="relative-error", init=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "x_ref", np.asarray(self.x_ref, float))

    def violated(self, t: float, start: float, x: Array) -> bool:
        """True if the plant must report at this check time."""
        if t - start >= self.max_interval - 1e-12:
            return True
        return bool(np.linalg.norm(x - self.x_ref) > self.sigma * np.linalg.norm(self.x_ref))


@dataclass(frozen=True, eq=False)
class PredictionErrorRule:
    """Algorithm 5.1 (iii): intermittent checks of the feasibility conditions (5.24)-(5.25).

    The plant measures x at ``start + m * check_period`` (delta_k*), m = 1, 2, ..., and reports
    at the first check where ``||x - predicted[m - 1]||_W >= threshold`` (5.24 violated; W =
    P_f), or at check ``len(predicted)`` = floor(T_k* / delta_k*), the last m with
    m delta_k* <= T_k*, where (5.25), (m + 1) delta_k* <= T_k*, fails.

    Attributes
    ----------
    check_period : float
        delta_k* = gamma Delta_k^min.
    predicted : ndarray, shape (M, n)
        The optimal prediction x^*(t_k + m delta_k*), m = 1..M.
    W : ndarray, shape (n, n)
        The weight of the norm (P_f).
    threshold : float
        The right-hand side of (5.24).
    """

    check_period: float
    predicted: Array
    W: Array
    threshold: float
    kind: str = field(default="prediction-error", init=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "predicted", np.atleast_2d(np.asarray(self.predicted, float)))
        object.__setattr__(self, "W", np.asarray(self.W, float))

    @property
    def max_interval(self) -> float:
        return self.check_period * len(self.predicted)

    def violated(self, t: float, start: float, x: Array) -> bool:
        """True if the plant must report at this check time."""
        m = round((t - start) / self.check_period)
        if m >= len(self.predicted) or m < 1:
            return True
        e = np.asarray(x, float) - self.predicted[m - 1]
        return bool(math.sqrt(max(float(e @ self.W @ e), 0.0)) >= self.threshold)


EventRule = RelativeErrorRule | PredictionErrorRule
NextReport = ReportAt | NoReport | EventRule

# --------------------------------------------------------------------------------------------
# Messages


@dataclass(frozen=True, eq=False)
class StateReport:
    """Plant -> controller: the state measured at time ``t``.

    ``reason`` says why the plant reported: "initial", "scheduled" (a ReportAt time), "event"
    (an event rule fired), "schedule-end" (the schedule ran out) or "retry" (no answer within
    the timeout).
    """

    seq: int
    t: float
    x: Array
    reason: str = "scheduled"

    def __post_init__(self) -> None:
        object.__setattr__(self, "x", np.asarray(self.x, float))


@dataclass(frozen=True, eq=False)
class ControlPacket:
    """Controller -> plant: a schedule, when to report next, a fallback and a certificate.

    Parameters
    ----------
    t : float
        Time of the measurement this decision answers (t_k).
    schedule : Schedule
        What to apply from ``start`` on.
    next_report : NextReport
        When the plant must report again.
    fallback : Fallback
        What to apply when the schedule runs out before a newer packet arrives.
    start : float, optional
        When the schedule starts (default ``t``; later when the controller compensates a known
        delay by forward prediction, Remarks 3.2 and 4.4).
    mode : {"mpc", "local"}
        Whether the packet comes from the OCP or from the local controller (dual mode).
    certificate : dict
        The numbers that justify the decision, by strategy (DESIGN.md).
    reply_to : int
        Sequence number of the report this packet answers.
    seq : int
        The packet's own sequence number (set by the controller node).
    """

    t: float
    schedule: Schedule
    next_report: NextReport
    fallback: Fallback = field(default_factory=HoldLast)
    start: float | None = None
    mode: Literal["mpc", "local"] = "mpc"
    certificate: dict[str, Any] = field(default_factory=dict)
    reply_to: int = -1
    seq: int = -1

    @property
    def schedule_start(self) -> float:
        return self.t if self.start is None else self.start

    @property
    def schedule_end(self) -> float:
        return self.schedule_start + self.schedule.length

    def interval(self) -> float | None:
        """The self-triggered interval t_{k+1} - t_k, or None for an event rule."""
        if isinstance(self.next_report, ReportAt):
            return self.next_report.t - self.t
        return None


def hold_packet(t: float, u: ArrayLike, interval: float, *, fallback: Fallback | None = None,
                certificate: dict[str, Any] | None = None, mode: Literal["mpc", "local"] = "mpc"
                ) -> ControlPacket:
    """The packet of a self-triggered sample-and-hold decision: hold ``u`` for ``interval`` and
    report again at ``t + interval``."""
    u = np.atleast_1d(np.asarray(u, float))
    return ControlPacket(t=t, schedule=SampleAndHold(u[None, :], [interval]),
                         next_report=ReportAt(t + interval), fallback=fallback or HoldLast(),
                         certificate=certificate or {}, mode=mode)


def _finite(*values: Any) -> bool:
    return all(bool(np.all(np.isfinite(np.asarray(v, float)))) for v in values)


def packet_problem(packet: ControlPacket, n: int, m: int, laws: Collection[str] = ()
                   ) -> str | None:
    """Why a plant with n states, m inputs and the local controllers ``laws`` cannot apply
    ``packet`` (None: it can).  A plant must check this for packets from a network: an
    authenticated packet can still be inconsistent (a controller running another scenario, a
    strategy that returned NaN)."""
    if not _finite(packet.t) or (packet.start is not None and not _finite(packet.start)):
        return "non-finite time"
    for s in (packet.schedule, packet.fallback):
        if isinstance(s, SampleAndHold):
            k = s.durations.size
            if k == 0 or s.values.shape != (k, m) or not _finite(s.values, s.durations) \
                    or np.any(s.durations <= 0):
                return "bad sample-and-hold schedule"
        elif isinstance(s, GridTrajectory):
            k = s.times.size
            if k < 2 or s.values.shape != (k, m) or not _finite(s.times, s.values) \
                    or s.times[0] != 0 or np.any(np.diff(s.times) < 0):
                return "bad grid trajectory"
        elif isinstance(s, LocalFeedback):
            if s.law is not None and s.law not in laws:
                return f"no local controller named {s.law!r}"
            if s.law is None and (s.K is None or s.K.shape != (m, n) or not _finite(s.K)):
                return "bad local gain"
            if s.period is not None and not (math.isfinite(s.period) and s.period > 0):
                return "bad local period"
            if not s.duration > 0:                       # inf allowed; NaN and <= 0 not
                return "bad local duration"
    r = packet.next_report
    if isinstance(r, ReportAt) and not _finite(r.t):
        return "non-finite report time"
    if isinstance(r, RelativeErrorRule | PredictionErrorRule):
        if not (math.isfinite(r.check_period) and r.check_period > 0):
            return "bad check period"
        if isinstance(r, RelativeErrorRule) and np.shape(r.x_ref) != (n,):
            return "bad reference state"
        if isinstance(r, PredictionErrorRule) and (np.shape(r.predicted)[1:] != (n,)
                                                   or np.shape(r.W) != (n, n)
                                                   or not _finite(r.predicted, r.W)):
            return "bad prediction"
    return None


def report_problem(report: StateReport, n: int) -> str | None:
    """Why a controller of an n-state plant cannot use ``report`` (None: it can)."""
    if not _finite(report.t):
        return "non-finite time"
    if np.shape(report.x) != (n,) or not _finite(report.x):
        return f"expected {n} finite state components"
    return None
