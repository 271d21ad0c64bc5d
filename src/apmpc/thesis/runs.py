"""The runs behind the targets: one cache of results by scenario table, and running several
targets with their runs on an executor.

**The cache.**  :func:`run_table` remembers every run for the life of the process, by its
scenario table (as JSON, keys sorted), so that targets sharing a run (a table and its figures,
Fig. 3.10 and Fig. 3.6's sweep) compute it once.

**On an executor** (:func:`run_targets` given one: any object whose ``submit(fn, *args,
priority=p)`` returns a future with ``result()``, e.g. :class:`apmpc.study.engine.Engine`).
Two passes, so that the outputs are the serial path's:

1. *Prefetch.*  Every target runs in a thread of its own with no figures, in the order of
   its declared :attr:`~apmpc.thesis.base.Target.seconds` (the longest first); each run it asks
   for is submitted to the executor (:func:`run_scenario` there) and the thread waits for its
   result.  :func:`run_tables` submits a target's independent runs together (Fig. 4.13's 100,
   the sweeps of Figs. 3.6 and 3.10), at priority 0; a single run, which its target waits for
   before it can go on (a bisection's next step), at priority 1.  A run asked for twice is
   submitted once.  Nothing is submitted speculatively: a bisection's two possible next
   steps, submitted while it waits for the current one, cost a run thrown away at every step,
   and the workers are busy throughout without them (``apmpc reproduce all`` on 2 workers:
   115 s median without them, 155 s with them at 67ccc80, benchmarks/README.md).  One
   thread at a time runs target code (a turn, handed over while a thread waits for a run):
   the parallelism is the executor's, and the targets' own computations (CasADi, the sets) never
   run concurrently.
2. *The serial path.*  In :func:`run_targets`' order, once a target's prefetch has ended, it
   runs again in this thread with the caller's options, exactly as without an executor: every
   run it asks for is now in the cache (a run the prefetch did not ask for runs here), so the
   results, the scenario tables, the figures and the JSON are the serial path's, except the
   wall-clock measurements (decision times, wall times), which were taken in a worker.

A prefetch that raises is ignored: its target raises again, the same way, in pass 2.
"""

from __future__ import annotations

import contextlib
import dataclasses
import json
import threading
from collections.abc import Callable, Iterable, Iterator
from typing import Any, Protocol

from ..loop.result import Result
from .base import Target, TargetOptions, TargetResult, run_target

#: The priority of a run its target waits for alone (a bisection's step), and of a run
#: submitted with others (a sweep): the executor runs the former first.
ALONE, TOGETHER = 1, 0


class Future(Protocol):
    def result(self) -> Any: ...


class Executor(Protocol):
    """What :func:`run_targets` runs the runs on (:class:`apmpc.study.engine.Engine`)."""

    def submit(self, fn: Callable[..., Any], *args: Any, priority: int = 0) -> Future: ...


_RUNS: dict[str, Result] = {}
_PENDING: dict[str, Future] = {}
_GUARD = threading.Lock()                   # _RUNS and _PENDING
_TURN = threading.Lock()                    # who runs target code (module docstring)
_local = threading.local()                  # .executor (prefetch threads), .turn (held)


def run_scenario(table: dict[str, Any]) -> Result:
    """Build and run a scenario table (the task an executor runs)."""
    from ..scenario.loading import scenario_from_dict
    return scenario_from_dict(table, source=f"<{table['name']}>").run()


def _key(table: dict[str, Any]) -> str:
    return json.dumps(table, sort_keys=True)


def _label(table: dict[str, Any], opts: TargetOptions, label: str) -> None:
    """Record ``table`` in ``opts.scenarios`` under ``label`` ("label (2)", ... for another
    table of the same label)."""
    name, k = label, 1
    while name in opts.scenarios and opts.scenarios[name] != table:
        k += 1
        name = f"{label} ({k})"
    opts.scenarios[name] = table


