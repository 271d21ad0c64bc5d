"""Metrics of a closed-loop run, exactly as docs/design.md defines them.

**Against a target.**  A run that tracks setpoints (a strategy whose
:meth:`~apmpc.loop.strategy.Strategy.target_at` gives x_s(t)) is cut into *segments*: the
maximal runs of consecutive samples with the same target.  Each segment has its convergence
time (the first sampled time from which ||x - x_s|| <= radius holds until the segment's last
sample) and its terminal entry time (the first sampled time in the segment at which x is in
the terminal set Phi around x_s).  The run's ``convergence_time`` and ``terminal_entry_time``
are those of the last segment (for a single target at the origin: exactly the regulation
metrics), and ``segments`` lists every segment.  Without a target the metrics are those of the
regulation problem and there is no ``segments`` entry.

**Soft state constraints.**  When state rows are soft (:class:`SoftRows`), the run records
their violation at every sample, max(0, max_r (H_s x - h_s)_r) (the result's
``trajectory.violation``), and the metric ``soft_constraints``: the rows, the weight, the
largest and the final violation, and ``satisfied_from``, the first sampled time from which the
soft rows hold until the end of the run (None: violated at the last sample).
"""

from __future__ import annotations

import bisect
import itertools
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .._validation import Array
from ..errors import InputError
from ..models.constraints import Constraints
from .protocol import TIME_TOLERANCE

#: A sample satisfies the soft rows when its violation is at most this (state units).
SOFT_TOLERANCE = 1e-9


@dataclass(frozen=True)
class SoftRows:
    """The soft state rows H_s x <= h_s of a run, in plant coordinates
    (:meth:`~apmpc.models.constraints.Constraints.soft_state_polytope`), their names and the
    penalty weight."""

    names: tuple[str, ...]
    weight: float
    H: Array
    h: Array

    @classmethod
    def of(cls, constraints: Constraints) -> SoftRows | None:
        """The soft rows of ``constraints`` (None when every row is hard)."""
        if not constraints.soft_rows:
            return None
        return cls(constraints.soft_rows, constraints.soft_weight,
                   *constraints.soft_state_polytope())

    @classmethod
    def from_dict(cls, data: dict[str, Any] | None) -> SoftRows | None:
        """The inverse of :meth:`as_dict` (None stays None)."""
        if data is None:
            return None
        return cls(tuple(data["names"]), float(data["weight"]), np.asarray(data["H"], float),
                   np.asarray(data["h"], float))

    def as_dict(self) -> dict[str, Any]:
        return {"names": list(self.names), "weight": self.weight, "H": self.H.tolist(),
                "h": self.h.tolist()}

    def violation(self, x: Array) -> Array:
        """max(0, max_r (H_s x_j - h_s)_r) for every sample x_j (rows of ``x``)."""
        x = np.asarray(x, float).reshape(-1, self.H.shape[1])
        if x.shape[0] == 0:
            return np.zeros(0)
        return np.maximum(0.0, np.max(x @ self.H.T - self.h, axis=1))

    def metrics(self, t: Array, violation: Array) -> dict[str, Any]:
        """The ``soft_constraints`` metric of a run (module docstring)."""
        above = np.nonzero(violation > SOFT_TOLERANCE)[0]
        if violation.size == 0:
            satisfied = None
        elif above.size == 0:
            satisfied = float(t[0])
        else:
            satisfied = None if above[-1] == t.size - 1 else float(t[above[-1] + 1])
        return {"rows": list(self.names), "weight": self.weight,
                "max_violation": float(violation.max()) if violation.size else 0.0,
                "final_violation": float(violation[-1]) if violation.size else 0.0,
                "satisfied_from": satisfied}


def timing_stats(samples: Sequence[float]) -> dict[str, float | None]:
    """mean, median and max of wall times (None when there are none)."""
    if len(samples) == 0:
        return {"mean": None, "median": None, "max": None}
    a = np.asarray(samples, float)
    return {"mean": float(a.mean()), "median": float(np.median(a)), "max": float(a.max())}


