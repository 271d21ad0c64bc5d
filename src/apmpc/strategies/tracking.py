"""Setpoint changes: the thesis's schemes around a steady state, one per setpoint segment.

Every scheme of the thesis regulates the plant to the origin.  Around an admissible steady state
(x_s, u_s) -- f(x_s, u_s) = 0 (A x_s + B u_s = 0 for an LTI plant), x_s in X, u_s in U -- the
error coordinates e = x - x_s, v = u - u_s obey a model of the same kind (for an LTI plant the
same A, B), with the constraints X - x_s, U - u_s and the target e = 0: every scheme, its
terminal ingredients and its guarantees apply to the shifted problem as they stand.  A strategy
built for the shifted problem and steered to (x_s, u_s)
(:meth:`~apmpc.loop.strategy.Strategy.steer_to`) decides on e and answers in plant coordinates;
a constant setpoint needs nothing more.

:class:`Tracking` runs one such strategy per :class:`Segment` (t_i, x_s, u_s, strategy), for a
setpoint that changes during the run; it is a
:class:`~apmpc.loop.strategy.CompositeMixin` of the segments' strategies, which answers the
contract from the active one:

* at a report (t, x) it takes the segment active at t (the last with t_i <= t) and passes the
  report to its strategy, steered to the segment's steady state;
* when a later segment starts at t_{i+1}, the packet's next-report rule is
  ``capped(t_{i+1})``: the plant reports at the change at the latest.  This is how a setpoint
  change enters the networked loop -- the controller requests the report, and the ledger counts
  the extra report and packet;
* the first decision in a new segment resets its strategy (the shifted problem starts afresh
  from the error at the change);
* the certificate of every packet carries ``target = {"x_s", "u_s", "y"}`` (the segment's
  strategy adds it).

The terminal sets move with the target, so the wrapper has no :attr:`terminal` of its own; the
run's metrics use :meth:`target_at` and :meth:`in_terminal` (Phi of the active segment's
strategy, around its x_s; :func:`apmpc.loop.metrics.compute_metrics`).

**Name.**  :attr:`Tracking.name` is the inner strategies' name (``"periodic"``, ...), so a run
reads as a run of the scheme it wraps; the setpoints are in :meth:`settings` (``segments``).
Segments that use different schemes give their distinct names joined by ``"+"``.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from functools import cached_property
from typing import Any

import numpy as np
from numpy.typing import ArrayLike

from .._validation import Array, as_float_array, as_vector, finite_number, instance
from ..errors import InputError
from ..loop.strategy import CompositeMixin, Problem, Strategy
from ..models import LinearModel, NonlinearModel
from ..models.constraints import Constraints
from ..models.interop import as_model
from ..numerics.targets import SteadyState

__all__ = ["Segment", "Tracking"]


@dataclass(frozen=True, eq=False)
class Segment:
    """One setpoint of a :class:`Tracking` run: from ``t`` on, steer to (x_s, u_s) with the
    inner ``strategy`` of the shifted problem.

    Parameters
    ----------
    t : float
        When the segment starts (the first segment starts at 0).
    x_s, u_s : array_like, shape (n,) and (m,)
        The steady state and its input.
    strategy : Strategy
        The inner strategy, built for the error coordinates e = x - x_s, v = u - u_s.
    y : array_like, optional
        The output setpoint the steady state was computed for (recorded only).
    """

    t: float
    x_s: Array
    u_s: Array
    strategy: Strategy
    y: Array | None = None

    def __post_init__(self) -> None:
        object.__setattr__(self, "t", finite_number(self.t, "t"))
        for name in ("x_s", "u_s", "y"):
            if getattr(self, name) is not None:
                object.__setattr__(self, name, as_float_array(getattr(self, name), name).ravel())

    def target(self) -> dict[str, Any]:
        """x_s, u_s and y as lists (for the settings)."""
        return {"x_s": self.x_s.tolist(), "u_s": self.u_s.tolist(),
                "y": None if self.y is None else self.y.tolist()}

    @cached_property
    def steady_state(self) -> SteadyState:
        """(x_s, u_s, y) as the steady state its strategy is steered to."""
        return SteadyState(self.x_s, self.u_s, self.y)


def _segment(item: Segment | Sequence[Any], index: int) -> Segment:
    """A :class:`Segment`, or one from a triple (t, steady state, strategy) whose steady state
    has the attributes x_s, u_s and optionally y."""
    if isinstance(item, Segment):
        return item
    key = f"segments[{index}]"
    try:
        t, steady, strategy = item
        x_s, u_s = steady.x_s, steady.u_s
    except (TypeError, ValueError, AttributeError) as exc:
        raise InputError("expected a Segment or (t, steady state with x_s and u_s, strategy)",
                         key=key) from exc
    return Segment(finite_number(t, f"{key}.t"), as_vector(x_s, f"{key}.x_s"),
                   as_vector(u_s, f"{key}.u_s"), strategy, getattr(steady, "y", None))


class Tracking(CompositeMixin):
    """Setpoint tracking with one inner strategy per segment (see the module docstring).

    Parameters
    ----------
    model : LinearModel or NonlinearModel
        The plant, in plant coordinates (n states, m inputs).
    segments : sequence of Segment or of (t, steady state, strategy)
        The setpoints, by increasing start time t, the first at t = 0.  A steady state is any
        object with ``x_s``, ``u_s`` (and optionally ``y``).  Each segment's strategy, built
        for the shifted problem, is steered to its steady state
        (:meth:`~apmpc.loop.strategy.Strategy.steer_to`); segments of the same steady state may
        share one.
    constraints : Constraints, optional
        The constraints in plant coordinates (the constraint-violation metric; default none).
        The inner strategies keep theirs, shifted: X - x_s and U - u_s.
    Q, R : array_like, optional
        The weights of the recorded cost (default: the first segment's).

    Raises
    ------
    InputError
        No segment; start times not increasing from 0; a steady state or an inner strategy of
        the wrong size; one strategy shared by segments of different steady states; two
        segments installing different local controllers under one name.
    """

    def __init__(self, model: LinearModel | NonlinearModel,
                 segments: Sequence[Segment | Sequence[Any]], *,
                 constraints: Constraints | None = None, Q: ArrayLike | None = None,
                 R: ArrayLike | None = None):
        super().__init__()
        model = as_model(model, who="Tracking")
        self.model = model
        instance(segments, "segments", (list, tuple),
                 "a list of Segments or of (t, steady state, strategy)")
        self.segments = [_segment(item, i) for i, item in enumerate(segments)]
        if not self.segments:
            raise InputError("expected at least one segment", key="segments")
        self._check_segments()
        first = self.segments[0].strategy
        self._adopt(Problem.build(model, first.Q if Q is None else Q,
                                  first.R if R is None else R, constraints, who="Tracking",
                                  R_definite=False))
        self._compose([seg.t for seg in self.segments], [seg.strategy for seg in self.segments])
        plant = None if constraints is None else self.constraints
        for i, seg in enumerate(self.segments):
            try:
                seg.strategy.steer_to(seg.steady_state, constraints=plant)
            except InputError as exc:            # shared with a segment of another target
                raise InputError(exc.message, key=f"segments[{i}].strategy") from None

    def _check_segments(self) -> None:
        n, m = self.model.n, self.model.m
        for i, seg in enumerate(self.segments):
            key = f"segments[{i}]"
            if (i == 0 and seg.t != 0.0) or (i > 0 and seg.t <= self.segments[i - 1].t):
                raise InputError("the segments must start at t = 0 and at increasing finite "
                                 f"times, got t = {seg.t!r}", key=f"{key}.t")
            if seg.x_s.shape != (n,) or seg.u_s.shape != (m,) \
                    or not np.all(np.isfinite(seg.x_s)) or not np.all(np.isfinite(seg.u_s)):
                raise InputError(f"expected a finite steady state with {n} states and {m} "
                                 "inputs", key=key)
            if not isinstance(seg.strategy, Strategy):
                raise InputError(f"expected an apmpc Strategy, got "
                                 f"{type(seg.strategy).__name__}", key=f"{key}.strategy")
            own = seg.strategy.model
            if (own.n, own.m) != (n, m):
                raise InputError(f"the inner strategy controls n = {own.n}, m = {own.m}; the "
                                 f"plant has n = {n}, m = {m}", key=f"{key}.strategy")

    def settings(self) -> dict[str, Any]:
        """The name and, per segment, its start, target and inner settings."""
        return {"name": self.name,
                "segments": [{"t": seg.t, **seg.target(), "strategy": seg.strategy.settings()}
                             for seg in self.segments]}

    def constants(self) -> dict[str, Any]:
        """The inner strategies' constants, per segment."""
        return {"segments": [seg.strategy.constants() for seg in self.segments]}
