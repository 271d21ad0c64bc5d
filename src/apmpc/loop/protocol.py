"""What crosses the network: StateReport (plant -> controller) and ControlPacket
(controller -> plant), with the schedules and next-report rules a packet can carry.

A packet carries only what a real packet could carry (docs/design.md):

* a **schedule** -- :class:`SampleAndHold` values with their hold times (Algorithms 3.x, 4.2), a
  :class:`GridTrajectory` of the input on a grid (Algorithms 5.x), or :class:`LocalFeedback`
  (dual mode: ``u = K x`` computed at the plant);
* a **next-report rule** -- :class:`ReportAt` (self-triggered), an event rule the plant
  evaluates itself at its check times (:class:`RelativeErrorRule`, eq. (2.3);
  :class:`PredictionErrorRule`, (5.24)-(5.25)), or :class:`NoReport` (the plant runs its local
  controller without communication);
* a **fallback** -- what the plant applies when the schedule runs out before a newer packet
  arrives (local feedback where the strategy has one, else hold the last input);
* a **certificate** -- the numbers that justify the decision (kept with the decision; see
  :mod:`apmpc.loop.wire` for what is encoded on the wire).

Every schedule, fallback and rule is a class that carries its own behaviour: it validates
itself (``problem``), writes and reads its wire body (``encode``, ``decode``, under its
``wire_tags``) and tells the plant node what it needs (:class:`NextReport`, :class:`EventRule`).
The classes are registered in :data:`SCHEDULES` (schedules and fallbacks share one tag space;
which tags may stand where follows from the bases :class:`Schedule` and :class:`Fallback`) and
:data:`NEXT_REPORTS`.  A new next-report rule is one subclass of :class:`NextReport` (or of
:class:`EventRule`, for a rule checked at the plant's check times) decorated with
``@NEXT_REPORTS.register``; the wire format, the plant node and :func:`packet_problem` need no
change.

The plant side turns a schedule into *input laws* over time intervals: :class:`Hold` (constant),
:class:`Ramp` (affine in time) and :class:`Feedback` (``u = K x`` continuously).  The input
laws, schedules and fallbacks are defined in :mod:`apmpc.loop.schedules` (and importable from
here); the next-report rules and the messages here.

**Setpoints.**  Every message is in plant coordinates: a strategy steering to a steady state
(x_s, u_s) builds its schedules with inputs u_s + v, its local feedback with the offsets x_ref =
x_s, u_ref = u_s, its event rules about x_s (:meth:`apmpc.loop.strategy.Strategy.steer_to`).
Every rule has ``capped(t_end)``: the rule that makes the plant report no later than the
absolute time t_end (how a setpoint change at t_end enters the loop).  An event
rule is capped by its ``deadline`` field: the plant node knows it only as the rule's
:meth:`NextReport.report_time`, so it reports ("scheduled") at the deadline unless the event
fired first, with no change to the node.
"""

from __future__ import annotations

import math
import struct
from abc import abstractmethod
from collections.abc import Collection
from dataclasses import dataclass, field, fields, replace
from typing import Any, ClassVar, Literal, Self

import numpy as np
from numpy.typing import ArrayLike

from .._validation import Array
from .codec import (
    Bodiless,
    DecodeError,
    Reader,
    Registry,
    Tagged,
    pack_floats,
    pack_optional_floats,
)
from .schedules import (
    SCHEDULES,
    Fallback,
    Feedback,
    GridTrajectory,
    Hold,
    HoldLast,
    InputLaw,
    InputPlan,
    LocalFeedback,
    OpenLoopSchedule,
    Ramp,
    SampleAndHold,
    Schedule,
    all_finite,
    feedback_value,
)

