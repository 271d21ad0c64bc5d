"""matplotlib figures of runs (states and inputs, with the transmission instants in a strip of
their own under them), of lambda-contractive sets, of a vehicle's path, of many loops on one
medium and of the loops that fit on a channel.

Every figure has the style of :mod:`apmpc.plotting.style`: fonts and sizes for a paper, one
colour per strategy (colour-blind safe), axes labelled with the model's names and units
(``[plant] state_names``, ``state_units``, ...; time "t [s]"), legends outside the data, and
the format of the file's suffix (``.png``, ``.pdf``, ``.svg``).
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from ..errors import InputError
from ..loop.result import Result
from . import style
from .runs import PANEL_HEIGHT, draw_runs, run_labels, transmissions
from .style import (
    ONE_COLUMN,
    TIME_LABEL,
    TWO_COLUMN,
    figure_legend,
    labels,
    paper_style,
    series_styles,
    strip_inches,
    transmission_strip,
)

if TYPE_CHECKING:
    from matplotlib.figure import Figure

    from ..loop.many_loops import NetworkRun

__all__ = ["label_runs", "plot_capacity", "plot_comparison", "plot_network", "plot_run",
           "plot_series", "plot_sets", "plot_table", "plot_vehicle_path", "style"]


def plot_run(result: Result, path: str | os.PathLike[str] | None = None, *,
             state_names: Sequence[str] | None = None,
             input_names: Sequence[str] | None = None,
             state_units: Sequence[str] | None = None,
             input_units: Sequence[str] | None = None, title: str | None = None,
             states: Sequence[int] | None = None, inputs: bool = True,
             certificate: str | None = None) -> Figure:
    """States and inputs of one run, and its transmission instants t_k in a strip under them
    (:meth:`Result.plot <apmpc.loop.result.Result.plot>` draws it with the certificate).

    Parameters
    ----------
    result : Result
        The run.
    path : str, optional
        The file; its suffix gives the format (``.png``, ``.pdf``, ``.svg``).  None: the
        figure is only returned.
    state_names, input_names, state_units, input_units : sequence of str, optional
        Axis labels ("position [m]"); by default the model's, as recorded in
        ``result.settings``.
    title : str, optional
        Default "scenario: strategy".
    states, inputs, certificate
        As :func:`plot_comparison`'s.

    Returns
    -------
    matplotlib.figure.Figure
    """
    return plot_comparison({result.strategy: result}, path, state_names=state_names,
                           input_names=input_names, state_units=state_units,
                           input_units=input_units,
                           title=title or f"{result.scenario}: {result.strategy}",
                           states=states, inputs=inputs, certificate=certificate)


def label_runs(runs: Mapping[str, Result | Mapping[str, Any]]
               | Sequence[Result | Mapping[str, Any] | str | os.PathLike[str]]
               ) -> dict[str, Result]:
    """Runs by label: a mapping as it is (a run result's dict read with
    :meth:`Result.from_dict`); a sequence of results labelled by strategy ("scenario:
    strategy" where strategies repeat), of files (JSON run results, read with
    :meth:`Result.from_json`; one file alone too) labelled "STEM (strategy)" (the path where
    stems repeat), and " #k" after a label that is still repeated."""
    if isinstance(runs, str | os.PathLike):       # one file
        runs = [runs]
    if isinstance(runs, Mapping):
        out = {label: res if isinstance(res, Result) else Result.from_dict(res, source=label)
               for label, res in runs.items()}
    else:
        items = list(runs)
        files = [Path(r) if isinstance(r, str | os.PathLike) else None for r in items]
        results = [_read_run(r, f"results[{k}]") for k, r in enumerate(items)]
        stems = [f.stem for f in files if f is not None]
        strategies = [r.strategy for r, f in zip(results, files, strict=True) if f is None]
        out = {}
        for res, f in zip(results, files, strict=True):
            if f is not None:
                label = f"{f.stem if stems.count(f.stem) == 1 else f} ({res.strategy})"
            else:
                label = res.strategy if strategies.count(res.strategy) == 1 else \
                    f"{res.scenario}: {res.strategy}"
            out[label if label not in out else f"{label} #{len(out) + 1}"] = res
    if not out:
        raise InputError("expected at least one run to plot", key="results")
    return out


def _read_run(run: Result | Mapping[str, Any] | str | os.PathLike[str], source: str) -> Result:
    """A run as a Result: a JSON file read, a run result's dict converted, a Result as it is."""
    if isinstance(run, str | os.PathLike):
        return Result.from_json(Path(run))
    return run if isinstance(run, Result) else Result.from_dict(run, source=source)



