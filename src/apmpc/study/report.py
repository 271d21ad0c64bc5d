"""An HTML report of a sweep: one self-contained file (plotly's JavaScript inlined, no network
needed to view it).

The report reads the sweep's table (:func:`apmpc.study.load_sweep`: ``DIR/results.parquet``,
one row per cell) and shows

* transmissions against cost, a colour per strategy, with each strategy's Pareto front (the
  cells no other cell of that strategy beats in both: fewer transmissions and lower cost);
* for every swept key other than the strategy and the seeds (keys whose name ends in
  ``seed`` are repetitions), transmissions and convergence time against the key's value: the
  median per (strategy, value) over the cells with that value, with min-max bars;
* the inter-transmission intervals per strategy (box plots of every interval of every cell);
* the largest constraint violation of every cell, per strategy;
* the failed cells (cell, swept values, error).

Columns of the table (as :mod:`apmpc.study` writes it): ``cell``, ``status`` ("ok" or
"failed"), ``error``, ``wall_time_s``, one column per swept key named by its dotted key
(``controller.strategy``, ``channel.loss``, ...), ``scenario``, ``strategy``, the run's
metrics flattened with dots (``transmissions``, ``cost``, ``convergence_time``, ...,
``decision_time.median``), ``intervals`` (a list per cell) and ``completed``.
"""

from __future__ import annotations

import html
import math
import os
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import plotly.graph_objects as go
from plotly.colors import qualitative
from plotly.subplots import make_subplots

from .._json import write_text_atomic
from ..errors import InputError
from .store import load_sweep

#: Columns of the sweep table that are neither swept keys nor metrics.
FIXED_COLUMNS = ("cell", "status", "error", "wall_time_s", "scenario", "strategy", "intervals",
                 "completed", "failures")
#: The run's metrics (flattened with dots: these names and ``NAME.*``), never swept keys.
METRIC_NAMES = ("transmissions", "measurements", "ocp_solves", "convergence_time",
                "terminal_entry_time", "cost", "max_constraint_violation", "mean_interval",
                "decision_time", "solve_time", "segments", "soft_constraints")
#: The columns the report needs.
REQUIRED_COLUMNS = ("cell", "status")

_PALETTE = qualitative.Plotly
_CONFIG = {"displaylogo": False, "responsive": True}


def write_report(df_or_dir: pd.DataFrame | str | os.PathLike[str], path: str | os.PathLike[str],
                 *, title: str | None = None, source: str | None = None,
                 keys: Sequence[str] | None = None) -> Path:
    """Write the HTML report of a sweep to ``path`` (one file, viewable offline) and return
    its path.

    Parameters
    ----------
    df_or_dir : DataFrame or path
        The sweep's table (one row per cell), or the sweep's directory (its
        ``results.parquet`` is read with :func:`apmpc.study.load_sweep`).
    path : path
        The HTML file (written whole or not at all).
    title : str, optional
        The report's title (default: "Sweep report: NAME" of the directory).
    source : str, optional
        What the report says the sweep is (default: the directory, or "a table").
    keys : sequence of str, optional
        The swept keys (default: ``df.attrs["swept"]`` when the table records them, as
        :func:`apmpc.study.load_sweep` does, else every column that is neither a fixed column
        nor a metric).

    Raises
    ------
    InputError
        The directory has no readable sweep table, or the table lacks ``cell`` or ``status``.
    """
    if isinstance(df_or_dir, pd.DataFrame):
        df, where = df_or_dir, source or "a table"
    else:
        df, where = _load(df_or_dir), source or os.fspath(df_or_dir)
    text = render_report(df, title=title or f"Sweep report: {_name_of(where)}", source=where,
                         keys=keys)
    write_text_atomic(path, text)
    return Path(path)


def _load(directory: str | os.PathLike[str]) -> pd.DataFrame:
    """The sweep table of ``directory`` (:func:`apmpc.study.store.load_sweep`); a store that
    cannot be read is an InputError naming the directory."""
    try:
        return load_sweep(directory)
    except InputError:
        raise
    except Exception as exc:           # pyarrow: not parquet, truncated; a part not JSON, ...
        raise InputError(f"cannot read the sweep's results: {type(exc).__name__}: "
                         f"{' '.join(str(exc).split())[:200]}",
                         source=os.fspath(directory)) from None


def _name_of(where: str) -> str:
    name = Path(where).name
    return name or where


# ----------------------------------------------------------------------------- the table