__all__ = [
    "NEXT_REPORTS",
    "SCHEDULES",
    "TIME_TOLERANCE",
    "ControlPacket",
    "EventRule",
    "Fallback",
    "Feedback",
    "GridTrajectory",
    "Hold",
    "HoldLast",
    "InputLaw",
    "InputPlan",
    "LocalFeedback",
    "NextReport",
    "NoReport",
    "OpenLoopSchedule",
    "PredictionErrorRule",
    "Ramp",
    "RelativeErrorRule",
    "ReportAt",
    "SampleAndHold",
    "Schedule",
    "StateReport",
    "feedback_value",
    "hold_packet",
    "packet_problem",
    "report_problem",
]

TIME_TOLERANCE = 1e-10
"""Times closer than this are the same instant (for the plant node and the rules' check
times)."""

# --------------------------------------------------------------------------------------------
# Next-report rules


class NextReport(Tagged):
    """When the plant must report again.  Encoded under a tag of :data:`NEXT_REPORTS`.

    A rule tells the plant node a report time (:meth:`report_time`), or check times at which the
    plant measures x and evaluates the rule (:meth:`first_check`; such rules are
    :class:`EventRule`), or neither (:class:`NoReport`).

    Attributes
    ----------
    expects_report : bool
        Whether the controller expects a report under this rule; if so, the plant also reports
        when the schedule runs out before the rule fired ("schedule-end").
    """

    expects_report: ClassVar[bool] = True

    def report_time(self, activated_at: float) -> float:
        """When the plant reports, for a packet activated at ``activated_at`` (inf: the rule
        sets no time)."""
        return math.inf

    def first_check(self, start: float, t: float) -> float:
        """The first check time of a packet whose schedule starts at ``start``, activated at
        ``t`` (inf: the rule has no check times)."""
        return math.inf

    def interval(self, t: float) -> float | None:
        """The self-triggered interval from the measurement time ``t`` (None: the rule sets
        none)."""
        return None

    @abstractmethod
    def capped(self, t_end: float) -> NextReport:
        """The rule that makes the plant report no later than the absolute time ``t_end``
        (and as this rule before)."""

    @abstractmethod
    def problem(self, n: int, m: int, laws: Collection[str] = ()) -> str | None:
        """Why a plant with n states and m inputs cannot evaluate this rule (None: it can)."""


NEXT_REPORTS: Registry[NextReport] = Registry("next-report rule", NextReport)
"""The next-report rules by wire tag: 1 :class:`ReportAt`, 2 :class:`NoReport`,
3, 5 and 7 :class:`RelativeErrorRule` (5: with an origin or a deadline; 7: with an absolute
term), 4 and 6 :class:`PredictionErrorRule` (6: with a deadline)."""


class EventRule(NextReport):
    """A rule the plant evaluates itself at its check times ``start + j * check_period``,
    j >= 1: the first check at which :meth:`violated` is true triggers the report ("event"); the
    others count as plant-side measurements.

    Attributes
    ----------
    check_period : float
        The time between two checks (> 0).
    deadline : float
        Absolute time at which the plant reports ("scheduled") if the rule has not fired
        before (inf: none); the plant node sees it as :meth:`report_time`.  A rule supports
        :meth:`capped` by declaring it as a dataclass field (the built-in rules do).
    """

    check_period: float
    deadline: float = math.inf

    def report_time(self, activated_at: float) -> float:
        """The deadline, or the activation time of a packet that arrived after it (inf: no
        deadline)."""
        return max(self.deadline, activated_at) if math.isfinite(self.deadline) else math.inf

    def first_check(self, start: float, t: float) -> float:
        """The first check time ``start + j * check_period`` (j >= 1) not before ``t``."""
        j = max(1, math.floor((t - start) / self.check_period + TIME_TOLERANCE) + 1)
        return start + j * self.check_period

    @abstractmethod
    def violated(self, t: float, start: float, x: Array) -> bool:
        """True if the plant must report at the check time ``t`` (schedule start ``start``,
        measured state ``x``)."""

    def capped(self, t_end: float) -> NextReport:
        """The same rule with the deadline min(deadline, t_end)."""
        if "deadline" not in {f.name for f in fields(self)}:   # type: ignore[arg-type]
            raise NotImplementedError(f"{type(self).__name__} has no deadline field")
        return replace(self, deadline=min(self.deadline, t_end))  # type: ignore[type-var]

    def problem(self, n: int, m: int, laws: Collection[str] = ()) -> str | None:
        if not (math.isfinite(self.check_period) and self.check_period > 0):
            return "bad check period"
        if not self.deadline > -math.inf:               # inf allowed; NaN and -inf not
            return "bad deadline"
        return None