def plot_comparison(results: Mapping[str, Result | Mapping[str, Any]]
                    | Sequence[Result | Mapping[str, Any] | str | os.PathLike[str]],
                    path: str | os.PathLike[str] | None = None, *,
                    state_names: Sequence[str] | None = None,
                    input_names: Sequence[str] | None = None,
                    state_units: Sequence[str] | None = None,
                    input_units: Sequence[str] | None = None, title: str | None = None,
                    states: Sequence[int] | None = None, inputs: bool = True,
                    certificate: str | None = None,
                    width: float = TWO_COLUMN, panel_height: float = PANEL_HEIGHT) -> Figure:
    """Several runs overlaid (the thesis's solid / dotted figures): a panel per state and per
    input, optionally one of the certificates' values, and under them a strip with each run's
    transmission instants (a row per run, its count at the right).  One colour per strategy,
    line styles for its variants; the legend is above the panels.

    Parameters
    ----------
    results : mapping of str to Result or dict, or sequence of Result, dict or path
        Label -> a :class:`Result` (e.g. from :meth:`Result.from_json`) or a run result's dict
        (``to_dict()``); or a list of results or of JSON files, labelled by
        :func:`label_runs`.  The runs must have the same numbers of states and inputs
        (InputError otherwise).
    path : str, optional
        The file; its suffix gives the format.  None: the figure is only returned.
    state_names, input_names, state_units, input_units : sequence of str, optional
        As :func:`plot_run`'s, by default the first run's model's.
    title : str, optional
        The figure's title.
    states : sequence of int, optional
        The states to draw (default all; ``[]``: none).
    inputs : bool
        Draw the inputs (default True).
    certificate : str, optional
        A panel of the certificate's value at every decision of each run
        (:meth:`Result.certificate_values`): a certificate key, or "auto" for the first of V
        (Chapter 2's triggers), gauge (Psi_S, Algorithm 3.2) and cost (J*) that the runs
        carry (no panel if none does).  Default None: no panel.
    width : float
        Figure width in inches (default two columns, :data:`style.TWO_COLUMN`).
    panel_height : float
        Height of each state or input panel in inches.

    Returns
    -------
    matplotlib.figure.Figure
    """
    fig = draw_runs(label_runs(results), state_names=state_names, input_names=input_names,
                    state_units=state_units, input_units=input_units, title=title,
                    states=states, inputs=inputs, certificate=certificate, width=width,
                    panel_height=panel_height)
    if path is not None:
        with paper_style():
            _save(fig, path)
    return fig