def swept_keys(df: pd.DataFrame) -> list[str]:
    """The swept keys of a sweep table: ``df.attrs["swept"]`` when recorded (as
    :func:`apmpc.study.load_sweep` records them), else every column that is neither one of
    :data:`FIXED_COLUMNS` nor a metric (:data:`METRIC_NAMES` and their ``NAME.*`` entries)."""
    recorded = df.attrs.get("swept") if isinstance(df.attrs, dict) else None
    if isinstance(recorded, list | tuple) and recorded:    # [] also when nothing recorded
        return [str(k) for k in recorded if k in df.columns]
    out = []
    for col in df.columns:
        name = str(col)
        if name in FIXED_COLUMNS or name.split(".")[0] in METRIC_NAMES:
            continue
        out.append(name)
    return out


def is_seed(key: str) -> bool:
    """A key that numbers repetitions (its name ends in ``seed``)."""
    return key.lower().rsplit(".", 1)[-1].endswith("seed")


def is_strategy(key: str) -> bool:
    return key == "strategy" or key.endswith(".strategy")


def _check(df: pd.DataFrame) -> pd.DataFrame:
    missing = [c for c in REQUIRED_COLUMNS if c not in df.columns]
    if missing:
        raise InputError(f"not a sweep table: no column {missing[0]!r} (columns: "
                         f"{', '.join(map(str, list(df.columns)[:12]))})", key=missing[0])
    df = df.reset_index(drop=True).copy()
    if "strategy" not in df.columns:
        df["strategy"] = df["controller.strategy"] if "controller.strategy" in df.columns \
            else None
    strat = df["strategy"].astype(object)
    if "controller.strategy" in df.columns:     # failed cells may have no run's name
        strat = strat.where(strat.notna(), df["controller.strategy"].astype(object))
    df["strategy"] = [("?" if _missing(s) else str(s)) for s in strat]
    df["status"] = [("?" if _missing(s) else str(s)) for s in df["status"]]
    return df


def _missing(v: Any) -> bool:
    if v is None:
        return True
    if isinstance(v, float | np.floating):
        return math.isnan(float(v))
    return v is pd.NA or v is pd.NaT


def _number(v: Any) -> float:
    """A metric as a float (missing, None and non-numbers: NaN)."""
    if _missing(v) or isinstance(v, bool | np.bool_):
        return math.nan
    try:
        return float(v)
    except (TypeError, ValueError):
        return math.nan


def _column(df: pd.DataFrame, name: str) -> np.ndarray:
    if name not in df.columns:
        return np.full(len(df), math.nan)
    return np.array([_number(v) for v in df[name]], float)


def _label(v: Any) -> str:
    """A swept value in words (lists as [a, b], numbers to 6 digits)."""
    if isinstance(v, np.ndarray):
        v = v.tolist()
    if isinstance(v, list | tuple):
        return "[" + ", ".join(_label(x) for x in v) + "]"
    if _missing(v):
        return "none"
    if isinstance(v, bool | np.bool_):
        return str(bool(v)).lower()
    if isinstance(v, int | np.integer):
        return str(int(v))
    if isinstance(v, float | np.floating):
        return f"{float(v):.6g}"
    return str(v)


def _numeric_key(values: Iterable[Any]) -> bool:
    vals = [v for v in values if not _missing(v)]
    return bool(vals) and all(isinstance(v, int | float | np.integer | np.floating)
                              and not isinstance(v, bool | np.bool_) for v in vals)


def _strategies(df: pd.DataFrame) -> list[str]:
    return list(dict.fromkeys(df["strategy"]))


def _colors(strategies: Sequence[str]) -> dict[str, str]:
    return {s: _PALETTE[k % len(_PALETTE)] for k, s in enumerate(strategies)}


def pareto_front(transmissions: Sequence[float], cost: Sequence[float]) -> list[int]:
    """The indices of the non-dominated points (fewer transmissions and lower cost: no other
    point is at most as large in both and smaller in one), by increasing transmissions.
    Points with a non-finite coordinate are left out; of equal points the first is kept."""
    tx, c = np.asarray(transmissions, float), np.asarray(cost, float)
    ok = [j for j in range(tx.size) if math.isfinite(tx[j]) and math.isfinite(c[j])]
    ok.sort(key=lambda j: (tx[j], c[j], j))
    front: list[int] = []
    best = math.inf
    for j in ok:
        if c[j] < best:
            front.append(j)
            best = c[j]
    return front


def _cell_text(df: pd.DataFrame, keys: Sequence[str]) -> list[str]:
    """Hover text of every cell: its number and swept values."""
    out = []
    for _, row in df.iterrows():
        parts = [f"cell {_label(row['cell'])}"] + [f"{k} = {_label(row[k])}" for k in keys]
        out.append("<br>".join(html.escape(p) for p in parts))
    return out


