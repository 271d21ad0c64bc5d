"""Helpers shared by the reproduction targets."""

from __future__ import annotations

from typing import Any

import numpy as np

from ..loop.result import Result
from ..plotting import plot_comparison, plot_table, plot_vehicle_path
from .base import TargetOptions, TargetResult
from .runs import run_table  # noqa: F401  (the runs are apmpc.thesis.runs'; kept importable here)


def series(res: Result, step: float = 0.05) -> dict[str, list[float]]:
    """The trajectory of a run resampled on a grid of ``step`` (for figure targets' JSON)."""
    grid = np.arange(0.0, res.t[-1] + 1e-9, step)
    out: dict[str, list[float]] = {"t": grid.round(10).tolist()}
    for i in range(res.x.shape[1]):
        out[f"x{i + 1}"] = np.interp(grid, res.t, res.x[:, i]).tolist()
    idx = np.clip(np.searchsorted(res.t, grid, side="right") - 1, 0, res.t.size - 1)
    for j in range(res.u.shape[1]):
        out[f"u{j + 1}"] = res.u[idx, j].tolist()
    out["t_k"] = sorted(set(res.report_times))
    return out


def transmissions_until(result: Result, t_end: float | None) -> int | None:
    """Transmission instants t_k <= t_end (the thesis's "until the state converges")."""
    if t_end is None:
        return None
    return sum(1 for t in sorted(set(result.report_times)) if t <= t_end + 1e-9)


def round_or_none(v: float | None, digits: int = 2) -> float | None:
    return None if v is None else round(float(v), digits)


def comparison_figure(opts: TargetOptions, filename: str, runs: dict[str, Result], title: str,
                      **kwargs: Any) -> list[str]:
    """Overlay the runs in ``plots/filename`` (its stem, in ``opts.format``; nothing when no
    plot directory was given)."""
    if opts.plots is None:
        return []
    path = opts.figure_path(filename.removesuffix(".png"))
    plot_comparison(runs, path, title=title, **kwargs)
    return [path]


def table_figures(opts: TargetOptions, name: str, results: dict[str, Any],
                  thesis: dict[str, Any], runs: dict[str, Result], title: str, *,
                  paths: bool = False) -> list[str]:
    """The figures of a table target, each with every row of the table: ``name`` overlays
    the rows' runs (states, inputs and transmissions; a unicycle's paths when ``paths``), and
    ``name-rows`` draws each row's convergence time and transmission instants next to the
    thesis's.  Nothing when no plot directory was given."""
    if opts.plots is None:
        return []
    out = []
    if runs:
        path = opts.figure_path(name)
        if paths:
            plot_vehicle_path(runs, path, title=title)
        else:
            plot_comparison(runs, path, title=title)
        out.append(path)
    path = opts.figure_path(f"{name}-rows")
    plot_table(results, path, thesis=thesis, title=title)
    out.append(path)
    return out


def trajectory_target(name: str, runs: dict[str, Any], states: list[int] | None,
                       inputs: bool, opts: TargetOptions, title: str, notes: list[str],
                       thesis: dict[str, Any]) -> TargetResult:
    """A figure target: the runs' states (indices ``states``) and inputs resampled for the
    JSON, and their comparison figure."""
    results = {label: series(res) for label, res in runs.items()}
    keep = ([f"x{i + 1}" for i in states] if states is not None else []) + (
        [k for k in next(iter(results.values())) if k.startswith("u")] if inputs else [])
    results = {label: {k: v for k, v in s.items() if k in keep or k in ("t", "t_k")}
               for label, s in results.items()}
    figures = comparison_figure(opts, f"{name}.png", runs, title=title,
                                states=states if states is not None else [], inputs=inputs)
    return TargetResult(name, "", "figure", results, thesis, notes=notes, figures=figures,
                        runs=runs)
