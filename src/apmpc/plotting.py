"""matplotlib figures of runs: states, inputs, and a mark at every transmission."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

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


def plot_comparison(results: Mapping[str, Result], path: str, *,
                    state_names: Sequence[str] | None = None,
                    input_names: Sequence[str] | None = None, title: str | None = None,
                    states: Sequence[int] | None = None) -> None:
    """Several runs overlaid (the thesis's blue solid / red dotted figures); axes labelled as
    :func:`plot_run`'s, by default with the first run's model's names."""
    first = next(iter(results.values()))
    n, m = first.x.shape[1], first.u.shape[1]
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


def _save(fig: Any, path: str) -> None:
    """Lay out, write the PNG and free the figure."""
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
