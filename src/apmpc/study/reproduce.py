"""``apmpc reproduce`` on the sweep engine: the thesis's targets with their runs on workers
(:func:`apmpc.thesis.run_targets`), when the engine's rule says the workers pay
(:func:`apmpc.study.engine.choose`, with each target's declared
:attr:`~apmpc.thesis.Target.seconds` as its cost).  The outputs are the serial path's
(:mod:`apmpc.thesis.runs`)."""

from __future__ import annotations

import re
from collections.abc import Generator, Iterable
from typing import Any

from ..thesis import Target, TargetOptions, TargetResult, run_targets
from .engine import SERIAL, Engine, Plan

#: The targets whose values are all wall-clock measurements (decision times): their results and
#: verdicts differ from run to run, serial or not.
TIMED_TARGETS = ("table-3.5",)
#: Keys of wall-clock measurements anywhere in a target's dict.
WALL_CLOCK = re.compile(r"decision_time|wall_time|^seconds$")
_MS = re.compile(r"[-+0-9.e]+( to [-+0-9.e]+)? ms")


def plan_targets(chosen: Iterable[Target], engine: Engine) -> Plan:
    """The engine's rule for these targets: their declared seconds (an undeclared one counts
    as the mean of the declared ones) as the work, shared by their runs."""
    chosen = list(chosen)
    known = [t.seconds for t in chosen if t.seconds is not None]
    fill = sum(known) / len(known) if known else 0.0
    work = sum(t.seconds if t.seconds is not None else fill for t in chosen)
    # the runs are the tasks: a target's work is spread over them, so the rule sees the
    # whole work as one divisible amount (tasks = workers, each a share of it)
    tasks = max(engine.threads, 1)
    return engine.plan(tasks, work / tasks)


def reproduce(chosen: Iterable[Target], opts: TargetOptions, *, engine: Engine | None = None,
              serial: bool = False) -> Generator[TargetResult, None, None]:
    """Each target's result, in order, as :func:`apmpc.thesis.run_targets` gives them: on
    ``engine``'s workers (default: an :class:`~apmpc.study.engine.Engine` of the cores,
    closed at the end) unless ``serial`` or the rule (:func:`plan_targets`) picks this
    process."""
    chosen = list(chosen)
    own = engine is None
    engine = engine or Engine()
    try:
        if serial or plan_targets(chosen, engine).executor == SERIAL:
            yield from run_targets(chosen, opts)
        else:
            yield from run_targets(chosen, opts, engine)
    finally:
        if own:
            engine.close()


def comparable(result: dict[str, Any]) -> dict[str, Any]:
    """A target's dict (:meth:`~apmpc.thesis.TargetResult.to_dict`) without its wall-clock
    measurements, which no two runs share: the keys :data:`WALL_CLOCK` matches, the times in
    milliseconds quoted by a verdict's reason, and the results and verdict of
    :data:`TIMED_TARGETS`.  Two reproductions give the same outputs when these are equal."""
    def strip(x: Any) -> Any:
        if isinstance(x, dict):
            return {k: strip(v) for k, v in x.items() if not WALL_CLOCK.search(str(k))}
        if isinstance(x, list):
            return [strip(v) for v in x]
        return _MS.sub("<ms>", x) if isinstance(x, str) else x

    out = strip(result)
    if result.get("target") in TIMED_TARGETS:
        out["results"] = {row: sorted(cols) for row, cols in result["results"].items()}
        out.pop("verdict", None)
    return out
