"""Every example, table and figure of the thesis as code: ``apmpc reproduce TARGET``.

A :class:`Target` runs the scenarios behind one table or figure and returns a
:class:`TargetResult` with what the code computed next to what the thesis prints.  Chapters
register their targets when this package is imported.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..errors import InputError
from ..loop.result import Result


@dataclass
class TargetOptions:
    """Where a target may write (``plots``: the figures' directory, None: no figures; their
    format ``format``, "png", "pdf" or "svg").

    ``progress(label)`` is called as each run starts, ``run_progress(t, duration)`` during
    it (the simulated time); ``scenarios`` collects the scenario table of every run of the
    target, by its label (:func:`run_target` puts them in the result's ``settings``)."""

    plots: Path | None = None
    progress: Callable[[str], None] | None = None
    run_progress: Callable[[float, float], None] | None = None
    scenarios: dict[str, Any] = field(default_factory=dict)
    #: the figures' format: a suffix matplotlib writes ("png", "pdf", "svg")
    format: str = "png"

    def figure_path(self, name: str) -> str:
        """The file of figure ``name`` (e.g. "fig-3.11") in ``plots``, in ``format``."""
        if self.plots is None:
            raise ValueError("no plot directory")
        return str(self.plots / f"{name}.{self.format.lstrip('.')}")


@dataclass
class TargetResult:
    """What a reproduction computed.

    ``results`` and ``thesis`` are ``{row: {column: value}}`` for a table (row and column names
    as the thesis prints them), or ``{series: [values]}`` for a figure.  ``notes`` explain
    every choice made where the thesis is ambiguous and every known difference.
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

    def to_dict(self) -> dict[str, Any]:
        return {"target": self.target, "title": self.title, "kind": self.kind,
                "results": self.results, "thesis": self.thesis, "settings": self.settings,
                "notes": self.notes, "figures": self.figures}


@dataclass(frozen=True)
class Target:
    """A reproducible table or figure."""

    name: str
    title: str
    run: Callable[[TargetOptions], TargetResult] = field(repr=False)


_TARGETS: dict[str, Target] = {}


def register_target(name: str, title: str) -> Callable[[Callable[[TargetOptions], TargetResult]],
                                                         Callable[[TargetOptions], TargetResult]]:
    """Decorator registering a reproduction function under ``name``."""
    def deco(fn: Callable[[TargetOptions], TargetResult]) -> Callable[[TargetOptions],
                                                                       TargetResult]:
        _TARGETS[name] = Target(name, title, fn)
        return fn
    return deco


def targets() -> list[Target]:
    """Every registered target, in thesis order."""
    _load()
    return sorted(_TARGETS.values(), key=lambda t: _order(t.name))


def run_target(target: Target, opts: TargetOptions) -> TargetResult:
    """Run one target: its result with the title and, in ``settings["scenarios"]``, the
    scenario table of every run behind it (label: table; each rebuilds its run with
    :func:`apmpc.scenario.loading.scenario_from_dict`), next to the target's own settings."""
    opts.scenarios = {}
    res = target.run(opts)
    res.title = res.title or target.title
    if opts.scenarios:
        res.settings.setdefault("scenarios", dict(opts.scenarios))
    return res


def lookup_target(name: str) -> Target:
    _load()
    if name not in _TARGETS:
        valid = ", ".join(t.name for t in targets())
        raise InputError(f"unknown target {name!r}; valid targets: all, {valid}", key="TARGET")
    return _TARGETS[name]


def _order(name: str) -> tuple:
    kind, _, num = name.partition("-")
    parts = tuple(int(p) if p.isdigit() else 0 for p in num.split("."))
    return (parts, kind)


def _load() -> None:
    from . import chapter3, chapter3_sets, chapter4, chapter5  # noqa: F401  (register targets)
