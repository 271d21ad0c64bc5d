"""The plant node: applies the schedules it receives and decides itself when to report.

It knows the packets it received, its own measurements and nothing else.  Its rules:

* A packet is applied from its start time (``packet.start``, default the measurement time it
  answers).  One that arrives after its start is applied from its arrival; one that arrives
  before waits.  A packet that answers an older report than the packet being applied is
  dropped as stale.
* The plant reports when the packet's next-report rule says so: at a time (self-triggered,
  ``rule.report_time``), or at the first of its own check times (``rule.first_check``, then
  every ``rule.check_period``) at which the event rule fires (``rule.violated``;
  event-triggered; the checks that do not fire count as plant-side measurements).  The node
  knows the rules only through these methods of :class:`~apmpc.loop.protocol.NextReport`
  (an event rule's deadline, set by ``rule.capped``, is its ``report_time``).
* When the schedule runs out before a newer packet arrives, the plant applies the packet's
  fallback (local feedback ``u = K x``, or ``u_ref + K (x - x_ref)`` around a setpoint, sampled
  every ``period`` at the plant and clipped to the actuator's limits ``input_box``, or hold the
  last input) and, unless it has already reported
  under this packet or the rule expects no report (``rule.expects_report``, false for
  :class:`~apmpc.loop.protocol.NoReport`), reports ("schedule-end").
* When the fallback itself runs out and still no packet has arrived, it starts again (local
  feedback keeps running; "hold" keeps holding).
* A report that gets no packet within ``timeout`` is repeated with a fresh measurement
  ("retry"); each further retry waits ``backoff`` times longer, up to ``max_backoff`` times
  ``timeout``, until a packet arrives.
* Every report carries the faults the node saw since its previous report
  (:mod:`apmpc.loop.faults`): a packet applied after its start ("late_packet"), the fallback
  applied for a while ("fallback"; not the instant between a schedule's end and the packet
  that arrives then), a repeated report ("retry"), a packet dropped as stale
  ("stale_packet").  The controller's certificate of the decision that answers the report
  lists them: the theorem checked there was outside its assumptions.

A state sample taken for a report is also used by a sampled local controller due at the same
instant; every other sample (event checks, local-controller samples) is counted in
``ledger.measurements``.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Collection
from dataclasses import dataclass, field
from typing import cast

import numpy as np

from .._validation import Array
from ..errors import InputError
from .ledger import Ledger
from .protocol import (
    TIME_TOLERANCE,
    ControlPacket,
    EventRule,
    Fallback,
    Feedback,
    Hold,
    InputLaw,
    InputPlan,
    LocalFeedback,
    OpenLoopSchedule,
    StateReport,
    feedback_value,
)

_EPS = TIME_TOLERANCE


@dataclass
class _Pieces:
    """Open-loop pieces (t_a, t_b, law) of a schedule."""

    pieces: list[tuple[float, float, InputLaw]]
    end: float
    index: int = 0


@dataclass
class _Feedback:
    """u = K x (or a named plant-side kappa) at the plant, continuously (period None) or
    sampled every period; with an offset u = u_ref + K (x - x_ref) (or kappa)."""

    K: Array | None
    period: float | None
    end: float
    next_tick: float
    held: Array | None = None
    fn: Callable[[Array], Array] | None = None
    name: str | None = None
    x_ref: Array | None = None
    u_ref: Array | None = None

    def __call__(self, x: Array) -> Array:
        if self.fn is not None or self.K is None:
            return feedback_value(self.K, self.fn, x, self.x_ref, self.u_ref)
        # u_ref + K (x - x_ref) in the C node's order of operations (a sum from 0.0 in index
        # order, no BLAS): the same input bit for bit, so the same estimate after it
        n = x.size
        e = [float(v) for v in (x if self.x_ref is None else x - self.x_ref)]
        K = [float(v) for v in np.asarray(self.K, float).ravel()]
        u = np.empty(len(K) // n)
        for i in range(u.size):
            s = 0.0
            for k in range(n):
                s += K[i * n + k] * e[k]
            u[i] = s
        return u if self.u_ref is None else self.u_ref + u

    def law(self) -> Feedback:
        """The continuous law."""
        return Feedback(self.K, self.fn, self.name, self.x_ref, self.u_ref)


@dataclass
class _HoldSource:
    u: Array
    end: float = field(default=math.inf)


_Source = _Pieces | _Feedback | _HoldSource


class PlantNode:
    """Plant-side logic of the networked loop.

    Parameters
    ----------
    n, m : int
        Numbers of states and inputs.
    ledger : Ledger
        Where measurements and retries are counted.
    u_initial : array_like, optional
        Input applied before the first packet arrives (default zero).
    timeout : float
        Retransmission timeout of an unanswered report (inf: never repeat).
    backoff : float
        Factor by which the wait grows from one retry to the next (1: a constant timeout).
    max_backoff : float
        The wait never exceeds ``max_backoff * timeout``.
    local_laws : dict, optional
        The nonlinear local controllers installed at the plant, by name (x -> u).
    input_box : tuple of arrays, optional
        (u_min, u_max): the actuator's limits.  A sampled plant-side feedback's input is
        clipped to them: the schemes keep every input they optimise inside U, but a local law
        K x run as a fallback (after a lost or late packet, outside Phi) may leave it.
    sample_period : float, optional
        Output feedback: the sensor's period.  The node knows only its estimate, so a local
        feedback meant to run continuously (u = K x) is applied sampled every
        ``sample_period`` on the estimate.
    standing_faults : collection of str, optional
        Faults that hold throughout the run, named in every report (``"disturbance"``: the
        plant is disturbed beyond what the strategy's theorem accounts for).
    """

    def __init__(self, n: int, m: int, ledger: Ledger, *, u_initial: Array | None = None,
                 timeout: float = math.inf, backoff: float = 1.0, max_backoff: float = 8.0,
                 local_laws: dict[str, Callable[[Array], Array]] | None = None,
                 input_box: tuple[Array, Array] | None = None,
                 sample_period: float | None = None,
                 standing_faults: Collection[str] = ()):
        if not (backoff >= 1.0 and max_backoff >= 1.0):
            raise InputError(f"expected at least 1, got {backoff} and {max_backoff}",
                             key="backoff, max_backoff", source="argument")
        self.local_laws = dict(local_laws or {})
        self.sample_period = sample_period
        self.input_box = input_box
        self.backoff, self.max_backoff = float(backoff), float(max_backoff)
        self._retry_wait = timeout
        self.n, self.m = n, m
        self.ledger = ledger
        self.timeout = timeout
        self.last_u = np.zeros(m) if u_initial is None else np.asarray(u_initial, float)
        self.packet: ControlPacket | None = None
        self._pending: ControlPacket | None = None
        self._source: _Source = _HoldSource(self.last_u)
        self._in_fallback = True
        self._activated_at = -math.inf
        self._reported = True          # reported since the active packet was activated
        self._next_check = math.inf
        self._seq = 0
        self._awaiting_seq: int | None = None
        self._last_report_t = -math.inf
        self._standing = frozenset(standing_faults)
        self._faults: set[str] = set(self._standing)    # seen since the last report
        self._fallback_since: float | None = None   # a fallback started by a schedule's end
        self.reports: list[StateReport] = []

    @property
    def in_fallback(self) -> bool:
        """True while the plant applies a fallback (or the initial input before any packet)."""
        return self._in_fallback

    # ---- receiving -----------------------------------------------------------------------
    def receive(self, packet: ControlPacket, t: float) -> bool:
        """Accept a packet arriving at ``t``; returns False if it is dropped as stale."""
        newest = max((p.reply_to for p in (self.packet, self._pending) if p is not None),
                     default=-1)
        if packet.reply_to <= newest:
            self.ledger.packets_stale += 1
            self._faults.add("stale_packet")
            return False
        if self._awaiting_seq is not None and packet.reply_to >= self._awaiting_seq:
            self._awaiting_seq = None
        if packet.schedule_start > t + _EPS:
            self._pending = packet
        else:
            self._activate(packet, t)
        return True

    def _activate(self, packet: ControlPacket, t: float) -> None:
        if t > packet.schedule_start + _EPS:
            self._faults.add("late_packet")
        self._note_fallback(t)
        self._fallback_since = None
        self._pending = None
        self.packet = packet
        self._activated_at = t
        self._reported = False
        self._in_fallback = False
        start = packet.schedule_start
        self._source = self._source_of(packet.schedule, start, packet.schedule_end, t)
        self._next_check = packet.next_report.first_check(start, t)

    def _source_of(self, plan: InputPlan, start: float, end: float, t: float) -> _Source:
        """The input source of a schedule or fallback that starts at ``start``, ends at
        ``end`` and is activated at ``t``.  The one place where the plant tells its kinds of
        input apart: the pieces of an open-loop schedule still ahead, plant-side feedback, or
        holding the last input (:class:`~apmpc.loop.protocol.HoldLast`)."""
        if isinstance(plan, OpenLoopSchedule):
            return _Pieces([p for p in plan.pieces(start) if p[1] > t + _EPS], end)
        if isinstance(plan, LocalFeedback):
            fn = None
            if plan.law is not None:
                if plan.law not in self.local_laws:
                    raise ValueError(f"the plant has no local controller named {plan.law!r}")
                fn = self.local_laws[plan.law]
            period = plan.period if plan.period is not None else self.sample_period
            return _Feedback(plan.K, period, end, t, fn=fn, name=plan.law,
                             x_ref=plan.x_ref, u_ref=plan.u_ref)
        return _HoldSource(self.last_u, end)

    def _note_fallback(self, t: float) -> None:
        """Record the fault "fallback" when a fallback has been applied for a while by ``t``."""
        if self._fallback_since is not None and t > self._fallback_since + _EPS:
            self._faults.add("fallback")

    def _start_fallback(self, t: float, fallback: Fallback) -> None:
        if self._fallback_since is None:
            self._fallback_since = t
        self._in_fallback = True
        self._source = self._source_of(fallback, t, t + fallback.length, t)

    # ---- what is applied ------------------------------------------------------------------
    def law(self, t: float) -> tuple[InputLaw, float]:
        """The input law applied from ``t`` on and the time until which it stays unchanged."""
        src = self._source
        if isinstance(src, _Pieces):
            while src.index < len(src.pieces) and src.pieces[src.index][1] <= t + _EPS:
                src.index += 1
            if src.index < len(src.pieces):
                _, tb, law = src.pieces[src.index]
                return law, tb
            return Hold(self.last_u), src.end
        if isinstance(src, _Feedback):
            if src.period is None:
                return src.law(), src.end
            return Hold(self.last_u if src.held is None else src.held), min(src.next_tick,
                                                                              src.end)
        return Hold(src.u), src.end

    def applied(self, u: Array) -> None:
        """Told by the simulator which input was applied last."""
        self.last_u = np.asarray(u, float)

    # ---- when the plant acts -------------------------------------------------------------
    def next_action(self) -> float:
        """The next time at which the plant must measure, switch or report."""
        times = [self._next_check, self._source.end]
        if self._pending is not None:
            times.append(self._pending.schedule_start)
        if isinstance(self._source, _Feedback) and self._source.period is not None:
            times.append(self._source.next_tick)
        if self.packet is not None and not self._reported:
            times.append(self.packet.next_report.report_time(self._activated_at))
        if self._awaiting_seq is not None and math.isfinite(self.timeout):
            times.append(self._last_report_t + self._retry_wait)
        return min(times)

    def act(self, t: float, x: Array) -> StateReport | None:
        """Do what is due at ``t`` with the measured state ``x``; maybe return a report."""
        if self._pending is not None and t >= self._pending.schedule_start - _EPS:
            self._activate(self._pending, t)
        report = self._due_report(t, x)
        measured = abs(t - self._last_report_t) <= _EPS     # a report at this instant sampled x
        # the schedule (or a finite fallback) ran out
        if t >= self._source.end - _EPS:
            if self.packet is not None:
                self._start_fallback(t, self.packet.fallback)
            else:
                self._source = _HoldSource(self.last_u)
        src = self._source
        if isinstance(src, _Feedback) and src.period is not None \
                and t >= src.next_tick - _EPS:
            u = src(x)
            src.held = u if self.input_box is None else np.clip(u, *self.input_box)
            src.next_tick = t + src.period
            if not measured:
                self.ledger.measurements += 1
        return report

    def _due_report(self, t: float, x: Array) -> StateReport | None:
        packet = self.packet
        if packet is not None and not self._reported:
            rule = packet.next_report
            if t >= rule.report_time(self._activated_at) - _EPS:
                return self._report(t, x, "scheduled")
            if t >= self._next_check - _EPS:
                event = cast(EventRule, rule)           # only event rules have check times
                if event.violated(t, packet.schedule_start, x):
                    return self._report(t, x, "event")
                self.ledger.measurements += 1
                self._next_check += event.check_period
            if rule.expects_report and not self._in_fallback and t >= self._source.end - _EPS:
                return self._report(t, x, "schedule-end")
        if self._awaiting_seq is not None \
                and t >= self._last_report_t + self._retry_wait - _EPS:
            self.ledger.report_retries += 1
            return self._report(t, x, "retry")
        return None

    def initial_report(self, t: float, x: Array) -> StateReport:
        """The report that starts the loop at t_0."""
        return self._report(t, x, "initial")

    def _report(self, t: float, x: Array, reason: str) -> StateReport:
        self._note_fallback(t)
        if reason == "retry":
            self._faults.add("retry")
        faults = frozenset(self._faults)
        self._faults = set(self._standing)
        if self._fallback_since is not None:
            self._fallback_since = t       # a fallback still in force counts again from here
        report = StateReport(self._seq, t, np.array(x, float), reason, faults)
        self._retry_wait = (min(self._retry_wait * self.backoff, self.max_backoff * self.timeout)
                            if reason == "retry" else self.timeout)
        self._seq += 1
        self._awaiting_seq = report.seq
        self._last_report_t = t
        self._reported = True
        self._next_check = math.inf
        self.reports.append(report)
        return report