def plot_series(x: Sequence[float], series: Mapping[str, Sequence[float]], path: str, *,
                xlabel: str, ylabel: str, title: str | None = None, bars: bool = False,
                log: bool = False, thesis: Mapping[str, Sequence[float]] | None = None,
                width: float = ONE_COLUMN) -> None:
    """One or more series against a parameter (Figs. 3.6, 3.10, 3.12, 4.13, ...).

    Parameters
    ----------
    x : sequence of float
        The parameter's values.
    series : mapping of str to sequence of float
        Label -> values at ``x``; lines with markers, or grouped bars (``bars``).
    path : str
        The file; its suffix gives the format.
    xlabel, ylabel : str
        Axis labels (with units, e.g. "mean decision time [ms]").
    title : str, optional
        The axes' title.
    bars, log : bool
        Grouped bars instead of lines; a logarithmic y axis.
    thesis : mapping of str to sequence of float, optional
        The thesis's printed values, drawn as hollow black markers (label "... (thesis)").
    width : float
        Figure width in inches (default one column).
    """
    xs = np.asarray(x, float)
    looks = series_styles(list(series))
    with paper_style():
        fig, ax = plt.subplots(figsize=(width, 0.72 * width + 0.1 * len(series)),
                               layout="constrained")
        step = float(np.min(np.diff(xs))) if xs.size > 1 else 1.0
        bar_w = 0.8 * step / max(len(series), 1)
        markers = ("o", "s", "^", "D", "v", "P")
        for k, (label, ys) in enumerate(series.items()):
            color, ls = looks[label]
            if bars:
                ax.bar(xs + (k - (len(series) - 1) / 2) * bar_w, ys, width=bar_w, label=label,
                       color=color)
            else:
                ax.plot(xs, ys, marker=markers[k % len(markers)], color=color, linestyle=ls,
                        label=label)
        thesis_markers = ("x", "+", "1", "2")
        for k, (label, ys) in enumerate((thesis or {}).items()):
            ax.plot(xs, ys, linestyle="none", marker=thesis_markers[k % len(thesis_markers)],
                    color="black", markersize=6.0, label=f"{label} (thesis)")
        ax.set_xlabel(xlabel)
        ax.set_ylabel(ylabel)
        if log:
            ax.set_yscale("log")
        if bars:
            ax.grid(False, axis="x")
            if xs.size <= 20:                 # a tick under every bar, at its value
                ax.set_xticks(xs, [f"{v:g}" for v in xs])
        h, lab = ax.get_legend_handles_labels()
        figure_legend(fig, h, lab, ncols=1 if max(map(len, lab), default=0) > 28 else 2)
        if title:
            ax.set_title(title)
        _save(fig, path)


#: The table columns :func:`plot_table` draws by default, with their units.
TABLE_COLUMNS = {"Convergence time": "s", "Transmission instants": None,
                 "entry into Phi": "s"}