def _submit(key: str, table: dict[str, Any], opts: TargetOptions, label: str,
            priority: int) -> None:
    executor = getattr(_local, "executor", None)
    if executor is None:
        return
    with _GUARD:
        if key in _RUNS or key in _PENDING:
            return
        _PENDING[key] = executor.submit(run_scenario, table, priority=priority)
    if opts.progress is not None:
        opts.progress(label)


@contextlib.contextmanager
def _turn() -> Iterator[None]:
    """Hold the turn to run target code (module docstring)."""
    _TURN.acquire()
    _local.turn = True
    try:
        yield
    finally:
        _local.turn = False
        _TURN.release()


def _wait(key: str, future: Future) -> Result:
    """The result of a submitted run, handing the turn over while waiting for it."""
    held = getattr(_local, "turn", False)
    if held:
        _local.turn = False
        _TURN.release()
    try:
        result = future.result()
    except Exception:                       # the run raised: it runs again where asked
        with _GUARD:
            _PENDING.pop(key, None)
        raise
    finally:
        if held:
            _TURN.acquire()
            _local.turn = True
    with _GUARD:
        _RUNS[key] = result
        _PENDING.pop(key, None)
    return result


def run_table(table: dict[str, Any], opts: TargetOptions, label: str, *,
              priority: int = ALONE) -> Result:
    """Build and run a scenario table, reporting progress, and record it in
    ``opts.scenarios`` under ``label``.  Runs are remembered for the life of the process
    (module docstring); during a prefetch the run is submitted to the executor."""
    _label(table, opts, label)
    key = _key(table)
    _submit(key, table, opts, label, priority)
    with _GUARD:
        done, future = _RUNS.get(key), _PENDING.get(key)
    if done is not None:
        return done
    if future is not None:
        return _wait(key, future)
    if opts.progress is not None:
        opts.progress(label)
    from ..scenario.loading import scenario_from_dict
    result = scenario_from_dict(table, source=f"<{table['name']}>").run(
        progress=opts.run_progress, cancel=opts.cancel)
    with _GUARD:
        _RUNS[key] = result
    return result


def run_tables(runs: Iterable[tuple[dict[str, Any], str]], opts: TargetOptions
               ) -> list[Result]:
    """:func:`run_table` for each (table, label), in order; during a prefetch all of them are
    submitted first, together (they run in parallel)."""
    runs = list(runs)
    for table, label in runs:
        _submit(_key(table), table, opts, label, TOGETHER)
    return [run_table(table, opts, label, priority=TOGETHER) for table, label in runs]


def run_targets(chosen: Iterable[Target], opts: TargetOptions,
                executor: Executor | None = None) -> Iterator[TargetResult]:
    """Each target's result (:func:`~apmpc.thesis.base.run_target`), in order, as it is done;
    with an ``executor``, their runs on it (module docstring), else one after another here.
    ``opts.progress(label)`` is called as each run is submitted ("target: label" during the
    prefetch) or starts."""
    chosen = list(chosen)
    if executor is None:
        for target in chosen:
            yield run_target(target, opts)
        return
    done = {target.name: threading.Event() for target in chosen}

    def prefetch(target: Target) -> None:
        progress = opts.progress
        mine = dataclasses.replace(opts, plots=None, run_progress=None, scenarios={},
                                   progress=None if progress is None else
                                   lambda label: progress(f"{target.name}: {label}"))
        _local.executor = executor
        try:
            with _turn():
                run_target(target, mine)
        except BaseException:            # raised again in the serial pass
            pass
        finally:
            done[target.name].set()

    order = sorted(chosen, key=lambda t: -(t.seconds or 0.0))
    for target in order:
        threading.Thread(target=prefetch, args=(target,), daemon=True,
                         name=f"apmpc-prefetch-{target.name}").start()
    for target in chosen:
        done[target.name].wait()
        with _turn():
            result = run_target(target, opts)
        yield result