# ----------------------------------------------------------------------------- the figures

def _layout(fig: go.Figure, title: str, **kw: Any) -> go.Figure:
    fig.update_layout(title=title, template="plotly_white", height=kw.pop("height", 440),
                      margin={"l": 60, "r": 20, "t": 60, "b": 50}, legend_title_text="strategy",
                      **kw)
    return fig


def _pareto_figure(ok: pd.DataFrame, keys: Sequence[str], colors: dict[str, str]) -> go.Figure:
    fig = go.Figure()
    tx, cost = _column(ok, "transmissions"), _column(ok, "cost")
    text = _cell_text(ok, keys)
    for s in colors:
        idx = [j for j in range(len(ok)) if ok["strategy"].iloc[j] == s]
        if not idx:
            continue
        fig.add_trace(go.Scatter(
            x=tx[idx], y=cost[idx], mode="markers", name=s, legendgroup=s,
            marker={"color": colors[s], "size": 8, "opacity": 0.7},
            text=[text[j] for j in idx], hovertemplate="%{text}<br>transmissions %{x}"
            "<br>cost %{y:.4g}<extra>" + html.escape(s) + "</extra>"))
        front = [idx[j] for j in pareto_front(tx[idx].tolist(), cost[idx].tolist())]
        fig.add_trace(go.Scatter(
            x=tx[front], y=cost[front], mode="lines+markers", name=f"{s}: Pareto front",
            legendgroup=s, showlegend=True, hoverinfo="skip",
            marker={"color": colors[s], "size": 13, "symbol": "circle-open"},
            line={"color": colors[s], "width": 2, "shape": "hv"}))
    return _layout(fig, "Transmissions against cost (lines: each strategy's Pareto front)",
                   xaxis_title="transmissions", yaxis_title="cost")


def _key_figure(ok: pd.DataFrame, key: str, colors: dict[str, str]) -> go.Figure:
    fig = make_subplots(rows=1, cols=2, subplot_titles=("transmissions", "convergence time"),
                        horizontal_spacing=0.1)
    numeric = _numeric_key(ok[key])
    labels = [_label(v) for v in ok[key]]
    if numeric:
        xs = {lab: _number(v) for lab, v in zip(labels, ok[key], strict=True)}
        order = sorted(dict.fromkeys(labels), key=lambda lab: (math.isnan(xs[lab]), xs[lab]))
    else:
        order = sorted(dict.fromkeys(labels))
    for col, metric in ((1, "transmissions"), (2, "convergence_time")):
        values = _column(ok, metric)
        for s in colors:
            med: list[float | None] = []
            lo, hi, xv, note = [], [], [], []
            for lab in order:
                sel = [j for j in range(len(ok)) if labels[j] == lab
                       and ok["strategy"].iloc[j] == s]
                if not sel:
                    continue
                v = values[sel]
                fin = v[np.isfinite(v)]
                xv.append(xs[lab] if numeric else lab)
                if fin.size:
                    m = float(np.median(fin))
                    med.append(m)
                    lo.append(m - float(fin.min()))
                    hi.append(float(fin.max()) - m)
                else:
                    med.append(None)
                    lo.append(0.0)
                    hi.append(0.0)
                note.append(f"{len(sel)} cells" + (f", {len(sel) - fin.size} not reached"
                                                   if fin.size < len(sel) else ""))
            if not xv:
                continue
            fig.add_trace(go.Scatter(
                x=xv, y=med, mode="lines+markers", name=s, legendgroup=s,
                showlegend=col == 1, line={"color": colors[s]},
                error_y={"type": "data", "symmetric": False, "array": hi, "arrayminus": lo,
                         "thickness": 1.2, "width": 4},
                text=note, hovertemplate=html.escape(key) + " = %{x}<br>median %{y:.4g}"
                "<br>%{text}<extra>" + html.escape(s) + "</extra>"), row=1, col=col)
    for col in (1, 2):
        fig.update_xaxes(title_text=key, row=1, col=col,
                         type=None if numeric else "category",
                         categoryorder="array" if not numeric else None,
                         categoryarray=None if numeric else order)
    fig.update_yaxes(title_text="transmissions", row=1, col=1)
    fig.update_yaxes(title_text="convergence time (s)", row=1, col=2)
    return _layout(fig, f"Against {key}: median per strategy and value, bars min-max")