@NEXT_REPORTS.register
@dataclass(frozen=True)
class ReportAt(NextReport):
    """Self-triggered: report x(t) at the absolute time ``t`` (eq. (2.4), Algorithms 3.x, 4.2)."""

    t: float

    wire_tags = (1,)

    def report_time(self, activated_at: float) -> float:
        """``t``, or the activation time of a packet that arrived after ``t``."""
        return max(self.t, activated_at)

    def interval(self, t: float) -> float:
        return self.t - t

    def capped(self, t_end: float) -> ReportAt:
        """Report at min(t, t_end)."""
        return self if self.t <= t_end else ReportAt(t_end)

    def problem(self, n: int, m: int, laws: Collection[str] = ()) -> str | None:
        return None if all_finite(self.t) else "non-finite report time"

    def encode(self) -> bytes:
        """t f64."""
        return struct.pack("<d", self.t)

    @classmethod
    def decode(cls, r: Reader, tag: int) -> Self:
        return cls(r.unpack("<d")[0])


@NEXT_REPORTS.register
@dataclass(frozen=True)
class NoReport(Bodiless, NextReport):
    """Do not report again (the plant runs its local controller with no communication)."""

    wire_tags = (2,)
    expects_report = False

    def capped(self, t_end: float) -> ReportAt:
        """Report at t_end."""
        return ReportAt(t_end)


