"""Metrics of a closed-loop run, exactly as DESIGN.md defines them."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

import numpy as np

from .._validation import Array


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


def entry_time(t: Array, x: Array, inside: Callable[[Array], Array]) -> float | None:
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


def compute_metrics(*, t: Array, x: Array, u: Array, cost: float, report_times: Sequence[float],
                    duration: float, radius: float, bounds: dict[str, Any],
                    decision_times: Sequence[float], solve_times: Sequence[float],
                    ledger: dict[str, int], inside_terminal: Callable[[Array], Array] | None,
                    t0: float = 0.0) -> dict[str, Any]:
    """All metrics of DESIGN.md's run result."""
    instants = transmission_instants(report_times, duration, t0)
    intervals = np.diff(instants)
    return {
        "transmissions": len(instants),
        "measurements": int(ledger["measurements"]),
        "ocp_solves": int(ledger["ocp_solves"]),
        "convergence_time": convergence_time(t, x, radius),
        "terminal_entry_time": entry_time(t, x, inside_terminal) if inside_terminal else None,
        "cost": float(cost),
        "max_constraint_violation": constraint_violation(x, u, bounds),
        "mean_interval": float(intervals.mean()) if intervals.size else None,
        "decision_time": timing_stats(decision_times),
        "solve_time": timing_stats(solve_times),
    }


