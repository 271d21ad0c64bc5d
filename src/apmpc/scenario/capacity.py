"""How many loops fit on one shared medium (``apmpc capacity``): the criterion of a loop that
fits (:func:`loops_fit`, against its single-loop reference on an ideal channel,
:meth:`~apmpc.scenario.network_file.Network.references`), one cell of the search
(:func:`capacity_cell`: a count of one strategy on one seed) and the search itself
(:func:`capacity`: per strategy, the largest count that fits on every seed).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

from .._validation import positive_int
from ..errors import InputError
from ..loop.many_loops import NetworkRun
from . import registry
from .network_file import MAX_LOOPS, Network

#: The criterion of :func:`loops_fit`: the largest constraint violation, the largest share of
#: the run on the fallback law, the largest convergence time relative to the loop's own on an
#: ideal channel.
VIOLATION_TOL, FALLBACK_SHARE, SLOWDOWN = 1e-6, 0.1, 2.0


def _ratio(value: float | None, reference: float | None) -> float | None:
    return None if value is None or not reference else value / reference


def loop_rows(run: NetworkRun, references: Sequence[dict[str, Any]] | None = None
              ) -> list[dict[str, Any]]:
    """One row per loop of ``run``: what :func:`loops_fit` judges and :func:`capacity`
    reports (its single-loop reference from ``references``, :meth:`Network.references`)."""
    rows = []
    for i, (res, ch) in enumerate(zip(run.results, run.channel["per_loop"], strict=True)):
        m = res.metrics
        ref = references[i] if references is not None else {}
        rows.append({
            "loop": res.scenario, "completed": res.completed,
            "failure": res.failures[0]["reason"] if res.failures else None,
            "convergence_time": m["convergence_time"],
            "reference_convergence_time": ref.get("convergence_time"),
            "convergence_ratio": _ratio(m["convergence_time"], ref.get("convergence_time")),
            "cost": m["cost"], "reference_cost": ref.get("cost"),
            "cost_ratio": _ratio(m["cost"], ref.get("cost")),
            "max_constraint_violation": m["max_constraint_violation"],
            "deadline_misses": ch["deadline_misses"], "late": ch["late"], "lost": ch["lost"],
            "fallbacks": ch["fallbacks"], "fallback_time": m["fallback_time"],
            "fallback_share": m["fallback_time"] / res.settings["duration"],
            "transmissions": m["transmissions"],
            "theorem_checks": m.get("theorem_checks")})
    return rows


def loops_fit(run: NetworkRun, references: Sequence[dict[str, Any]] | None = None
              ) -> tuple[bool, list[str]]:
    """Whether every loop of ``run`` fits, and what broke, loop by loop, when not.

    A loop fits when it completes, keeps its constraints (``max_constraint_violation`` <=
    :data:`VIOLATION_TOL`), misses no deadline, runs on its fallback law at most
    :data:`FALLBACK_SHARE` of the run (``metrics["fallback_time"]``), and converges: within
    :data:`SLOWDOWN` times its single-loop convergence time on an ideal channel when
    ``references`` (:meth:`Network.references`) are given, else within the run.
    """
    broke = []
    for row in loop_rows(run, references):
        why = []
        if not row["completed"]:
            why.append(f"failed: {row['failure']}")
        ref = row["reference_convergence_time"]
        if row["convergence_time"] is None:
            why.append("did not converge")
        elif references is not None and ref is None:
            why.append("its single-loop reference does not converge")
        elif ref is not None and row["convergence_time"] > SLOWDOWN * ref + 1e-9:
            why.append(f"converged at {row['convergence_time']:.3g} s, "
                       f"{row['convergence_ratio']:.3g}x its single-loop {ref:.3g} s")
        if row["max_constraint_violation"] > VIOLATION_TOL:
            why.append(f"constraint violation {row['max_constraint_violation']:.3g}")
        if row["deadline_misses"]:
            why.append(f"{row['deadline_misses']} deadline misses")
        if row["fallback_share"] > FALLBACK_SHARE:
            why.append(f"on the fallback {100 * row['fallback_share']:.0f} % of the time")
        if why:
            broke.append(f"{row['loop']}: {', '.join(why)}")
    return not broke, broke


def capacity_cell(spec: dict[str, Any]) -> dict[str, Any]:
    """One cell of :func:`capacity`: ``spec["count"]`` copies of every loop under
    ``spec["strategy"]``, run seeded ``spec["seed"]`` (:meth:`Network.run`) for
    :meth:`Network.run_duration`, judged against the single-loop references
    (:func:`loops_fit`).  Plain data (a Dask task's result).  Bad input at this count (a
    scheme that refuses the medium's tau_d, a datagram longer than the TDMA slot) or an
    exception outside the loops is a count that does not fit, with its one-line reason."""
    network: Network = spec["network"]
    name, count, seed = spec["strategy"], spec["count"], spec["seed"]
    cell: dict[str, Any] = {"strategy": name, "count": count, "seed": seed}
    try:
        refs = network.references(count, name, seed)
        cell["duration"] = network.run_duration(refs)
        run = network.run(count=count, strategy=name, seed=seed, duration=cell["duration"])
    except InputError as exc:
        where = InputError(exc.message, key=exc.key,
                           source=Path(exc.source).name if exc.source else None)
        return {**cell, "fits": False, "broke": [f"refused: {where.one_line()}"], "loops": [],
                "channel": None}
    except Exception as exc:
        return {**cell, "fits": False, "broke": [f"failed: {type(exc).__name__}: {exc}"],
                "loops": [], "channel": None}
    ok, broke = loops_fit(run, refs)
    ch = run.channel
    return {**cell, "fits": ok, "broke": broke, "loops": loop_rows(run, refs),
            "channel": {"utilisation": ch["utilisation"]["mean"],
                        "deadline_misses": ch["deadline_misses"], "late": ch["late"],
                        "lost": ch["lost"],
                        "queueing_delay_max": (ch["queueing_delay"] or {}).get("max")}}


def theorem_totals(rows: Sequence[dict[str, Any] | None]) -> dict[str, int] | None:
    """The ``theorem_checks`` metrics of loops summed (None when no loop carries one)."""
    keys = ("held", "violated_under_fault", "violated_no_fault", "not_checked")
    checks = [r for r in rows if r]
    if not checks:
        return None
    return {k: sum(int(c.get(k, 0)) for c in checks) for k in keys}


def _worst(rows: Sequence[dict[str, Any]], key: str) -> float | None:
    values = [r[key] for r in rows if r[key] is not None]
    return max(values) if values else None


def _count_summary(count: int, cells: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """A count over its seeds: the worst loop's ratios and fallback share, the theorem
    counts summed over loops and seeds, and every seed's cell."""
    rows = [r for c in cells for r in c["loops"]]
    channels = [c["channel"] for c in cells if c["channel"] is not None]
    return {
        "count": count, "fits": all(c["fits"] for c in cells), "seeds": len(cells),
        "duration": max((c.get("duration", 0.0) for c in cells), default=None),
        "convergence_ratio": _worst(rows, "convergence_ratio"),
        "not_converged": sum(r["convergence_time"] is None for r in rows),
        "cost_ratio": _worst(rows, "cost_ratio"),
        "fallback_share": _worst(rows, "fallback_share"),
        "fallback_time": _worst(rows, "fallback_time"),
        "theorem_checks": theorem_totals([r["theorem_checks"] for r in rows]),
        "transmissions": (sum(r["transmissions"] for r in rows) / len(cells)) if rows else None,
        "utilisation": (sum(c["utilisation"] for c in channels) / len(channels)
                        if channels else None),
        "deadline_misses": sum(c["deadline_misses"] for c in channels),
        "late": sum(c["late"] for c in channels),
        "broke": _by_seeds(cells), "cells": list(cells)}


def _by_seeds(cells: Sequence[dict[str, Any]]) -> list[str]:
    """What broke in the cells of a count, each reason once with the seeds it broke on."""
    seeds: dict[str, list[int]] = {}
    for c in cells:
        for b in c["broke"]:
            seeds.setdefault(b, []).append(c["seed"])
    return [f"seed{'s' if len(k) > 1 else ''} {', '.join(map(str, k))}: {b}"
            for b, k in seeds.items()]


class _Search:
    """The search of one strategy's largest fitting count in [lo, hi]: doubling from lo until
    a count does not fit (or hi fits), then bisection between the largest count that fits and
    the smallest that does not (the property is taken to be monotone in the count)."""

    def __init__(self, lo: int, hi: int):
        self.lo, self.hi = lo, hi
        self.fit: int | None = None           # the largest count known to fit
        self.unfit: int | None = None         # the smallest count known not to fit

    def next(self) -> int | None:
        """The next count to run (None: the search is over)."""
        if self.fit is None:
            return None if self.unfit is not None else self.lo
        if self.unfit is None:
            return None if self.fit == self.hi else min(self.hi, 2 * self.fit)
        return None if self.unfit - self.fit <= 1 else (self.fit + self.unfit) // 2

    def record(self, count: int, fits: bool) -> None:
        if fits:
            self.fit = count if self.fit is None else max(self.fit, count)
        else:
            self.unfit = count if self.unfit is None else min(self.unfit, count)

    @property
    def best(self) -> int:
        return self.fit or 0


def capacity(network: Network, strategies: Sequence[str], lo: int, hi: int, *,
             seeds: int = 3, progress: Callable[[str], None] | None = None,
             run_cells: Callable[[list[dict[str, Any]]], list[dict[str, Any]]] | None = None,
             allow_large: bool = False) -> dict[str, Any]:
    """For every strategy, the largest number of copies of every ``[[loop]]`` in [lo, hi] that
    fits on every one of ``seeds`` seeds (:func:`loops_fit` against each copy's single-loop
    reference, :meth:`Network.references`), and what broke first at the smallest count that
    does not fit.

    The search (:class:`_Search`) goes step by step, all strategies together: at each step
    every strategy still searching gives its next count, and every (strategy, count, seed)
    cell of the step (:func:`capacity_cell`) is handed to ``run_cells`` at once -- the cells
    are independent, and ``run_cells`` may run them in parallel (the CLI:
    ``functools.partial(engine.map, capacity_cell)`` of one
    :class:`apmpc.study.engine.Engine` for the whole search, which starts its workers at the
    first step where they pay and reuses them for every later count); default: one after the
    other, in this process.

    ``hi`` copies of every ``[[loop]]`` are at most :data:`MAX_LOOPS` loops unless
    ``allow_large`` (``--allow-large``) or the network file's ``allow_large``.

    Returns
    -------
    dict
        ``{strategy: {"fits": N (0: not even lo), "at_fit": the summary of N or None,
        "first_failure": {"count", "broke"} or None, "theorem_checks": summed over every run
        tried, "runs": [summary per count tried]}}``; a count's summary has ``count``,
        ``fits``, ``seeds``, ``duration``, the worst loop's ``convergence_ratio``,
        ``cost_ratio``, ``fallback_share`` and ``fallback_time``, ``not_converged``,
        ``theorem_checks`` (held, violated_under_fault, violated_no_fault, not_checked;
        summed over loops and seeds), ``transmissions`` (per seed), ``utilisation``,
        ``deadline_misses``, ``late``, ``broke`` and the seeds' ``cells`` (every loop's row,
        :func:`loop_rows`).
    """
    lo, hi = positive_int(lo, "--loops"), positive_int(hi, "--loops")
    if not lo <= hi:
        raise InputError(f"expected 1 <= lo <= hi, got {lo}:{hi}", key="--loops")
    loops = hi * len(network.entries)
    if loops > MAX_LOOPS and not (allow_large or network.allow_large):
        per = f" (HI x {len(network.entries)} [[loop]] entries)" if len(network.entries) > 1 \
            else ""
        raise InputError(f"HI = {hi} makes {loops} loops{per}, over the size budget (loops <= "
                         f"{MAX_LOOPS}), which keeps a run within memory and time; pass "
                         "--allow-large (allow_large = True) to run it anyway", key="--loops",
                         source=network.source)
    seeds = positive_int(seeds, "--seeds")
    for name in strategies:
        registry.lookup(name, key="--strategies")
    run_cells = run_cells or (lambda specs: [capacity_cell(spec) for spec in specs])
    searches = {name: _Search(lo, hi) for name in strategies}
    runs: dict[str, dict[int, dict[str, Any]]] = {name: {} for name in strategies}
    while True:
        step = [(name, n) for name, search in searches.items()
                if (n := search.next()) is not None]
        if not step:
            break
        cells = run_cells([{"network": network, "strategy": name, "count": n, "seed": k}
                           for name, n in step for k in range(seeds)])
        for name, n in step:
            summary = _count_summary(n, [c for c in cells
                                         if c["strategy"] == name and c["count"] == n])
            runs[name][n] = summary
            searches[name].record(n, summary["fits"])
            if progress is not None:
                verdict = ("fits" if n == 1 else "fit") if summary["fits"] else \
                    ("does not fit" if n == 1 else "do not fit")
                progress(f"{name}: {n} loop{'s' if n > 1 else ''} {verdict} ({seeds} seeds)")
    out: dict[str, Any] = {}
    for name in strategies:
        tried = runs[name]
        best = searches[name].best
        failing = [n for n in sorted(tried) if not tried[n]["fits"]]
        out[name] = {
            "fits": best,
            "at_fit": {k: v for k, v in tried[best].items() if k != "cells"} if best else None,
            "first_failure": ({"count": failing[0], "broke": tried[failing[0]]["broke"]}
                              if failing else None),
            "theorem_checks": theorem_totals([r["theorem_checks"] for s in tried.values()
                                              for c in s["cells"] for r in c["loops"]]),
            "runs": [tried[n] for n in sorted(tried)]}
    return out