@NEXT_REPORTS.register
@dataclass(frozen=True, eq=False)
class RelativeErrorRule(EventRule):
    """Event-triggered rule (2.3): report when ``||x(t) - x_ref|| > sigma ||x_ref - origin||
    + epsilon`` (origin None: 0, epsilon 0: the thesis's (2.3)).

    ``epsilon`` > 0 is the absolute term of a mixed rule (Donkers and Heemels, 2012; Borgers and
    Heemels, 2014): with measurement noise or an estimated state, (2.3) alone fires on the
    noise near the origin at every check; with the absolute term the loop is practically stable
    (it converges to a neighbourhood that grows with epsilon) and the events stay apart.

    The plant measures x at ``start + j * check_period`` (j >= 1) and reports at the first check
    that violates (2.3), or at ``start + max_interval``, whichever comes first; and at the
    ``deadline`` (absolute time) if it comes before both.  Around a steady state x_s, (2.3) in
    error coordinates, ||e(t) - e_k|| > sigma ||e_k||, is the rule with x_ref = x_k and
    origin = x_s.
    """

    x_ref: Array
    sigma: float
    check_period: float
    max_interval: float = math.inf
    kind: str = field(default="relative-error", init=False)
    origin: Array | None = None
    deadline: float = math.inf
    epsilon: float = 0.0

    _TAG = 3
    _TAG_EXTENDED = 5
    _TAG_ABSOLUTE = 7
    wire_tags = (_TAG, _TAG_EXTENDED, _TAG_ABSOLUTE)

    def __post_init__(self) -> None:
        object.__setattr__(self, "x_ref", np.asarray(self.x_ref, float))
        if self.origin is not None:
            object.__setattr__(self, "origin", np.asarray(self.origin, float))

    def violated(self, t: float, start: float, x: Array) -> bool:
        """True if the plant must report at this check time."""
        if t - start >= self.max_interval - 1e-12:
            return True
        radius = self.x_ref if self.origin is None else self.x_ref - self.origin
        return bool(np.linalg.norm(x - self.x_ref)
                    > self.sigma * np.linalg.norm(radius) + self.epsilon)

    def problem(self, n: int, m: int, laws: Collection[str] = ()) -> str | None:
        period = super().problem(n, m, laws)
        if period is not None:
            return period
        if np.shape(self.x_ref) != (n,) or (self.origin is not None
                                            and np.shape(self.origin) != (n,)):
            return "bad reference state"
        if not (math.isfinite(self.epsilon) and self.epsilon >= 0):
            return "bad absolute threshold"
        return None

    @property
    def wire_tag(self) -> int:
        """3 as in the thesis; 5 with an origin or a deadline; 7 with an absolute term."""
        if self.epsilon != 0:
            return self._TAG_ABSOLUTE
        extended = self.origin is not None or math.isfinite(self.deadline)
        return self._TAG_EXTENDED if extended else self._TAG

    def encode(self) -> bytes:
        """n u16, x_ref f64[n], sigma f64, check_period f64, max_interval f64; tags 5 and 7
        then the origin as size u16 (0: None) and f64[size], and the deadline f64; tag 7 then
        epsilon f64."""
        body = (struct.pack("<H", self.x_ref.size) + pack_floats(self.x_ref)
                + struct.pack("<ddd", self.sigma, self.check_period, self.max_interval))
        if self.wire_tag != self._TAG:
            body += pack_optional_floats(self.origin) + struct.pack("<d", self.deadline)
        if self.wire_tag == self._TAG_ABSOLUTE:
            body += struct.pack("<d", self.epsilon)
        return body

    @classmethod
    def decode(cls, r: Reader, tag: int) -> Self:
        (n,) = r.unpack("<H")
        x_ref = r.floats(n)
        sigma, check, max_interval = r.unpack("<ddd")
        if tag == cls._TAG:
            return cls(x_ref, sigma, check, max_interval)
        origin = r.optional_floats()
        (deadline,) = r.unpack("<d")
        if tag == cls._TAG_ABSOLUTE:
            (epsilon,) = r.unpack("<d")
            if epsilon == 0:
                raise DecodeError("a relative-error rule with a zero absolute term under tag 7")
            return cls(x_ref, sigma, check, max_interval, origin=origin, deadline=deadline,
                       epsilon=epsilon)
        if origin is None and not math.isfinite(deadline):
            raise DecodeError("an extended relative-error rule with neither origin nor deadline")
        return cls(x_ref, sigma, check, max_interval, origin=origin, deadline=deadline)