def _interval_figure(ok: pd.DataFrame, colors: dict[str, str]) -> go.Figure:
    fig = go.Figure()
    for s in colors:
        vals: list[float] = []
        for v in ok.loc[ok["strategy"] == s, "intervals"] if "intervals" in ok.columns else []:
            if isinstance(v, np.ndarray | list | tuple):
                vals += [_number(x) for x in v]
        arr = np.asarray(vals, float)
        arr = arr[np.isfinite(arr)]
        fig.add_trace(go.Box(y=arr, name=s, marker_color=colors[s], boxpoints="outliers",
                             hovertemplate="%{y:.4g} s<extra>" + html.escape(s) + "</extra>"))
    return _layout(fig, "Inter-transmission intervals per strategy (every interval of every "
                   "cell)", yaxis_title="interval t_{k+1} - t_k (s)", showlegend=False)


def _violation_figure(ok: pd.DataFrame, keys: Sequence[str],
                      colors: dict[str, str]) -> go.Figure:
    fig = go.Figure()
    viol = _column(ok, "max_constraint_violation")
    text = _cell_text(ok, keys)
    for s in colors:
        idx = [j for j in range(len(ok)) if ok["strategy"].iloc[j] == s]
        fig.add_trace(go.Box(y=viol[idx], name=s, marker_color=colors[s], boxpoints="all",
                             jitter=0.4, pointpos=0, text=[text[j] for j in idx],
                             hovertemplate="%{text}<br>max violation %{y:.4g}<extra>"
                             + html.escape(s) + "</extra>"))
    return _layout(fig, "Largest constraint violation of every cell, per strategy",
                   yaxis_title="max constraint violation", showlegend=False)


# ----------------------------------------------------------------------------- the page

_CSS = """
body { font-family: system-ui, -apple-system, "Segoe UI", sans-serif; margin: 1.5em auto;
       max-width: 1200px; padding: 0 1em; color: #222; }
h1 { margin-bottom: 0.2em; }
.meta { color: #555; margin-top: 0; }
section { margin: 2em 0; }
p.legend { color: #444; max-width: 60em; }
table { border-collapse: collapse; font-size: 0.92em; }
th, td { border: 1px solid #ccc; padding: 0.25em 0.6em; text-align: left;
         vertical-align: top; }
th { background: #f3f3f3; }
td.num { text-align: right; }
"""


def render_report(df: pd.DataFrame, *, title: str = "Sweep report", source: str = "a table",
                  keys: Sequence[str] | None = None) -> str:
    """The report's HTML text (see :func:`write_report`)."""
    total = df.attrs.get("total") if isinstance(df.attrs, dict) else None
    df = _check(df)
    keys = list(keys) if keys is not None else swept_keys(df)
    missing = [k for k in keys if k not in df.columns]
    if missing:
        raise InputError(f"no column {missing[0]!r} in the sweep table", key="keys")
    ok = df[df["status"] == "ok"].reset_index(drop=True)
    failed = df[df["status"] != "ok"].reset_index(drop=True)
    strategies = _strategies(ok) + [s for s in _strategies(df) if s not in _strategies(ok)]
    colors = _colors(strategies)
    plot_keys = [k for k in keys if not is_strategy(k) and not is_seed(k)]
    if "scenario" in df.columns and "scenario" not in keys and \
            len({_label(v) for v in ok["scenario"]}) > 1:
        plot_keys.insert(0, "scenario")
    single = [k for k in plot_keys if len({_label(v) for v in ok[k]}) < 2]
    plot_keys = [k for k in plot_keys if k not in single]
    seeds = [k for k in keys if is_seed(k)]
    not_completed = int(sum(1 for v in ok["completed"] if v is False or v is np.False_)) \
        if "completed" in ok.columns else 0

    sections: list[str] = []
    figures: list[tuple[str, str, go.Figure, str]] = [(
        "pareto", "Transmissions and cost", _pareto_figure(ok, keys, colors),
        "Every completed cell as a point: its number of transmissions against its cost, a "
        "colour per strategy. The line of each strategy joins its Pareto front: the cells "
        "that no other cell of the same strategy beats with both fewer (or as many) "
        "transmissions and a lower cost.")]
    spread = ("the repetitions (" + ", ".join(seeds) + ")" if seeds else "the repetitions")
    for k, key in enumerate(plot_keys):
        figures.append((
            f"key-{k}", f"Against {key}", _key_figure(ok, key, colors),
            f"For each strategy and each value of {key}: the median number of transmissions "
            f"(left) and the median convergence time (right) over the cells with that value "
            f"({spread} and the other swept keys); the bars span their minimum and maximum. "
            "Cells that never converged are left out of the convergence time and counted in "
            "the hover text as \"not reached\"."))
    figures.append((
        "intervals", "Inter-transmission intervals", _interval_figure(ok, colors),
        "The distribution of the intervals t_{k+1} - t_k between consecutive transmissions, "
        "pooled over every completed cell of a strategy (box: quartiles and median; whiskers: "
        "1.5 interquartile ranges; points: outliers)."))
    figures.append((
        "violations", "Constraint violations", _violation_figure(ok, keys, colors),
        "The largest violation of a (hard or soft) box constraint by a sample of the run, one "
        "point per completed cell, per strategy (0: the constraints held at every sample)."))

    first = True
    for ident, heading, fig, legend in figures:
        div = fig.to_html(full_html=False, include_plotlyjs=first, div_id=f"fig-{ident}",
                          config=_CONFIG, include_mathjax=False)
        first = False
        sections.append(f'<section id="{ident}"><h2>{html.escape(heading)}</h2>'
                        f'<p class="legend">{html.escape(legend)}</p>{div}</section>')
    if not plot_keys:
        sections.insert(1, '<section id="keys"><h2>Swept keys</h2><p class="legend">No '
                        "swept key besides the strategy and the seeds takes two values in the "
                        "completed cells: nothing to plot against.</p></section>")

    n_ok, n_failed = len(ok), int((df["status"] == "failed").sum())
    n_other = len(df) - n_ok - n_failed
    counts = (f"{len(df)} cells: {n_ok} ok, {n_failed} failed"
              + (f", {n_other} with another status" if n_other else "")
              + (f"; {not_completed} ok cells did not complete their run" if not_completed
                 else "")
              + (f" ({len(df)} of the sweep's {total} cells have finished)"
                 if isinstance(total, int) and total > len(df) else ""))
    head = (f"<h1>{html.escape(title)}</h1>"
            f'<p class="meta">Sweep: <code>{html.escape(source)}</code>. '
            f'<span id="counts">{html.escape(counts)}</span>. Swept keys: '
            f"{html.escape(', '.join(keys) or 'none')}"
            + (f" ({html.escape(', '.join(single))}: one value in the completed cells, not "
               "plotted against)" if single else "") + ".</p>")
    body = [head, _summary_table(ok, strategies), *sections, _failed_table(failed, keys)]
    return ("<!DOCTYPE html>\n<html lang=\"en\"><head><meta charset=\"utf-8\">"
            f"<title>{html.escape(title)}</title><style>{_CSS}</style></head><body>\n"
            + "\n".join(body) + "\n</body></html>\n")


