"""The targets' common parts: options, results, the registry, and the verdict against the
thesis (re-exported by :mod:`apmpc.thesis`; the chapters import them from here, so that the
package imports its chapters and not the other way round)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import Cancellation
from ..loop.result import Result


@dataclass
class TargetOptions:
    """Where a target may write (``plots``: the figures' directory, None: no figures; their
    format ``format``, "png", "pdf" or "svg").

    ``progress(label)`` is called as each run starts, ``run_progress(t, duration)`` during
    it (the simulated time); ``cancel`` is the job's stop request, which every run of the
    target looks at each step (:class:`apmpc.errors.Cancellation`: once requested, the target
    stops with :class:`apmpc.errors.StopRequested`); ``scenarios`` collects the scenario
    table of every run of the target, by its label (:func:`run_target` puts them in the
    result's ``settings``)."""

    plots: Path | None = None
    progress: Callable[[str], None] | None = None
    run_progress: Callable[[float, float], None] | None = None
    cancel: Cancellation | None = None
    scenarios: dict[str, Any] = field(default_factory=dict)
    #: the figures' format: a suffix matplotlib writes ("png", "pdf", "svg")
    format: str = "png"

    def figure_path(self, name: str) -> str:
        """The file of figure ``name`` (e.g. "fig-3.11") in ``plots``, in ``format``."""
        if self.plots is None:
            raise ValueError("no plot directory")
        return str(self.plots / f"{name}.{self.format.lstrip('.')}")


#: A computed value matches the printed one within this relative difference
#: (docs/reproduction.md explains every larger difference).
MATCH_TOLERANCE = 0.2

#: Where the targets' ``seconds`` were measured: one ``apmpc reproduce all``, targets in
#: :func:`targets` order (a target reuses the runs of the targets before it).
ESTIMATES_MEASURED_ON = "the development machine (2 shared cores, Python 3.11; 2026-12-25)"

#: The verdicts of :func:`judge`.
MATCHES, DIFFERS, NOTHING_PRINTED = "matches", "differs", "nothing printed"


@dataclass
class TargetResult:
    """What a reproduction computed.

    ``results`` and ``thesis`` are ``{row: {column: value}}`` for a table (row and column names
    as the thesis prints them), or ``{series: [values]}`` for a figure.  ``notes`` explain
    every choice made where the thesis is ambiguous and every known difference.

    ``footnotes`` (``{row: {column: reason}}``) say why a cell reads as it does: every time
    "not reached" (None) and every check that did not hold ("0 of 3") has its reason there.
    ``reason`` is the one line the closing summary gives when the target differs from the
    thesis; ``verdict`` is :func:`judge`'s (set by :func:`run_target`), or the target's own for
    a figure whose printed claim is a statement rather than a value.
    """

    target: str
    title: str
    kind: str
    results: dict[str, Any]
    thesis: dict[str, Any]
    settings: dict[str, Any] = field(default_factory=dict)
    notes: list[str] = field(default_factory=list)
    figures: list[str] = field(default_factory=list)
    runs: dict[str, Result] = field(default_factory=dict, repr=False)
    footnotes: dict[str, dict[str, str]] = field(default_factory=dict)
    reason: str | None = None
    verdict: dict[str, Any] = field(default_factory=dict)

    def footnote(self, row: str, column: str, reason: str) -> None:
        """Attach ``reason`` to the computed cell (row, column)."""
        self.footnotes.setdefault(row, {})[column] = reason

    def to_dict(self) -> dict[str, Any]:
        return {"target": self.target, "title": self.title, "kind": self.kind,
                "results": self.results, "thesis": self.thesis, "settings": self.settings,
                "notes": self.notes, "figures": self.figures, "footnotes": self.footnotes,
                "verdict": self.verdict}


@dataclass(frozen=True)
class Target:
    """A reproducible table or figure; ``seconds``: its wall time in ``apmpc reproduce all``
    on the machine of :data:`ESTIMATES_MEASURED_ON` (the ETA's estimate, the sweep engine's
    declared cost, :func:`apmpc.study.reproduce.plan_targets`, and the order of the prefetch,
    :mod:`apmpc.thesis.runs`)."""

    name: str
    title: str
    run: Callable[[TargetOptions], TargetResult] = field(repr=False)
    seconds: float | None = None


_TARGETS: dict[str, Target] = {}


def register_target(name: str, title: str, *, seconds: float | None = None
                    ) -> Callable[[Callable[[TargetOptions], TargetResult]],
                                  Callable[[TargetOptions], TargetResult]]:
    """Decorator registering a reproduction function under ``name``, with its measured wall
    time ``seconds`` (:attr:`Target.seconds`)."""
    def deco(fn: Callable[[TargetOptions], TargetResult]) -> Callable[[TargetOptions],
                                                                       TargetResult]:
        _TARGETS[name] = Target(name, title, fn, seconds)
        return fn
    return deco


def run_target(target: Target, opts: TargetOptions) -> TargetResult:
    """Run one target: its result with the title and, in ``settings["scenarios"]``, the
    scenario table of every run behind it (label: table; each rebuilds its run with
    :func:`apmpc.scenario.loading.scenario_from_dict`), next to the target's own settings."""
    opts.scenarios = {}
    res = target.run(opts)
    res.title = res.title or target.title
    if opts.scenarios:
        res.settings.setdefault("scenarios", dict(opts.scenarios))
    explain_missing(res)
    res.verdict = res.verdict or judge(res)
    return res


def _number(v: Any) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


def judge(res: TargetResult) -> dict[str, Any]:
    """The target's verdict against the thesis: every number the thesis prints (a table's
    cells, next to the first computed row of the same name; a figure's values of the same
    name) compared with the computed one, matching within :data:`MATCH_TOLERANCE`
    (relative).  A printed statement ("decreasing in M") is judged by the target itself
    (:func:`claim`).

    Returns ``{"status": "matches" | "differs" | "nothing printed", "compared": count,
    "differing": [{"row", "column", "computed", "thesis"}], "reason": one line}``; the
    reason of a target that differs is its own (:attr:`TargetResult.reason`), else the
    first differing value."""
    pairs: list[tuple[str, str | None, Any, Any]] = []
    if res.kind == "table":
        for row, cols in res.thesis.items():
            ours: dict[str, Any] = res.results.get(row) or next(
                (v for r, v in res.results.items() if r.split(" [")[0] == row), {})
            if isinstance(cols, dict):
                pairs += [(row, col, ours.get(col), printed) for col, printed in cols.items()
                          if _number(printed)]
    else:
        pairs = [(key, None, res.results.get(key), printed) for key, printed in
                 res.thesis.items() if key in res.results and _number(printed)]
    differing = [{"row": row, "column": col, "computed": ours, "thesis": printed}
                 for row, col, ours, printed in pairs if not _same(ours, printed)]
    if not pairs:
        return {"status": NOTHING_PRINTED, "compared": 0, "differing": [],
                "reason": "a figure: the thesis prints no value to compare"}
    if not differing:
        return {"status": MATCHES, "compared": len(pairs), "differing": [],
                "reason": res.reason or f"every printed value within {MATCH_TOLERANCE:.0%}"}
    first = differing[0]
    where = first["row"] + ("" if first["column"] is None else f", {first['column']}")
    return {"status": DIFFERS, "compared": len(pairs), "differing": differing,
            "reason": res.reason or f"{where} {_show(first['computed'])} against "
                                    f"{_show(first['thesis'])}"}


def claim(holds: bool, reason: str) -> dict[str, Any]:
    """The verdict of a target whose printed result is a statement ("decreasing in M"):
    ``holds`` for the computed values, and why in one line."""
    return {"status": MATCHES if holds else DIFFERS, "compared": 0, "differing": [],
            "reason": reason}


def describe(verdict: dict[str, Any]) -> str:
    """A verdict in one line: "differs (2 of 4 values): why" (of the printed values; "matches:
    why" for a printed statement)."""
    counts = ""
    if verdict["status"] == DIFFERS and verdict["compared"]:
        counts = f" ({len(verdict['differing'])} of {verdict['compared']} values)"
    elif verdict["status"] == MATCHES and verdict["compared"]:
        counts = f" ({verdict['compared']} values)"
    return f"{verdict['status']}{counts}: {verdict['reason']}"


def _same(ours: Any, printed: Any) -> bool:
    if _number(ours) and _number(printed):
        return abs(ours - printed) <= MATCH_TOLERANCE * abs(printed)
    return bool(ours == printed)


def _show(v: Any) -> str:
    return "not reached" if v is None else f"{v:.4g}" if _number(v) else str(v)


def explain_missing(res: TargetResult) -> None:
    """Give every table cell that reads "not reached" (None) a footnote, where the target
    gave none: a time counts against its run's end and radius; a count "until" a time that is
    not reached says so."""
    if res.kind != "table":
        return
    for row, cols in res.results.items():
        if not isinstance(cols, dict):
            continue
        run = res.runs.get(row)
        for col, v in cols.items():
            if v is not None or col in res.footnotes.get(row, {}):
                continue
            res.footnote(row, col, _not_reached(col, run))


def _not_reached(column: str, run: Result | None) -> str:
    """Why a cell of ``column`` is None, from its run where the target has it."""
    low = column.lower()
    if "transmission" in low or "until" in low:
        return "counted until a time that is not reached in the run (the time's note)"
    end = "the end of the run" if run is None or not run.t.size else f"t = {run.t[-1]:g}"
    if "phi" in low:
        return f"x does not enter Phi before {end}"
    if run is None or not run.t.size:
        return f"||x|| does not stay within the convergence radius before {end}"
    radius = run.settings.get("convergence_radius", 1e-3)
    return (f"||x|| does not stay within {radius:g} before {end} (final ||x|| = "
            f"{float(np.linalg.norm(run.x[-1])):.2g})")


def summary(results: list[TargetResult], *, took: str, outputs: list[str]) -> list[str]:
    """The closing lines of ``apmpc reproduce``: how many targets ran in the time ``took``,
    how many match the thesis, which differ (each with its reason in one line: footnotes
    explain the cells) and which have nothing printed to compare, and where the ``outputs``
    are."""
    by = {status: [r for r in results if r.verdict.get("status") == status]
          for status in (MATCHES, DIFFERS, NOTHING_PRINTED)}
    lines = [f"verdict: {len(results)} target{'s' * (len(results) != 1)} run in {took}: "
             f"{len(by[MATCHES])} match the thesis, {len(by[DIFFERS])} differ, "
             f"{len(by[NOTHING_PRINTED])} with nothing to compare"]
    lines += [f"  {r.target}: {describe(r.verdict)}" for r in by[MATCHES] + by[DIFFERS]]
    if by[NOTHING_PRINTED]:
        lines.append("  nothing printed to compare (figures): "
                     + ", ".join(r.target for r in by[NOTHING_PRINTED]))
    lines += [f"  {line}" for line in outputs]
    return lines
