"""Helpers shared by the reproduction targets."""

from __future__ import annotations

from typing import Any

from ..scenario import scenario_from_dict
from ..simulate import Result
from . import TargetOptions


def run_table(table: dict[str, Any], opts: TargetOptions, label: str) -> Result:
    """Build and run a scenario table, reporting progress."""
    if opts.progress is not None:
        opts.progress(label)
    return scenario_from_dict(table, source=f"<{table['name']}>").run()


def transmissions_until(result: Result, t_end: float | None) -> int | None:
    """Transmission instants t_k <= t_end (the thesis's "until the state converges")."""
    if t_end is None:
        return None
    return sum(1 for t in sorted(set(result.report_times)) if t <= t_end + 1e-9)


def round_or_none(v: float | None, digits: int = 2) -> float | None:
    return None if v is None else round(float(v), digits)
