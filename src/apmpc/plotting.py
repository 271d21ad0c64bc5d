"""matplotlib figures of runs: states, inputs, and a mark at every transmission; many loops on
one medium; the loops that fit on a channel."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from .errors import InputError
from .loop.many_loops import NetworkRun
from .loop.result import Result

_COLORS = ("tab:blue", "tab:red", "tab:green", "tab:orange", "tab:purple", "tab:brown")
_STYLES = ("-", ":", "--", "-.")


def plot_run(result: Result, path: str, *, state_names: Sequence[str] | None = None,
             input_names: Sequence[str] | None = None, title: str | None = None) -> None:
    """States and inputs of one run; a tick on the time axis at every transmission t_k.  The
    axes are labelled with ``state_names`` and ``input_names``, by default the model's (as
    recorded in ``result.settings``)."""
    plot_comparison({result.strategy: result}, path, state_names=state_names,
                    input_names=input_names, title=title or f"{result.scenario}: "
                    f"{result.strategy}")


def plot_comparison(results: Mapping[str, Result | Mapping[str, Any]], path: str, *,
                    state_names: Sequence[str] | None = None,
                    input_names: Sequence[str] | None = None, title: str | None = None,
                    states: Sequence[int] | None = None) -> None:
    """Several runs overlaid (the thesis's blue solid / red dotted figures); axes labelled as
    :func:`plot_run`'s, by default with the first run's model's names.

    ``results`` maps a label to a :class:`Result` (e.g. one loaded with
    :meth:`Result.from_json`) or to a run result's dict (``to_dict()``, or its JSON parsed),
    which is read with :meth:`Result.from_dict`.  The runs must have the same numbers of
    states and inputs (InputError otherwise)."""
    results = {label: res if isinstance(res, Result) else Result.from_dict(res, source=label)
               for label, res in results.items()}
    if not results:
        raise InputError("expected at least one run to plot", key="results")
    first = next(iter(results.values()))
    n, m = first.x.shape[1], first.u.shape[1]
    for label, res in results.items():
        if res.x.shape[1] != n or res.u.shape[1] != m:
            raise InputError(f"cannot overlay runs of different dimensions: {label!r} has "
                             f"{res.x.shape[1]} states and {res.u.shape[1]} inputs, "
                             f"{next(iter(results))!r} has {n} and {m}", key="results")
    idx = list(range(n)) if states is None else list(states)
    snames = list(state_names or first.settings.get("state_names")
                  or [f"x{i + 1}" for i in range(n)])
    unames = list(input_names or first.settings.get("input_names")
                  or [f"u{j + 1}" for j in range(m)])
    rows = len(idx) + m
    fig, axes = plt.subplots(rows, 1, figsize=(8, 1.9 * rows + 0.6), sharex=True,
                             squeeze=False)
    axes = axes[:, 0]
    for k, (label, res) in enumerate(results.items()):
        color, style = _COLORS[k % len(_COLORS)], _STYLES[k % len(_STYLES)]
        for a, i in enumerate(idx):
            axes[a].plot(res.t, res.x[:, i], style, color=color, lw=1.3,
                         label=label if a == 0 else None)
        for j in range(m):
            axes[len(idx) + j].step(res.t, res.u[:, j], where="post", ls=style, color=color,
                                    lw=1.2, label=label if not idx and j == 0 else None)
        tk = np.asarray(res.report_times)
        tk = tk[tk <= res.t[-1] + 1e-9] if res.t.size else tk
        for ax in axes:
            ax.plot(tk, np.full_like(tk, 0.06 * k), "|", color=color, ms=7, mew=1.0,
                    transform=ax.get_xaxis_transform(), clip_on=False)
    for a, i in enumerate(idx):
        axes[a].set_ylabel(snames[i])
    for j in range(m):
        axes[len(idx) + j].set_ylabel(unames[j])
    for ax in axes:
        ax.grid(True, alpha=0.3)
    axes[-1].set_xlabel("time t (ticks at the bottom: transmission instants t_k, a row per run)")
    axes[0].legend(loc="upper right", fontsize=8)
    if title:
        fig.suptitle(title)
    _save(fig, path)


def plot_series(x: Sequence[float], series: Mapping[str, Sequence[float]], path: str, *,
                xlabel: str, ylabel: str, title: str | None = None, bars: bool = False,
                log: bool = False) -> None:
    """A figure of one or more series against a parameter (Figs. 3.6, 3.10, 4.13, ...)."""
    fig, ax = plt.subplots(figsize=(7, 3.6))
    xs = np.asarray(x, float)
    width = 0.8 * (np.min(np.diff(xs)) if xs.size > 1 else 1.0) / max(len(series), 1)
    for k, (label, ys) in enumerate(series.items()):
        if bars:
            ax.bar(xs + (k - (len(series) - 1) / 2) * width, ys, width=width, label=label,
                   color=_COLORS[k % len(_COLORS)])
        else:
            ax.plot(xs, ys, "o-", color=_COLORS[k % len(_COLORS)], label=label)
    ax.set_xlabel(xlabel)
    ax.set_ylabel(ylabel)
    if log:
        ax.set_yscale("log")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    if title:
        ax.set_title(title)
    _save(fig, path)


def plot_sets(sets: Mapping[str, object], path: str, *, outer: object | None = None,
              title: str | None = None, state_names: Sequence[str] | None = None) -> None:
    """Nested polytopes (Fig. 3.11): filled in 2-D; for n > 2 the projections onto
    (x1, x2) and (x3, x4).  The axes are labelled with ``state_names`` (default x1, x2,
    ...)."""
    first = next(iter(sets.values()))
    n = first.dim  # type: ignore[attr-defined]
    pairs = [(0, 1)] if n == 2 else [(0, 1), (2, 3)] if n >= 4 else [(0, 1), (1, 2)]
    fig, axes = plt.subplots(1, len(pairs), figsize=(5.2 * len(pairs), 4.6), squeeze=False)
    blues = plt.cm.Blues(np.linspace(0.35, 0.85, max(len(sets), 1)))
    for ax, (a, b) in zip(axes[0], pairs, strict=True):
        if outer is not None:
            _shadow(outer, n, a, b).plot(ax, color="0.85", label="X")  # type: ignore[attr-defined]
        for (label, P), color in zip(sets.items(), blues, strict=True):
            _shadow(P, n, a, b).plot(ax, color=color, alpha=0.9,  # type: ignore[attr-defined]
                                     label=label)
        ax.set_xlabel(state_names[a] if state_names else f"x{a + 1}")
        ax.set_ylabel(state_names[b] if state_names else f"x{b + 1}")
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8)
    if title:
        fig.suptitle(title)
    _save(fig, path)


def _shadow(P: object, n: int, a: int, b: int) -> object:
    """P itself in 2-D, else its projection onto (x_a, x_b)."""
    return P if n == 2 else P.project([a, b], method="vertices")  # type: ignore[attr-defined]


def plot_vehicle_path(results: Mapping[str, Result], path: str, *, title: str | None = None
                      ) -> None:
    """Paths of a unicycle in the plane (Figs. 4.9, 4.11, 4.12, 5.7): a triangle at every
    transmission, pointing along the heading."""
    fig, ax = plt.subplots(figsize=(6.4, 5.6))
    for k, (label, res) in enumerate(results.items()):
        color, style = _COLORS[k % len(_COLORS)], _STYLES[k % len(_STYLES)]
        ax.plot(res.x[:, 0], res.x[:, 1], style, color=color, lw=1.2, label=label)
        tk = np.array(sorted(set(res.report_times)))
        idx = np.clip(np.searchsorted(res.t, tk), 0, res.t.size - 1)
        for j in idx:
            x, y, th = res.x[j]
            ax.plot(x, y, marker=(3, 0, np.degrees(th) - 90.0), ms=10, color=color,
                    mfc="none", mew=1.2)
    ax.plot(0, 0, "k+", ms=12)
    ax.set_xlabel("x")
    ax.set_ylabel("y")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    if title:
        ax.set_title(title)
    _save(fig, path)


def plot_network(run: NetworkRun, path: str, *, title: str | None = None) -> None:
    """Several loops on one shared medium: every loop's distance to its target
    ||x - x_s|| with a tick at each of its transmissions (a row of ticks per loop, below the
    axes), and the medium's utilisation per second (1 = the capacity)."""
    results = run.results
    fig, (ax, ax_u) = plt.subplots(2, 1, figsize=(8, 6.4), sharex=True,
                                   gridspec_kw={"height_ratios": [3, 1]})
    rows = len(results)
    for k, res in enumerate(results):
        color = _COLORS[k % len(_COLORS)]
        target = np.array([res_target if (res_target := _target_at(res, t)) is not None
                           else np.zeros(res.x.shape[1]) for t in res.t]) if res.t.size else \
            np.zeros((0, res.x.shape[1]))
        ax.semilogy(res.t, np.maximum(np.linalg.norm(res.x - target, axis=1), 1e-12),
                    color=color, lw=0.9, alpha=0.8)
        tk = np.asarray(res.report_times)
        ax.plot(tk, np.full_like(tk, -0.04 - 0.5 * k / max(rows, 1)), "|", color=color, ms=3,
                mew=0.8, transform=ax.get_xaxis_transform(), clip_on=False)
    ax.set_ylabel("||x - x_s||")
    ax.grid(True, alpha=0.3, which="both")
    ax.set_title(title or f"{rows} loops on one channel ({run.channel.get('mac', '')}, "
                 f"{run.channel['capacity']:g} B/s)", fontsize=10)
    util = run.channel["utilisation"]
    ax_u.step(np.r_[util["t"], util["t"][-1] + util["bin"]], np.r_[util["busy"],
                                                                    util["busy"][-1]],
              where="post", color="black", lw=1.0)
    ax_u.axhline(1.0, color="tab:red", ls=":", lw=1.0)
    ax_u.set_ylim(0, 1.1)
    ax_u.set_ylabel("utilisation")
    ax_u.set_xlabel("time t (ticks under the upper axes: each loop's transmissions, a row "
                    "per loop)")
    ax_u.grid(True, alpha=0.3)
    _save(fig, path)


def _target_at(res: Result, t: float) -> Any:
    """x_s at t of a run that tracked setpoints (``metrics.segments``), else None."""
    for seg in reversed(res.metrics.get("segments") or []):
        if t >= seg["t_start"] - 1e-9:
            return np.asarray(seg["x_s"], float)
    return None


def plot_capacity(fits: Mapping[str, int], path: str, *, title: str | None = None,
                  reference: str | None = "periodic") -> None:
    """Loops that fit on one channel, one bar per strategy, each labelled with its count and
    its ratio to ``reference`` (when that strategy is among them and fits at least one)."""
    names = list(fits)
    fig, ax = plt.subplots(figsize=(max(4.5, 1.5 * len(names) + 1.5), 3.8))
    bars = ax.bar(range(len(names)), [fits[n] for n in names],
                  color=[_COLORS[k % len(_COLORS)] for k in range(len(names))])
    base = fits.get(reference) if reference is not None else None
    for bar, name in zip(bars, names, strict=True):
        label = f"{fits[name]}"
        if base and name != reference:
            label += f"\n({fits[name] / base:.1f}x)"
        ax.annotate(label, (bar.get_x() + bar.get_width() / 2, bar.get_height()),
                    ha="center", va="bottom", fontsize=9)
    ax.set_xticks(range(len(names)), names, rotation=15, ha="right", fontsize=9)
    ax.set_ylabel("loops that fit")
    ax.set_ylim(0, max(fits.values(), default=1) * 1.25 + 1)
    ax.grid(True, axis="y", alpha=0.3)
    if title:
        ax.set_title(title, fontsize=10)
    _save(fig, path)


def _save(fig: Any, path: str) -> None:
    """Lay out, write the PNG and free the figure."""
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
