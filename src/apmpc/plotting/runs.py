"""The figures of runs: states, inputs and a certificate's value over time, with the
transmission instants in a strip of their own under them (:func:`apmpc.plotting.plot_run`,
:func:`apmpc.plotting.plot_comparison`, :meth:`Result.plot <apmpc.loop.result.Result.plot>`).

This module draws :class:`~apmpc.loop.result.Result` objects and reads none: the loop layer
(``Result.plot``) calls it without importing the rest of :mod:`apmpc.plotting`, which turns
run results' dicts and JSON files into results (:func:`apmpc.plotting.label_runs`).
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from typing import TYPE_CHECKING

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np

from ..errors import InputError
from . import style
from .style import (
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

    from ..loop.result import Result

#: Height of one state or input panel, inches.
PANEL_HEIGHT = 0.95


def run_figure(result: Result, path: str | os.PathLike[str] | None = None, *,
               state_names: Sequence[str] | None = None,
               input_names: Sequence[str] | None = None,
               state_units: Sequence[str] | None = None,
               input_units: Sequence[str] | None = None, title: str | None = None,
               states: Sequence[int] | None = None, inputs: bool = True,
               certificate: str | None = None) -> Figure:
    """The figure of one run, as :func:`apmpc.plotting.plot_run` takes it (title by default
    "scenario: strategy"); with ``path``, written there too."""
    fig = draw_runs({result.strategy: result}, state_names=state_names,
                    input_names=input_names, state_units=state_units,
                    input_units=input_units,
                    title=title or f"{result.scenario}: {result.strategy}",
                    states=states, inputs=inputs, certificate=certificate)
    if path is not None:
        with paper_style():
            style.save(fig, path)
    return fig


def transmissions(res: Result) -> np.ndarray:
    """The run's distinct transmission instants within its time span."""
    tk = np.array(sorted(set(res.report_times)), float)
    return tk[tk <= res.t[-1] + 1e-9] if res.t.size else tk


def run_labels(res: Result, state_names: Sequence[str] | None = None,
               input_names: Sequence[str] | None = None,
               state_units: Sequence[str] | None = None,
               input_units: Sequence[str] | None = None) -> tuple[list[str], list[str]]:
    """The axis labels of a run's states and inputs: the given names and units, else the
    model's (``settings.state_names``, ``state_units``, ...), else x1.., u1.. without units."""
    n, m = res.x.shape[1], res.u.shape[1]
    s = res.settings
    return (labels(state_names or s.get("state_names"), state_units or s.get("state_units"),
                   n, "x"),
            labels(input_names or s.get("input_names"), input_units or s.get("input_units"),
                   m, "u"))


#: The axis label of a certificate value (:meth:`Result.certificate_values`).
CERTIFICATE_LABELS = {"V": r"$V(x(t_k))$", "gauge": r"$\Psi_S(x(t_k))$",
                      "cost": r"$J^*(x(t_k))$"}


def _certificates(results: Mapping[str, Result], key: str | None
                  ) -> dict[str, tuple[str, np.ndarray, np.ndarray]]:
    """Every run's certificate values (label -> key, t, values); none for ``key`` None, or
    "auto" when no run's certificates carry V, gauge or cost."""
    if key is None:
        return {}
    out = {label: vals for label, res in results.items()
           if (vals := res.certificate_values(key)) is not None}
    if not out and key != "auto":
        raise InputError(f"no decision's certificate carries {key!r} (e.g. V, gauge, cost, "
                         "or \"auto\")", key="certificate")
    return out


def draw_runs(results: Mapping[str, Result], *,
              state_names: Sequence[str] | None = None,
              input_names: Sequence[str] | None = None,
              state_units: Sequence[str] | None = None,
              input_units: Sequence[str] | None = None, title: str | None = None,
              states: Sequence[int] | None = None, inputs: bool = True,
              certificate: str | None = None,
              width: float = TWO_COLUMN, panel_height: float = PANEL_HEIGHT) -> Figure:
    """The figure of :func:`apmpc.plotting.plot_comparison` (same parameters) for runs
    labelled already (label -> :class:`~apmpc.loop.result.Result`), not written."""
    first = next(iter(results.values()))
    n, m = first.x.shape[1], first.u.shape[1]
    for label, res in results.items():
        if res.x.shape[1] != n or res.u.shape[1] != m:
            raise InputError(f"cannot overlay runs of different dimensions: {label!r} has "
                             f"{res.x.shape[1]} states and {res.u.shape[1]} inputs, "
                             f"{next(iter(results))!r} has {n} and {m}", key="results")
    idx = list(range(n)) if states is None else list(states)
    slabels, ulabels = run_labels(first, state_names, input_names, state_units, input_units)
    inputs_idx = list(range(m)) if inputs else []
    certs = _certificates(results, certificate)
    panels = len(idx) + len(inputs_idx) + bool(certs)
    looks = series_styles(list(results))
    with paper_style():
        ratios = [panel_height] * panels + [strip_inches(len(results))]
        height = sum(ratios) + 0.75 + 0.14 * ((len(results) - 1) // 3)
        fig = plt.figure(figsize=(width, height), layout="constrained")
        axes = fig.subplots(panels + 1, 1, sharex=True, height_ratios=ratios, squeeze=False)[:, 0]
        data, strip = list(axes[:-1]), axes[-1]
        handles = []
        for k, (label, res) in enumerate(results.items()):
            color, ls = looks[label]
            z = 2.0 + len(results) - k            # the first run on top
            for a, i in enumerate(idx):
                (line,) = data[a].plot(res.t, res.x[:, i], color=color, linestyle=ls, zorder=z)
                if a == 0:
                    handles.append(line)
            for b, j in enumerate(inputs_idx):
                (line,) = data[len(idx) + b].step(res.t, res.u[:, j], where="post",
                                                  color=color, linestyle=ls, zorder=z)
                if not idx and b == 0:
                    handles.append(line)
            if label in certs:
                _, tc, vc = certs[label]
                (line,) = data[-1].plot(tc, vc, color=color, linestyle=ls, marker=".",
                                        markersize=3.0, zorder=z)
                if not idx and not inputs_idx:
                    handles.append(line)
        for a, i in enumerate(idx):
            data[a].set_ylabel(slabels[i])
        for b, j in enumerate(inputs_idx):
            data[len(idx) + b].set_ylabel(ulabels[j])
        if certs:
            keys = {key for key, _, _ in certs.values()}
            key = keys.pop() if len(keys) == 1 else "certificate"
            data[-1].set_ylabel(CERTIFICATE_LABELS.get(key, key))
            values = np.concatenate([v for _, _, v in certs.values()])
            values = values[np.isfinite(values)]
            if values.size and np.all(values > 0):
                data[-1].set_yscale("log")
        for ax in data:
            ax.set_gid("data")
        fig.align_ylabels(data)
        transmission_strip(strip, [(transmissions(r), *looks[k]) for k, r in results.items()])
        strip.set_xlabel(TIME_LABEL)
        t_end = max(float(r.t[-1]) for r in results.values() if r.t.size) \
            if any(r.t.size for r in results.values()) else 1.0
        strip.set_xlim(0.0, t_end)
        figure_legend(fig, handles, list(results))
        if title:
            fig.suptitle(title)
    return fig
