"""The controller node: runs a strategy on every report it receives, times it, and never lets
a failing optimiser stop the loop."""

from __future__ import annotations

import dataclasses
import time
from collections import deque
from dataclasses import dataclass, field
from typing import Any

from .._validation import Array
from ..errors import InfeasibleProblem, SolverFailure
from .ledger import Ledger
from .protocol import ControlPacket, StateReport
from .strategy import Strategy
from .wire import encode


class InitialDecisionFailed(Exception):
    """The very first decision failed (a bad scenario, not a run-time failure); ``cause`` is
    the strategy's exception."""

    def __init__(self, cause: BaseException):
        super().__init__(str(cause))
        self.cause = cause


class InitialInfeasible(InitialDecisionFailed, InfeasibleProblem):
    """The OCP has no solution at the initial state (a bad scenario, not a run-time failure)."""


class DecisionRateExceeded(RuntimeError):
    """A strategy asked for more decisions per unit of scenario time than the loop allows: its
    intervals collapse (for example a self-triggered condition that admits no interval).  The
    run stops; what was computed is kept."""


MAX_DECISIONS_PER_INTERVAL = 100
"""Default of :class:`ControllerNode`'s guard: decisions allowed within one base interval of
scenario time."""


@dataclass
class Decision:
    """One decision of the controller, as recorded in the result."""

    t: float
    x: Array
    received_at: float
    packet: ControlPacket
    decision_time: float
    solve_times: list[float] = field(default_factory=list)
    failure: str | None = None
    estimate: dict[str, Any] | None = None
    """With output feedback: the reported state was estimated (the estimator and its error
    bound, :attr:`apmpc.loop.strategy.Strategy.estimate`), recorded in the certificate as
    ``estimate``."""
    faults: tuple[str, ...] = ()
    """The faults that touched this decision (:mod:`apmpc.loop.faults`), recorded in the
    certificate as ``faults``."""

    def as_dict(self) -> dict[str, Any]:
        certificate = {**self.packet.certificate, "faults": list(self.faults)}
        if self.estimate is not None:
            certificate["estimate"] = self.estimate
        return {"t": self.t, "x": self.x.tolist(), "received_at": self.received_at,
                "interval": self.packet.interval(), "mode": self.packet.mode,
                "certificate": certificate, "decision_time": self.decision_time,
                "ocp_solves": len(self.solve_times), "solve_time": float(sum(self.solve_times)),
                "failure": self.failure}


class ControllerNode:
    """Controller side of the loop.

    Reports older than the newest one processed are dropped (``ledger.reports_stale``).  A
    :class:`SolverFailure`, an :class:`InfeasibleProblem` after the first decision, or any other
    exception raised by the strategy is recorded in ``failures``; the plant then gets the
    strategy's failure packet (its fallback for one base interval) and the loop goes on.  An
    infeasible problem at the very first decision raises :class:`InitialInfeasible`; with
    ``strict_start`` any failure of the first decision raises :class:`InitialDecisionFailed`
    (a scenario whose first decision fails is bad input).

    Every decision records the faults that touched it (:mod:`apmpc.loop.faults`): those the
    plant reported with the state, "report_lost" when reports before this one never arrived
    (a gap in the sequence numbers), and "outside_region" when the strategy's certificate says
    the state lies outside the region of its local law.

    The guard against collapsing intervals: more than ``max_decisions`` decisions on reports
    whose times lie within one ``strategy.base_interval`` of each other raise
    :class:`DecisionRateExceeded` (the loop stops with a recorded failure instead of spinning
    at one instant).
    """

    def __init__(self, strategy: Strategy, ledger: Ledger, *,
                 max_decisions: int = MAX_DECISIONS_PER_INTERVAL, strict_start: bool = False):
        self.strategy = strategy
        self.ledger = ledger
        self.decisions: list[Decision] = []
        self.failures: list[dict[str, Any]] = []
        self._last_seq = -1
        self._seq = 0
        self.max_decisions = int(max_decisions)
        self.strict_start = bool(strict_start)
        self._recent: deque[float] = deque()

    def _guard(self, t: float) -> None:
        window = self.strategy.base_interval
        self._recent.append(t)
        while self._recent and self._recent[0] < t - window:
            self._recent.popleft()
        if len(self._recent) > self.max_decisions:
            raise DecisionRateExceeded(
                f"{len(self._recent)} decisions within one base interval ({window:g} s of "
                f"scenario time) up to t = {t:g}: the strategy's intervals collapse (for a "
                "self-triggered strategy, keep a floor [controller] min_interval > 0)")

    @property
    def last_decision(self) -> Decision:
        """The latest decision."""
        return self.decisions[-1]

    def forget_decisions(self) -> None:
        """Keep only the latest decision (a long-running controller that logs them)."""
        del self.decisions[:-1]
        del self.failures[:]

    def answer(self, report: StateReport, t: float) -> tuple[ControlPacket, int] | None:
        """:meth:`receive` with a simulated network's books: the report counted as received,
        the packet as sent, with the bytes of its datagram; (packet, bytes), or None for a
        stale report."""
        self.ledger.reports_received += 1
        packet = self.receive(report, t)
        if packet is None:
            return None
        size = len(encode(packet))
        self.ledger.packets_sent += 1
        self.ledger.bytes_down += size
        return packet, size

    def receive(self, report: StateReport, t: float) -> ControlPacket | None:
        """Answer a report that arrived at ``t``; None if it is stale."""
        if report.seq <= self._last_seq:
            self.ledger.reports_stale += 1
            return None
        faults = set(report.faults)
        if report.seq > self._last_seq + 1:
            faults.add("report_lost")
        self._last_seq = report.seq
        self._guard(report.t)
        failure = None
        t0 = time.perf_counter()
        try:
            packet = self.strategy.decide(report.t, report.x)
        except (InfeasibleProblem, SolverFailure, ArithmeticError, ValueError,
                RuntimeError) as exc:
            if not self.decisions and isinstance(exc, InfeasibleProblem):
                raise InitialInfeasible(exc) from exc
            if not self.decisions and self.strict_start:
                raise InitialDecisionFailed(exc) from exc
            failure = f"{type(exc).__name__}: {exc}"
            packet = self.strategy.failure_packet(report.t, report.x)
            self.strategy.restart()
        elapsed = time.perf_counter() - t0
        solves = self.strategy.solves.drain()
        self.ledger.ocp_solves += len(solves)
        packet = dataclasses.replace(packet, reply_to=report.seq, seq=self._seq)
        self._seq += 1
        if failure is not None:
            self.failures.append({"t": report.t, "reason": failure,
                                  "fallback": packet.schedule.describe()})
        if packet.certificate.get("outside_region"):
            faults.add("outside_region")
        self.decisions.append(Decision(report.t, report.x, t, packet, elapsed, solves, failure,
                                       self.strategy.estimate, tuple(sorted(faults))))
        return packet