def plot_table(results: Mapping[str, Mapping[str, Any]], path: str, *,
               thesis: Mapping[str, Mapping[str, Any]] | None = None,
               columns: Mapping[str, str | None] | None = None, title: str | None = None,
               width: float = TWO_COLUMN) -> None:
    """Every row of a table as horizontal bars, one panel per column (by default convergence
    time and transmission instants), the thesis's printed values as black crosses; a row
    whose value is missing (e.g. a time not reached) is marked "not reached".

    Parameters
    ----------
    results : mapping of str to mapping
        Row -> {column: value}, as a table target's ``results``.
    path : str
        The file; its suffix gives the format.
    thesis : mapping of str to mapping, optional
        Row -> {column: printed value}.
    columns : mapping of str to str or None, optional
        Column -> unit; default :data:`TABLE_COLUMNS` (those present in some row).
    title : str, optional
        The figure's title.
    width : float
        Figure width in inches (default two columns).
    """
    rows = [r for r, v in results.items() if isinstance(v, Mapping)]
    wanted = dict(columns or TABLE_COLUMNS)
    cols = [c for c in wanted if any(c in results[r] for r in rows)]
    if not rows or not cols:
        raise InputError("expected rows with at least one of the columns "
                         f"{', '.join(wanted)}", key="results")
    thesis = thesis or {}
    looks = series_styles(rows)
    hatches = {"-": "", "--": "////", ":": "....", "-.": "xxxx"}
    with paper_style():
        fig, axes = plt.subplots(1, len(cols), sharey=True, squeeze=False,
                                 figsize=(width, 0.8 + 0.3 * len(rows)), layout="constrained")
        y = np.arange(len(rows))[::-1]
        marked = False
        for ax, col in zip(axes[0], cols, strict=True):
            vals = [results[r].get(col) for r in rows]
            nums = [float(v) if isinstance(v, int | float) and not isinstance(v, bool)
                    else np.nan for v in vals]
            colors = [looks[r][0] for r in rows]
            printed = [_num(thesis.get(r, {}).get(col)) for r in rows]
            has = np.isfinite(printed)
            # the computed value (colour) above, the thesis's (hollow) below it
            shift = np.where(has, 0.17, 0.0)
            bars = ax.barh(y + shift, np.nan_to_num(nums), height=np.where(has, 0.4, 0.6),
                           color=colors, edgecolor="white", linewidth=0.4)
            for bar, r in zip(bars, rows, strict=True):
                ls = looks[r][1]
                bar.set_hatch(hatches.get(ls, "") if isinstance(ls, str) else "||||")
            if has.any():
                ax.barh(y[has] - 0.22, np.asarray(printed)[has], height=0.26,
                        facecolor="white", edgecolor="black", linewidth=0.6,
                        label=None if marked else "thesis (as printed)")
                marked = True
            top = np.nanmax([*nums, *printed, 1e-9])
            for yi, v, raw, p, d in zip(y, nums, vals, printed, shift, strict=True):
                text = "not reached" if raw is None else (f"{v:g}" if np.isfinite(v)
                                                         else str(raw))
                ax.annotate(text, (v if np.isfinite(v) else 0.0, yi + d), xytext=(2, 0),
                            textcoords="offset points", va="center", fontsize=6)
                if np.isfinite(p):
                    ax.annotate(f"{p:g}", (p, yi - 0.22), xytext=(2, 0),
                                textcoords="offset points", va="center", fontsize=5.5,
                                color="0.3")
            ax.set_xlim(0.0, 1.3 * top)
            ax.tick_params(axis="y", length=0)
            ax.set_xlabel(style.label(col, wanted[col]))
            ax.grid(False, axis="y")
            ax.set_gid("data")
        axes[0][0].set_yticks(y, rows)
        if marked:
            h, lab = axes[0][0].get_legend_handles_labels()
            for ax in axes[0][1:]:
                h2, l2 = ax.get_legend_handles_labels()
                h, lab = h + h2, lab + l2
            figure_legend(fig, h[:1], lab[:1], ncols=1)
        if title:
            fig.suptitle(title)
        _save(fig, path)


def _num(v: Any) -> float:
    return float(v) if isinstance(v, int | float) and not isinstance(v, bool) else np.nan


def plot_sets(sets: Mapping[str, object], path: str, *, outer: object | None = None,
              title: str | None = None, state_names: Sequence[str] | None = None,
              state_units: Sequence[str] | None = None, outer_label: str = "X") -> None:
    """Nested polytopes (Fig. 3.11): filled in 2-D, each with its edge; for n > 2 the
    projections onto (x1, x2) and (x3, x4).

    Parameters
    ----------
    sets : mapping of str to Polytope
        Label -> set, drawn in this order (largest first), in shades of one colour.
    path : str
        The file; its suffix gives the format.
    outer : Polytope, optional
        The constraint set X, drawn in light grey under the sets.
    title : str, optional
        The figure's title.
    state_names, state_units : sequence of str, optional
        Axis labels (default x1, x2, ... without units).
    outer_label : str
        The legend label of ``outer``.
    """
    first = next(iter(sets.values()))
    n = first.dim  # type: ignore[attr-defined]
    pairs = [(0, 1)] if n == 2 else [(0, 1), (2, 3)] if n >= 4 else [(0, 1), (1, 2)]
    names = labels(state_names, state_units, n, "x")
    with paper_style():
        fig, axes = plt.subplots(1, len(pairs), figsize=(ONE_COLUMN * len(pairs), 3.0),
                                 squeeze=False, layout="constrained")
        shades = plt.cm.Blues(np.linspace(0.3, 0.85, max(len(sets), 1)))
        edges = plt.cm.Blues(np.linspace(0.6, 1.0, max(len(sets), 1)))
        handles: list[Any] = []
        for p, (ax, (a, b)) in enumerate(zip(axes[0], pairs, strict=True)):
            if outer is not None:
                _shadow(outer, n, a, b).plot(ax, facecolor="0.9",  # type: ignore[attr-defined]
                                             edgecolor="0.5", linewidth=0.6,
                                             label=outer_label)
            for (label, P), face, edge in zip(sets.items(), shades, edges, strict=True):
                _shadow(P, n, a, b).plot(ax, facecolor=face,  # type: ignore[attr-defined]
                                         edgecolor=edge, linewidth=0.8, label=label)
            ax.set_xlabel(names[a])
            ax.set_ylabel(names[b])
            ax.grid(False)
            if p == 0:
                handles, legend_labels = ax.get_legend_handles_labels()
        figure_legend(fig, handles, legend_labels, ncols=min(len(handles), 4))
        if title:
            fig.suptitle(title)
        _save(fig, path)


