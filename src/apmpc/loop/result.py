"""The result of a run: metrics, decisions, trajectory, ledger, failures (docs/design.md,
"Run result"), from the simulator or from the logs of a run over a real network."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from .._json import dumps, sanitize, write_text_atomic
from .._validation import Array
from .ledger import Ledger
from .metrics import SoftRows, Target, compute_metrics


@dataclass
class Result:
    """Everything a run produced (DESIGN.md, "Run result").

    Attributes
    ----------
    metrics : dict
        transmissions, measurements, ocp_solves, convergence_time, terminal_entry_time, cost,
        max_constraint_violation, mean_interval, decision_time, solve_time; and segments, for a
        run that tracks setpoints (:func:`apmpc.loop.metrics.compute_metrics`).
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
    violation : ndarray, optional
        With soft state rows: their violation at every sample of the trajectory
        (:class:`apmpc.loop.metrics.SoftRows`; ``trajectory.violation`` in the JSON).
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
    violation: Array | None = None

    def to_dict(self) -> dict[str, Any]:
        return {
            "scenario": self.scenario,
            "strategy": self.strategy,
            "metrics": self.metrics,
            "decisions": self.decisions,
            "trajectory": {"t": self.t.tolist(), "x": self.x.tolist(), "u": self.u.tolist(),
                           **({} if self.violation is None
                              else {"violation": self.violation.tolist()})},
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


def build_result(*, scenario: str, strategy: str, t: Array, x: Array, u: Array, cost: float,
                 report_times: list[float], duration: float, radius: float,
                 bounds: dict[str, Any], decisions: list[dict[str, Any]],
                 solve_times: list[float], ledger: Ledger, failures: list[dict[str, Any]],
                 terminal: dict[str, Any] | None, inside: Callable[[Array], Array] | None,
                 constants: dict[str, Any], settings: dict[str, Any],
                 completed: bool, warnings: list[str] | None = None,
                 interrupted: bool = False, target: Target | None = None,
                 inside_at: Callable[[float, Array], bool | None] | None = None,
                 soft: SoftRows | None = None) -> Result:
    """A :class:`Result` with its metrics, from what a run recorded (the simulator's loop, or
    the logs of a run over a real network, :func:`apmpc.net.log.summarize`).

    ``target`` and ``inside_at`` (default None: the origin and ``inside``) measure the
    convergence metrics against a setpoint x_s(t) and its terminal set
    (:func:`apmpc.loop.metrics.compute_metrics`); ``soft`` records the violation of soft
    state rows."""
    decision_times = [d["decision_time"] for d in decisions if d.get("failure") is None]
    metrics = compute_metrics(t=t, x=x, u=u, cost=cost, report_times=report_times,
                              duration=duration, radius=radius, bounds=bounds,
                              decision_times=decision_times, solve_times=solve_times,
                              ledger=ledger.as_dict(), inside_terminal=inside, target=target,
                              inside_at=inside_at, soft=soft)
    return Result(
        scenario=scenario, strategy=strategy, metrics=sanitize(metrics),
        decisions=sanitize(decisions), t=t, x=x, u=u, report_times=list(report_times),
        ledger=ledger, failures=sanitize(failures), terminal=sanitize(terminal),
        constants=sanitize(constants), settings=sanitize(settings), completed=completed,
        warnings=list(warnings or []), interrupted=interrupted,
        violation=None if soft is None else soft.violation(x))