def _summary_table(ok: pd.DataFrame, strategies: Sequence[str]) -> str:
    rows = []
    for s in strategies:
        sel = ok[ok["strategy"] == s]
        tx, cost = _column(sel, "transmissions"), _column(sel, "cost")
        conv = _column(sel, "convergence_time")
        rows.append("<tr>" + "".join(
            f'<td class="{"num" if j else ""}">{html.escape(v)}</td>' for j, v in enumerate((
                s, str(len(sel)), _median(tx), _median(cost),
                f"{int(np.isfinite(conv).sum())} of {len(sel)}", _median(conv)))) + "</tr>")
    return ('<section id="summary"><h2>Summary per strategy</h2><p class="legend">Medians '
            "over the completed cells of each strategy; converged: cells whose state reached "
            "the convergence radius and stayed there.</p><table><tr><th>strategy</th>"
            "<th>ok cells</th><th>median transmissions</th><th>median cost</th>"
            "<th>converged</th><th>median convergence time (s)</th></tr>"
            + "".join(rows) + "</table></section>")


def _median(v: np.ndarray) -> str:
    fin = v[np.isfinite(v)]
    return f"{float(np.median(fin)):.4g}" if fin.size else "-"


def _failed_table(failed: pd.DataFrame, keys: Sequence[str]) -> str:
    head = '<section id="failed"><h2>Failed cells</h2>'
    if failed.empty:
        return head + '<p class="legend">No failed cells.</p></section>'
    cols = ["cell", *keys, "error"]
    rows = []
    for _, row in failed.iterrows():
        cells = [_label(row["cell"])] + [_label(row[k]) for k in keys]
        err = row["error"] if "error" in failed.columns else None
        cells.append("" if _missing(err) else str(err))
        rows.append("<tr>" + "".join(f"<td>{html.escape(c)}</td>" for c in cells) + "</tr>")
    what = ("1 cell did not produce a run result: its swept values and the error it" if
            len(failed) == 1 else f"{len(failed)} cells did not produce a run result: their "
            "swept values and the error they")
    return (head + f'<p class="legend">{what} stopped with.</p><table><tr>'
            + "".join(f"<th>{html.escape(c)}</th>" for c in cols) + "</tr>"
            + "".join(rows) + "</table></section>")
