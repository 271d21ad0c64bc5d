"""Every example, table and figure of the thesis as code: ``apmpc reproduce TARGET``.

A :class:`Target` runs the scenarios behind one table or figure and returns a
:class:`TargetResult` with what the code computed next to what the thesis prints.  Chapters
register their targets when :func:`targets` or :func:`lookup_target` is first called (they
import :mod:`apmpc.thesis.base`, never this package).  :func:`run_targets` runs several
targets, their runs on an executor when given one (:mod:`apmpc.thesis.runs`).
"""

from __future__ import annotations

from typing import Any

from ..errors import InputError
from .base import (
    _TARGETS,
    DIFFERS,
    ESTIMATES_MEASURED_ON,
    MATCH_TOLERANCE,
    MATCHES,
    NOTHING_PRINTED,
    Target,
    TargetOptions,
    TargetResult,
    claim,
    describe,
    explain_missing,
    judge,
    register_target,
    run_target,
    summary,
)
from .runs import Executor, run_targets

__all__ = ["DIFFERS", "ESTIMATES_MEASURED_ON", "MATCHES", "MATCH_TOLERANCE", "NOTHING_PRINTED",
           "Executor", "Target", "TargetOptions", "TargetResult", "claim", "describe",
           "explain_missing", "judge", "lookup_target", "register_target", "run_target",
           "run_targets", "summary", "targets"]


def targets() -> list[Target]:
    """Every registered target, in thesis order."""
    _load()
    return sorted(_TARGETS.values(), key=lambda t: _order(t.name))


def lookup_target(name: str) -> Target:
    _load()
    if name not in _TARGETS:
        valid = ", ".join(t.name for t in targets())
        raise InputError(f"unknown target {name!r}; valid targets: all, {valid}", key="TARGET")
    return _TARGETS[name]


def _order(name: str) -> tuple[Any, ...]:
    kind, _, num = name.partition("-")
    parts = tuple(int(p) if p.isdigit() else 0 for p in num.split("."))
    return (parts, kind)


def _load() -> None:
    from . import chapter3, chapter3_sets, chapter4, chapter5  # noqa: F401  (register targets)