def convergence_time(t: Array, x: Array, radius: float) -> float | None:
    """First sampled time from which ||x(t)|| <= radius holds until the end of the run.

    The resolution is that of the sampled trajectory (the output grid plus every event time).
    """
    if t.size == 0:
        return None
    outside = np.linalg.norm(x, axis=1) > radius
    if not outside.any():
        return float(t[0])
    last = int(np.nonzero(outside)[0][-1])
    return None if last == t.size - 1 else float(t[last + 1])


def entry_time(t: Array, x: Array, inside: Callable[[Array], NDArray[Any]]) -> float | None:
    """First sampled time at which ``inside(x)`` holds."""
    if t.size == 0:
        return None
    flags = inside(x)
    idx = np.nonzero(flags)[0]
    return float(t[idx[0]]) if idx.size else None


def constraint_violation(x: Array, u: Array, bounds: dict[str, Array | None]) -> float:
    """Largest amount by which a sampled state or an applied input leaves its bounds."""
    worst = 0.0
    for arr, lo_key, hi_key in ((x, "x_min", "x_max"), (u, "u_min", "u_max")):
        lo, hi = bounds.get(lo_key), bounds.get(hi_key)
        if arr.size == 0:
            continue
        if lo is not None:
            worst = max(worst, float(np.max(lo - arr)))
        if hi is not None:
            worst = max(worst, float(np.max(arr - hi)))
    return max(worst, 0.0)


def transmission_instants(report_times: Sequence[float], duration: float, t0: float = 0.0
                          ) -> list[float]:
    """The distinct report instants t_k with t0 <= t_k <= duration (both ends included, as
    the thesis counts them: sampling every 0.1 over [0, 30] gives 301)."""
    out: list[float] = []
    for tk in sorted(report_times):
        if tk < t0 - 1e-9 or tk > duration + 1e-9:
            continue
        if not out or tk > out[-1] + 1e-9:
            out.append(float(tk))
    return out


def active_index(starts: Sequence[float], t: float) -> int:
    """The index of the segment active at ``t`` among segments starting at ``starts``
    (increasing): the last one started by t, to within
    :data:`~apmpc.loop.protocol.TIME_TOLERANCE`."""
    return max(bisect.bisect_right(starts, t + TIME_TOLERANCE) - 1, 0)


def scheduled_target(schedule: Sequence[dict[str, Any]]
                     ) -> tuple[Callable[[float], Array], Callable[[float, Array], bool | None]]:
    """(target, inside_at) for :func:`compute_metrics` from a target schedule as
    :meth:`apmpc.loop.strategy.Strategy.target_schedule` states it: one entry per segment with
    ``t``, ``x_s`` and ``terminal`` ({P, level}: Phi = {(x - x_s)' P (x - x_s) <= level}, or
    None)."""
    starts = [float(seg["t"]) for seg in schedule]
    xs = [np.asarray(seg["x_s"], float) for seg in schedule]
    sets = [None if seg.get("terminal") is None else
            (np.asarray(seg["terminal"]["P"], float), float(seg["terminal"]["level"]))
            for seg in schedule]

    def target(t: float) -> Array:
        return xs[active_index(starts, t)]

    def inside_at(t: float, x: Array) -> bool | None:
        i = active_index(starts, t)
        ellipse = sets[i]
        if ellipse is None:
            return None
        e = np.asarray(x, float) - xs[i]
        return bool(e @ ellipse[0] @ e <= ellipse[1])

    return target, inside_at


Target = Callable[[float], Array | None] | Array
"""The target x_s over a run: a callable t -> x_s(t) (None: the origin) or an array of shape
(N, n), one row per sample of the trajectory."""