def _shadow(P: object, n: int, a: int, b: int) -> object:
    """P itself in 2-D, else its projection onto (x_a, x_b)."""
    return P if n == 2 else P.project([a, b], method="vertices")  # type: ignore[attr-defined]


def plot_vehicle_path(results: Mapping[str, Result], path: str, *, title: str | None = None,
                      state_names: Sequence[str] | None = None,
                      state_units: Sequence[str] | None = None,
                      width: float = TWO_COLUMN) -> None:
    """Paths of a unicycle in the plane (Figs. 4.9, 4.11, 4.12, 5.7): the path on the left (a
    circle at the start, + at the target), the states against time on the right, and under
    them the transmission instants in their own strip (no mark is drawn over a path).

    Parameters
    ----------
    results : mapping of str to Result
        Label -> run of a plant whose first two states are the position in the plane.
    path : str
        The file; its suffix gives the format.
    title : str, optional
        The figure's title.
    state_names, state_units : sequence of str, optional
        Axis labels; by default the model's.
    width : float
        Figure width in inches (default two columns).
    """
    results = label_runs(results)
    first = next(iter(results.values()))
    n = first.x.shape[1]
    slabels, _ = run_labels(first, state_names, None, state_units, None)
    looks = series_styles(list(results))
    with paper_style():
        ratios = [0.62] * n + [strip_inches(len(results))]
        fig = plt.figure(figsize=(width, sum(ratios) + 0.75 + 0.14 * ((len(results) - 1) // 3)),
                         layout="constrained")
        # (matplotlib's stubs type subfigures() as one SubFigure or an array of them)
        left, right = fig.subfigures(1, 2, width_ratios=[1.0, 1.15])  # type: ignore[misc]
        ax = left.subplots()
        axes = right.subplots(n + 1, 1, sharex=True, height_ratios=ratios)
        data, strip = list(axes[:-1]), axes[-1]
        handles = []
        for k, (label, res) in enumerate(results.items()):
            color, ls = looks[label]
            z = 2.0 + len(results) - k            # the first run on top
            (line,) = ax.plot(res.x[:, 0], res.x[:, 1], color=color, linestyle=ls, zorder=z)
            handles.append(line)
            ax.plot(res.x[0, 0], res.x[0, 1], marker="o", mfc="none", color=color,
                    linestyle="none", zorder=z)
            for i, a in enumerate(data):
                a.plot(res.t, res.x[:, i], color=color, linestyle=ls, zorder=z)
        ax.plot(0.0, 0.0, marker="+", color="0.45", markersize=8, linestyle="none", zorder=1.5)
        ax.set_xlabel(slabels[0])
        ax.set_ylabel(slabels[1])
        ax.set_aspect("equal", adjustable="datalim")
        ax.set_gid("data")
        for i, a in enumerate(data):
            a.set_ylabel(slabels[i])
            a.set_gid("data")
        right.align_ylabels(data)
        transmission_strip(strip, [(transmissions(r), *looks[k]) for k, r in results.items()])
        strip.set_xlabel(TIME_LABEL)
        strip.set_xlim(0.0, max(float(r.t[-1]) for r in results.values()))
        figure_legend(fig, handles, list(results))
        if title:
            fig.suptitle(title)
        _save(fig, path)


def plot_network(run: NetworkRun, path: str, *, title: str | None = None) -> None:
    """Several loops on one shared medium: every loop's distance to its target ||x - x_s||,
    under it a strip with each loop's transmissions (a row per loop), and the medium's
    utilisation per second (1 = the capacity)."""
    results = run.results
    rows = len(results)
    with paper_style():
        strip_in = strip_inches(rows) if rows <= 12 else 0.12 + 0.05 * rows
        fig = plt.figure(figsize=(TWO_COLUMN, 3.6 + strip_in), layout="constrained")
        ax, strip, ax_u = fig.subplots(3, 1, sharex=True, height_ratios=[2.2, strip_in, 0.8])
        colors = style.CYCLE
        for k, res in enumerate(results):
            color = colors[k % len(colors)]
            target = np.array([res_target if (res_target := _target_at(res, t)) is not None
                               else np.zeros(res.x.shape[1]) for t in res.t]) if res.t.size \
                else np.zeros((0, res.x.shape[1]))
            ax.semilogy(res.t, np.maximum(np.linalg.norm(res.x - target, axis=1), 1e-12),
                        color=color, lw=0.8, alpha=0.85)
        transmission_strip(strip, [(np.asarray(r.report_times), colors[k % len(colors)])
                                   for k, r in enumerate(results)], counts=rows <= 12)
        ax.set_ylabel(r"$\|x - x_s\|$")
        ax.set_gid("data")
        ax.set_title(title or f"{rows} loops on one channel ({run.channel.get('mac', '')}, "
                     f"{run.channel['capacity']:g} B/s)")
        util = run.channel["utilisation"]
        ax_u.step(np.r_[util["t"], util["t"][-1] + util["bin"]],
                  np.r_[util["busy"], util["busy"][-1]], where="post", color="black", lw=0.9)
        ax_u.axhline(1.0, color=style.OKABE_ITO["vermillion"], ls=":", lw=1.0)
        ax_u.set_ylim(0, 1.1)
        ax_u.set_ylabel("utilisation")
        ax_u.set_xlabel(TIME_LABEL)
        ax_u.set_gid("data")
        _save(fig, path)


def _target_at(res: Result, t: float) -> Any:
    """x_s at t of a run that tracked setpoints (``metrics.segments``), else None."""
    for seg in reversed(res.metrics.get("segments") or []):
        if t >= seg["t_start"] - 1e-9:
            return np.asarray(seg["x_s"], float)
    return None


def plot_capacity(fits: Mapping[str, int], path: str, *, title: str | None = None,
                  reference: str | None = "periodic") -> None:
    """Loops that fit on one channel, one bar per strategy (in the strategy's colour), each
    labelled with its count and its ratio to ``reference`` (when that strategy is among them
    and fits at least one)."""
    names = list(fits)
    looks = series_styles(names)
    with paper_style():
        fig, ax = plt.subplots(figsize=(max(ONE_COLUMN, 0.75 * len(names) + 1.2), 2.8),
                               layout="constrained")
        bars = ax.bar(range(len(names)), [fits[n] for n in names],
                      color=[looks[n][0] for n in names])
        base = fits.get(reference) if reference is not None else None
        for bar, name in zip(bars, names, strict=True):
            text = f"{fits[name]}"
            if base and name != reference and fits[name] > 0:
                text += f"\n({fits[name] / base:.1f}x)"
            ax.annotate(text, (bar.get_x() + bar.get_width() / 2, bar.get_height()),
                        ha="center", va="bottom", fontsize=7)
        ax.set_xticks(range(len(names)), names, rotation=20, ha="right")
        ax.set_ylabel("loops that fit")
        ax.set_ylim(0, max(fits.values(), default=1) * 1.3 + 1)
        ax.grid(False, axis="x")
        if title:
            ax.set_title(title)
        _save(fig, path)


def _save(fig: Any, path: str | os.PathLike[str]) -> None:
    """Write the figure in the format of the file's suffix and free it
    (:func:`apmpc.plotting.style.save`)."""
    style.save(fig, path)