@NEXT_REPORTS.register
@dataclass(frozen=True, eq=False)
class PredictionErrorRule(EventRule):
    """Algorithm 5.1 (iii): intermittent checks of the feasibility conditions (5.24)-(5.25).

    The plant measures x at ``start + m * check_period`` (delta_k*), m = 1, 2, ..., and reports
    at the first check where ``||x - predicted[m - 1]||_W >= threshold`` (5.24 violated; W =
    P_f), or at check ``len(predicted)`` = floor(T_k* / delta_k*), the last m with
    m delta_k* <= T_k*, where (5.25), (m + 1) delta_k* <= T_k*, fails; and at the
    ``deadline`` (absolute time) if it comes first.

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
    deadline : float
        See :class:`EventRule` (inf: none).
    """

    check_period: float
    predicted: Array
    W: Array
    threshold: float
    kind: str = field(default="prediction-error", init=False)
    deadline: float = math.inf

    _TAG = 4
    _TAG_DEADLINE = 6
    wire_tags = (_TAG, _TAG_DEADLINE)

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

    def problem(self, n: int, m: int, laws: Collection[str] = ()) -> str | None:
        period = super().problem(n, m, laws)
        if period is not None:
            return period
        if np.shape(self.predicted)[1:] != (n,) or np.shape(self.W) != (n, n) \
                or not all_finite(self.predicted, self.W):
            return "bad prediction"
        return None

    @property
    def wire_tag(self) -> int:
        """4 as in the thesis; 6 with a deadline."""
        return self._TAG_DEADLINE if math.isfinite(self.deadline) else self._TAG

    def encode(self) -> bytes:
        """M u16, n u16, predicted f64[M n], W f64[n n], check_period f64, threshold f64; tag 6
        then the deadline f64."""
        M, n = self.predicted.shape
        body = (struct.pack("<HH", M, n) + pack_floats(self.predicted) + pack_floats(self.W)
                + struct.pack("<dd", self.check_period, self.threshold))
        if self.wire_tag == self._TAG_DEADLINE:
            body += struct.pack("<d", self.deadline)
        return body

    @classmethod
    def decode(cls, r: Reader, tag: int) -> Self:
        M, n = r.unpack("<HH")
        predicted = r.floats(M * n).reshape(M, n)
        W = r.floats(n * n).reshape(n, n)
        check, threshold = r.unpack("<dd")
        deadline = math.inf
        if tag == cls._TAG_DEADLINE:
            (deadline,) = r.unpack("<d")
            if not math.isfinite(deadline):
                raise DecodeError("bad deadline")
        return cls(check, predicted, W, threshold, deadline=deadline)


# --------------------------------------------------------------------------------------------
# Messages


@dataclass(frozen=True, eq=False)
class StateReport:
    """Plant -> controller: the state measured at time ``t``.

    ``reason`` says why the plant reported: "initial", "scheduled" (a ReportAt time), "event"
    (an event rule fired), "schedule-end" (the schedule ran out) or "retry" (no answer within
    the timeout).  ``faults`` are the faults the plant saw since its previous report
    (:data:`apmpc.loop.faults.PLANT_FAULTS`).
    """

    seq: int
    t: float
    x: Array
    reason: str = "scheduled"
    faults: frozenset[str] = frozenset()

    def __post_init__(self) -> None:
        object.__setattr__(self, "x", np.asarray(self.x, float))
        object.__setattr__(self, "faults", frozenset(self.faults))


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
        The numbers that justify the decision, by strategy (docs/design.md, "Certificates").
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
        return self.next_report.interval(self.t)

def hold_packet(t: float, u: ArrayLike, interval: float, *, fallback: Fallback | None = None,
                certificate: dict[str, Any] | None = None, mode: Literal["mpc", "local"] = "mpc"
                ) -> ControlPacket:
    """The packet of a self-triggered sample-and-hold decision: hold ``u`` for ``interval`` and
    report again at ``t + interval``."""
    u = np.atleast_1d(np.asarray(u, float))
    return ControlPacket(t=t, schedule=SampleAndHold(u[None, :], np.array([interval])),
                         next_report=ReportAt(t + interval), fallback=fallback or HoldLast(),
                         certificate=certificate or {}, mode=mode)


def packet_problem(packet: ControlPacket, n: int, m: int, laws: Collection[str] = ()
                   ) -> str | None:
    """Why a plant with n states, m inputs and the local controllers ``laws`` cannot apply
    ``packet`` (None: it can).  A plant must check this for packets from a network: an
    authenticated packet can still be inconsistent (a controller running another scenario, a
    strategy that returned NaN)."""
    if not all_finite(packet.t) or (packet.start is not None and not all_finite(packet.start)):
        return "non-finite time"
    for part in (packet.schedule, packet.fallback, packet.next_report):
        problem = part.problem(n, m, laws)
        if problem is not None:
            return problem
    return None


def report_problem(report: StateReport, n: int) -> str | None:
    """Why a controller of an n-state plant cannot use ``report`` (None: it can)."""
    if not all_finite(report.t):
        return "non-finite time"
    if np.shape(report.x) != (n,) or not all_finite(report.x):
        return f"expected {n} finite state components"
    return None