def target_grid(target: Target, t: Array, n: int) -> Array | None:
    """The target on the sampled trajectory, shape (len(t), n); None when a callable target
    gives None (the origin) at every sample."""
    if not callable(target):
        grid = np.asarray(target, float)
        if grid.shape != (t.size, n):
            raise InputError(f"expected a target of shape ({t.size}, {n}), got {grid.shape}",
                             key="target", source="argument")
        return grid
    values = [target(float(tj)) for tj in t]
    if all(v is None for v in values):
        return None
    return np.array([np.zeros(n) if v is None else np.asarray(v, float) for v in values])


def segment_metrics(t: Array, x: Array, radius: float, target: Array,
                    inside_at: Callable[[float, Array], bool | None] | None
                    ) -> list[dict[str, Any]]:
    """Per segment of constant target (see the module docstring): t_start and t_end (its first
    and last sampled times), x_s, convergence_time and terminal_entry_time (None: not reached
    within the segment, or no terminal set)."""
    if t.size == 0:
        return []
    inside = np.array([inside_at is not None and bool(inside_at(float(tj), xj))
                       for tj, xj in zip(t, x, strict=True)])
    changes = np.nonzero(np.any(target[1:] != target[:-1], axis=1))[0] + 1
    out = []
    for a, b in itertools.pairwise([0, *changes.tolist(), t.size]):
        entered = np.nonzero(inside[a:b])[0]
        out.append({"t_start": float(t[a]), "t_end": float(t[b - 1]),
                    "x_s": target[a].tolist(),
                    "convergence_time": convergence_time(t[a:b], x[a:b] - target[a], radius),
                    "terminal_entry_time": float(t[a + entered[0]]) if entered.size else None})
    return out


def compute_metrics(*, t: Array, x: Array, u: Array, cost: float, report_times: Sequence[float],
                    duration: float, radius: float, bounds: dict[str, Any],
                    decision_times: Sequence[float], solve_times: Sequence[float],
                    ledger: dict[str, int], inside_terminal: Callable[[Array], NDArray[Any]] | None,
                    t0: float = 0.0, target: Target | None = None,
                    inside_at: Callable[[float, Array], bool | None] | None = None,
                    soft: SoftRows | None = None) -> dict[str, Any]:
    """All metrics of the run result of docs/design.md.

    Parameters
    ----------
    inside_terminal : callable, optional
        x (N, n) -> flags: membership in Phi around the origin (without a target).
    target : callable or ndarray, optional
        The setpoint x_s over the run (:data:`Target`); None (or a callable that is None at
        every sample): the origin, and the metrics of the regulation problem.
    inside_at : callable, optional
        (t, x) -> whether x is in the terminal set of the target active at t (None: no set);
        used with a target instead of ``inside_terminal``.
    soft : SoftRows, optional
        The soft state rows: adds the ``soft_constraints`` metric.
    """
    instants = transmission_instants(report_times, duration, t0)
    intervals = np.diff(instants)
    grid = None if target is None else target_grid(target, t, x.shape[1])
    if grid is None:
        convergence = convergence_time(t, x, radius)
        entry = entry_time(t, x, inside_terminal) if inside_terminal else None
        segments = None
    else:
        segments = segment_metrics(t, x, radius, grid, inside_at)
        last = segments[-1] if segments else {"convergence_time": None,
                                              "terminal_entry_time": None}
        convergence, entry = last["convergence_time"], last["terminal_entry_time"]
    metrics: dict[str, Any] = {
        "transmissions": len(instants),
        "measurements": int(ledger["measurements"]),
        "ocp_solves": int(ledger["ocp_solves"]),
        "convergence_time": convergence,
        "terminal_entry_time": entry,
        "cost": float(cost),
        "max_constraint_violation": constraint_violation(x, u, bounds),
        "mean_interval": float(intervals.mean()) if intervals.size else None,
        "decision_time": timing_stats(decision_times),
        "solve_time": timing_stats(solve_times),
    }
    if segments is not None:
        metrics["segments"] = segments
    if soft is not None:
        metrics["soft_constraints"] = soft.metrics(t, soft.violation(x))
    return metrics


