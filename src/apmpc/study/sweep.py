"""Parameter sweeps: the sweep file, its cells, and running them (serially, or on Dask).

A sweep file names a scenario and the dotted scenario keys to vary::

    name = "loss-study"                     # optional (default: the file's stem)
    scenario = "cart-pendulum.toml"         # relative to this file, example:NAME or thesis:NAME
    unset = ["estimator", "plant.process_noise"]   # optional: dotted keys (or sections) of
                                            # the scenario removed in every cell
    [set]                                   # optional: dotted keys set in every cell
    "simulation.duration" = 10.0
    [grid]                                  # full factorial over dotted scenario keys
    "controller.strategy" = ["periodic", "multiple-discretizations"]
    "channel.loss" = [0.0, 0.1, 0.2]
    [random]                                # optional: n samples, seeded
    n = 50
    seed = 0
    "simulation.x0" = { box = [[-1, 1], [-0.5, 0.5], [-0.2, 0.2], [-0.5, 0.5]] }
    "channel.seed" = { choice = [1, 2, 3] }
    "disturbance.bound" = { uniform = [0.0, 0.01] }
    [strategies]                            # optional: [controller] keys per strategy
    multiple-discretizations = { M = 10 }

**Cells.**  The cells are every point of the grid (the product of the ``[grid]`` lists, the
first key varying slowest) combined with every random sample: cell ``g * n + r`` is grid point
``g`` with sample ``r`` (``n`` samples, or 1 without ``[random]``), so every grid point sees
the same samples.  The samples are drawn once, from ``numpy.random.default_rng(seed)``: for
each sample in turn, each ``[random]`` key in the file's order; ``box`` draws one uniform
number per ``[lo, hi]`` pair (a list, e.g. an initial state), ``uniform`` one number,
``choice`` one of the values.  Keys may be quoted dotted keys (``"channel.loss"``) or TOML's
dotted keys and sub-tables (``channel.loss = [...]``, ``[grid.channel]``); in ``[set]`` a
sub-table sets its entries one by one.  A key given twice (quoted and dotted), or inside
another given key (``channel`` and ``channel.loss``; but a swept key may sit inside a
``[set]`` table), is an error naming both; so is a file with nothing to sweep (no ``[grid]``
list and no ``[random]`` key) or an empty ``[grid]``.  A value repeated in a ``[grid]`` list
is warned about (:attr:`Sweep.warnings`) and runs once.  A sweep expands to at most
:data:`MAX_CELLS` cells unless the file sets ``allow_large = true`` at its top level.

**A cell's scenario** is the scenario's table with, in order: the ``unset`` keys removed
(and those of ``apmpc sweep --unset``; :func:`~apmpc.scenario.overrides.unset_keys`: a
removed key that ``[set]``, ``[grid]`` or ``[random]`` also gives, or that lies inside one
of their keys, is an error, but a given key may sit inside a removed section, which it then
replaces); ``[set]``; the switch to the cell's ``controller.strategy`` if it sweeps one
(the scenario's ``[controller]`` keys that the new strategy does not take are dropped,
:func:`apmpc.scenario.overrides.controller_for`); the ``[strategies]`` keys of the cell's
strategy; the cell's own keys.  Each cell is a full run of that scenario
(:meth:`~apmpc.scenario.loading.Scenario.run`), recorded as one row of the store
(:mod:`apmpc.study.store`); a cell whose scenario is bad input, or whose run raises, is a
*failed* row with the one-line reason, and the sweep goes on.

**Running** (:func:`run_sweep`).  The engine picks the executor
(:mod:`apmpc.study.engine`, whose rule is stated there) unless told: with neither
``serial``, ``workers`` nor ``scheduler``, the first cell runs in this process and its wall
time (or the declared ``cost``, seconds per cell) decides whether the other cells run here,
one after the other, or on a LocalCluster of ``os.cpu_count()`` workers -- serially when the
time the workers would save is at most their start (:data:`~apmpc.study.engine.START_COST_S`),
as for a few short cells -- and, on the workers, how many cells each Dask task runs
(:attr:`SweepOutcome.executor`, :attr:`SweepOutcome.batch`, :attr:`SweepOutcome.reason`).
``serial=True`` runs every cell here, without Dask.  ``workers=N`` (a ``LocalCluster`` of N
processes) or ``scheduler="tcp://HOST:PORT"`` (an existing cluster, used as it is: every worker
needs apmpc and the scenario's files) run every cell on Dask, one per task unless a ``cost``
below :data:`~apmpc.study.engine.TASK_S` batches them.  The LocalCluster's workers have one
thread each, BLAS limited to one thread (``OMP_NUM_THREADS=1`` etc. in the workers'
environment, and threadpoolctl in the task), Dask's statistical profiler off
(:data:`~apmpc.study.engine.WORKER_CONFIG`) and SIGINT ignored (the sweep's process stops
them).  Tasks are submitted with ``client.submit``, ``pure=False``, ``retries=1``; at most a
few tasks per worker thread are in flight and the rest are submitted as tasks finish
(``as_completed``).  Each task returns plain rows; every finished row is written to the store
at once.  A worker that dies (killed, out of memory) makes the scheduler run its tasks again
elsewhere (a finished task whose result died with it too); a task that kills
``distributed.scheduler.allowed-failures`` + 1 workers (default 4) is recorded as failed
(``KilledWorker``; a batch of several cells is first split into one task per cell, so that
only the cell that kills its workers fails), and a task cancelled from outside (a restarted
scheduler) is submitted again twice, then recorded as failed: no cell goes missing from a
sweep that ran to its end.  A script that runs a sweep on the LocalCluster needs the
``if __name__ == "__main__":`` guard (its worker processes are spawned, and import the main
module).

**Stopping.**  ``stop()`` (polled between cells, and every 50 ms on Dask; a
:class:`~apmpc.errors.Cancellation` is also looked at every step of the cell running in this
process) ends the sweep early: nothing more is submitted, the tasks in flight are cancelled,
the cluster is closed, and every finished cell is kept (:attr:`SweepOutcome.interrupted`);
``resume=True`` later runs only the cells without a row.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import time
import uuid
from collections import deque
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, cast

import numpy as np

from .._validation import boolean, file_path, instance, not_below_a_file, positive_int
from ..errors import Cancellation, InputError
from ..scenario import registry
from ..scenario.checks import first_line
from ..scenario.overrides import apply_overrides
from . import store
from ._blas import limit_blas
from .engine import SERIAL, START_COST_S, choose, open_cluster
from .sweep_file import (
    Cell,
    Sweep,
    finite,
    read_sweep,
)

#: How often a task cancelled from outside is submitted again before its cell is failed.
RESUBMISSIONS = 2


# ---------------------------------------------------------------------------------------------
# one cell (runs in a Dask worker, or here with serial=True)

def _requested_strategy(data: dict[str, Any]) -> str | None:
    ctl = data.get("controller")
    name = ctl.get("strategy") if isinstance(ctl, dict) else None
    if name is None:
        return None
    try:
        return registry.lookup(name).name
    except InputError:
        return str(name)


def _scenario_name(data: dict[str, Any], source: str) -> str:
    name = data.get("name")
    return name if isinstance(name, str) else Path(source).stem


def cell_spec(sweep: Sweep, cell: Cell, *, keep_run: bool = False,
              base_data: dict[str, Any] | None = None) -> dict[str, Any]:
    """What :func:`run_cell` needs (plain values, sent to a worker)."""
    return {"cell": cell.index, "values": cell.values,
            "data": sweep.base_data() if base_data is None else base_data,
            "strategies": sweep.strategies, "source": sweep.scenario,
            "base": None if sweep.scenario_base is None else str(sweep.scenario_base),
            "keep_run": keep_run}


#: The entries of a cell's spec (:func:`cell_spec`): the types each holds, and how to say it.
_SPEC_ENTRIES: dict[str, tuple[type | tuple[type, ...], str]] = {
    "values": (dict, "a table of the cell's dotted keys"),
    "data": (dict, "a scenario table"),
    "strategies": (dict, "a table of [controller] keys per strategy"),
    "source": (str, "the scenario's name (a string)"),
    "base": ((str, type(None)), "a directory (a string) or None"),
}


def _check_spec(spec: Any) -> None:
    """InputError naming the entry unless ``spec`` is a cell's spec as :func:`cell_spec`
    makes it."""
    instance(spec, "spec", dict, "a cell's spec (a dict made by cell_spec)")
    positive_int(spec.get("cell"), "spec['cell']", minimum=0)
    for name, (kinds, what) in _SPEC_ENTRIES.items():
        if name not in spec:
            raise InputError(f"is missing; expected {what} (a spec made by cell_spec)",
                             key=f"spec[{name!r}]", source="argument")
        instance(spec[name], f"spec[{name!r}]", kinds, what)
    boolean(spec.get("keep_run", False), "spec['keep_run']")


def run_cell(spec: dict[str, Any], cancel: Cancellation | None = None) -> dict[str, Any]:
    """Build and run one cell's scenario; its row for the store (a plain dict).  Every
    exception of the cell (bad input with its one-line message, or anything else) makes a
    failed row; only a stop request (KeyboardInterrupt, or ``cancel`` requested: the run
    stops at its next step) propagates, and a ``spec`` that is not one :func:`cell_spec`
    makes (a missing entry, a wrong type) is an InputError."""
    from ..loop.metrics import transmission_instants
    from ..scenario.loading import scenario_from_dict
    _check_spec(spec)
    limit_blas()
    t0 = time.perf_counter()
    data = spec["data"]
    row: dict[str, Any] = {"cell": spec["cell"], "status": "ok", "error": None,
                           "wall_time_s": None,
                           **{k: store.store_value(v) for k, v in spec["values"].items()},
                           "scenario": _scenario_name(data, spec["source"]),
                           "strategy": _requested_strategy(data)}
    try:
        data = apply_overrides(data, spec["values"], strategy_keys=spec["strategies"],
                               key=f"cell {spec['cell']}")
        row["scenario"] = _scenario_name(data, spec["source"])
        row["strategy"] = _requested_strategy(data)
        base = None if spec["base"] is None else Path(spec["base"])
        sc = scenario_from_dict(data, source=spec["source"], base=base)
        result = sc.run(cancel=cancel)
        if result.interrupted:
            raise KeyboardInterrupt()
        row["scenario"], row["strategy"] = result.scenario, result.strategy
        row.update(store.flatten(result.metrics))
        instants = transmission_instants(result.report_times, sc.duration)
        row["intervals"] = np.diff(instants).tolist()
        row["completed"] = bool(result.completed)
        row["failures"] = len(result.failures)
        if spec.get("keep_run"):
            row["_run"] = result.to_json()
    except InputError as exc:
        row = _fail(row, exc.one_line(), spec["values"])
    except Exception as exc:
        row = _fail(row, f"{type(exc).__name__}: {first_line(exc)}", spec["values"])
    row["wall_time_s"] = time.perf_counter() - t0
    return row


def _fail(row: dict[str, Any], reason: str, swept: Iterable[str]) -> dict[str, Any]:
    """``row`` as a failed cell's: its first columns, swept values, scenario and strategy,
    the reason, and no metrics."""
    keep = {*store.FIRST, *swept, *store.MIDDLE}
    failed = {k: v for k, v in row.items() if k in keep}
    failed.update(status="failed", error=reason, intervals=None, completed=False,
                  failures=None)
    return failed


def failed_row(spec: dict[str, Any], reason: str) -> dict[str, Any]:
    """The row of a cell that did not return one (its worker died, ...)."""
    data = spec["data"]
    row = {"cell": spec["cell"], "status": "ok", "error": None, "wall_time_s": None,
           **{k: store.store_value(v) for k, v in spec["values"].items()},
           "scenario": _scenario_name(data, spec["source"]),
           "strategy": _requested_strategy(data)}
    return _fail(row, reason, spec["values"])


# ---------------------------------------------------------------------------------------------
# running a sweep


@dataclass
class SweepOutcome:
    """What :func:`run_sweep` did.

    Attributes
    ----------
    out : Path
        The store's directory.
    total : int
        Cells of the sweep.
    ok, failed : int
        Cells with a row, by status (those of earlier runs included, with ``resume``).
    ran : int
        Cells run by this call.
    interrupted : bool
        ``stop()`` ended the sweep early (``total - ok - failed`` cells have no row).
    elapsed_s, startup_s : float
        Wall time of the call, and of starting (or connecting to) the cluster.
    failures : list of (int, str)
        The failed cells and their reasons.
    warnings : list of str
        One line each: the sweep file's (:attr:`Sweep.warnings`), and the unreadable parts a
        resumed sweep removed to run their cells again.
    executor : str
        Where the cells ran: ``"serial"`` (this process) or ``"workers"`` (Dask).
    batch : int
        Cells per Dask task.
    reason : str
        Why (the engine's rule, :func:`apmpc.study.engine.choose`, or the option given).
    """

    out: Path
    total: int
    ok: int = 0
    failed: int = 0
    ran: int = 0
    interrupted: bool = False
    elapsed_s: float = 0.0
    startup_s: float = 0.0
    failures: list[tuple[int, str]] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    executor: str = SERIAL
    batch: int = 1
    reason: str = ""

    @property
    def missing(self) -> int:
        """Cells without a row."""
        return self.total - self.ok - self.failed


def _prepare(sweep: Sweep, out: Path, resume: bool, outcome: SweepOutcome,
             notice: Callable[[str], None]) -> list[Cell]:
    """Check and set up the store's directory; the cells still to run.  With ``resume``, a
    part that cannot be read is removed and its cell runs again (``notice`` says so)."""
    not_below_a_file(out, "--out", directory=True)
    try:
        out.mkdir(parents=True, exist_ok=True)
        (out / store.PARTS).mkdir(exist_ok=True)
        store.write_atomic(out / ".write-test", b"")
        (out / ".write-test").unlink()
    except (OSError, store.StoreError) as exc:
        error = exc.error if isinstance(exc, store.StoreError) else exc
        raise InputError(f"cannot write into directory {str(out)!r}: "
                         f"{error.strerror or error}", key="--out") from None
    manifest = sweep.manifest()
    old = store.read_manifest(out)
    done = store.finished_cells(out)
    if (old is not None or done) and not resume:
        raise InputError(f"{str(out)!r} already holds a sweep ({len(done)} cells done); give "
                         "--resume to complete it, or another --out", key="--out")
    if old is not None and old.get("fingerprint") != manifest["fingerprint"]:
        raise InputError(f"{str(out)!r} holds another sweep ({old.get('sweep')}, "
                         f"{old.get('total')} cells): its scenario, unset, [set], "
                         "[strategies] or cells differ from this one's; give another --out",
                         key="--resume")
    unreadable: list[tuple[Path, str]] = []
    rows = store.read_parts(out, total=outcome.total, unreadable=unreadable)
    store.write_atomic(out / store.SWEEP_FILE, sweep.to_toml().encode("utf-8"))
    store.write_atomic(out / store.CELLS_FILE, json.dumps(manifest, indent=1).encode("utf-8"))
    for path, reason in unreadable:
        store.remove_part(path)
        notice(f"{path}: cannot read this part ({reason}); removed, its cell runs again")
    for row in rows:
        _count(outcome, row)
    finished = {row["cell"] for row in rows}
    return [c for c in sweep.cells() if c.index not in finished]


def _count(outcome: SweepOutcome, row: dict[str, Any]) -> None:
    if row["status"] == "ok":
        outcome.ok += 1
    else:
        outcome.failed += 1
        outcome.failures.append((row["cell"], row["error"]))


def run_sweep(sweep: Sweep | str | os.PathLike[str], out: str | os.PathLike[str], *,
              workers: int | None = None, scheduler: str | None = None, serial: bool = False,
              resume: bool = False, keep_runs: bool = False, cost: float | None = None,
              progress: Callable[[int, int, int], None] | None = None,
              stop: Callable[[], bool] | None = None,
              notice: Callable[[str], None] | None = None) -> SweepOutcome:
    """Run a sweep into the store ``out`` (module docstring; :mod:`apmpc.study.store`).

    Parameters
    ----------
    sweep : Sweep or path
        The sweep (:func:`read_sweep`).
    out : path
        The store's directory (created).  One that already holds a sweep needs ``resume``.
    workers : int, optional
        Processes of the LocalCluster (default ``os.cpu_count()``).
    scheduler : str, optional
        ``tcp://HOST:PORT`` of an existing Dask cluster, used as it is.
    serial : bool
        Run the cells in this process, one after the other, without Dask.  With neither
        ``serial``, ``workers`` nor ``scheduler``, the engine picks (module docstring).
    resume : bool
        Run only the cells without a row (the store must hold the same sweep).
    keep_runs : bool
        Also write each cell's full run result to ``out/runs/CELL.json``.
    cost : float, optional
        The declared wall time of a cell, seconds (else the first cell's, measured): the
        engine's estimate (:func:`apmpc.study.engine.choose`).
    progress : callable, optional
        ``progress(ok, failed, total)``, at the start and whenever a cell finishes.
    stop : callable or Cancellation, optional
        Polled while the sweep runs: True ends it early, keeping the finished cells.  A
        :class:`apmpc.errors.Cancellation` also stops the cell running in this process at
        its next step (a callable is only polled between cells).
    notice : callable, optional
        ``notice(line)`` for each warning as it arises (they are also in
        :attr:`SweepOutcome.warnings`).

    Raises
    ------
    InputError
        Conflicting options, an empty ``out``, one that is a file or holds another sweep (or
        stray parts, :func:`apmpc.study.store.read_parts`), an unreachable scheduler.
    apmpc.study.store.StoreError
        A file of the store could not be written (a full disk, ...): the sweep stops, and
        every cell finished until then keeps its part (``resume`` runs the rest).
    """
    t_start = time.perf_counter()
    instance(sweep, "sweep", (Sweep, str, os.PathLike), "a Sweep (read_sweep) or the path "
             "of a sweep file")
    out = file_path(out, "--out")
    for name, flag in (("serial", serial), ("resume", resume), ("keep_runs", keep_runs)):
        boolean(flag, name)
    for name, hook in (("progress", progress), ("stop", stop), ("notice", notice)):
        if hook is not None:
            instance(hook, name, cast(type, Callable), "a function (or None)")
    if not isinstance(sweep, Sweep):
        sweep = read_sweep(sweep)
    if workers is not None and scheduler is not None:
        raise InputError("give either --workers (a local cluster) or --scheduler (an "
                         "existing one), not both", key="--scheduler")
    if serial and (workers is not None or scheduler is not None):
        raise InputError("--serial runs in this process; it takes no --workers or "
                         "--scheduler", key="--serial")
    if workers is not None:
        workers = positive_int(workers, "--workers")
    if cost is not None and (not finite(cost) or cost < 0):
        raise InputError(f"expected the seconds a cell takes (a number >= 0), got {cost!r}",
                         key="cost")
    if scheduler is not None and (not isinstance(scheduler, str)
                                  or not re.fullmatch(r"[a-z]+://\S+", scheduler)):
        raise InputError(f"expected the address of a Dask scheduler, tcp://HOST:PORT, got "
                         f"{scheduler!r}", key="--scheduler")
    if not out.strip():
        raise InputError("expected a directory, got an empty path (the current directory is "
                         "written as '.')", key="--out")
    out = Path(out)
    outcome = SweepOutcome(out=out, total=len(sweep))

    def warn(line: str) -> None:
        outcome.warnings.append(line)
        if notice is not None:
            notice(line)

    for line in sweep.warnings:
        warn(line)
    pending = _prepare(sweep, out, resume, outcome, warn)
    stop = stop or (lambda: False)
    base = sweep.base_data() if pending else {}
    specs = [cell_spec(sweep, c, keep_run=keep_runs, base_data=base) for c in pending]

    def record(row: dict[str, Any]) -> None:
        run = row.pop("_run", None)
        if run is not None:
            store.write_run(out, row["cell"], run)
        store.write_part(out, row)
        outcome.ran += 1
        _count(outcome, row)
        if progress is not None:
            progress(outcome.ok, outcome.failed, outcome.total)

    if progress is not None:
        progress(outcome.ok, outcome.failed, outcome.total)
    try:
        if specs and serial:
            outcome.reason = "serial=True"
            outcome.interrupted = _run_serial(specs, record, stop)
        elif specs and workers is None and scheduler is None:
            outcome.interrupted = _run_auto(specs, record, stop, cost, outcome)
        elif specs:
            outcome.executor, outcome.reason = "workers", ("--scheduler" if workers is None
                                                           else "--workers")
            if cost is not None:
                outcome.batch = choose(len(specs), cost, workers or 2, 0.0).batch
            outcome.interrupted = _run_dask(specs, record, stop, workers, scheduler, outcome)
    except BaseException:
        with contextlib.suppress(store.StoreError):     # the first failure is the one told
            store.consolidate(out)
        raise
    store.consolidate(out)
    outcome.elapsed_s = time.perf_counter() - t_start
    return outcome


def _run_serial(specs: list[dict[str, Any]], record: Callable[[dict[str, Any]], None],
                stop: Callable[[], bool]) -> bool:
    cancel = stop if isinstance(stop, Cancellation) else None
    for spec in specs:
        if stop():
            return True
        try:
            row = run_cell(spec, cancel)
        except KeyboardInterrupt:
            return True
        record(row)
    return False


def _run_auto(specs: list[dict[str, Any]], record: Callable[[dict[str, Any]], None],
              stop: Callable[[], bool], cost: float | None, outcome: SweepOutcome) -> bool:
    """The engine's choice (module docstring): the first cell here unless ``cost`` is
    declared, then the rest here or on a LocalCluster, batched."""
    if cost is None and len(specs) > 1:
        if stop():
            return True
        t0 = time.perf_counter()
        try:
            row = run_cell(specs[0], stop if isinstance(stop, Cancellation) else None)
        except KeyboardInterrupt:
            return True
        cost = time.perf_counter() - t0
        record(row)
        specs = specs[1:]
    plan = choose(len(specs), 0.0 if cost is None else cost, os.cpu_count() or 1,
                  START_COST_S)
    outcome.executor, outcome.batch, outcome.reason = plan.executor, plan.batch, plan.reason
    if plan.executor == SERIAL:
        return _run_serial(specs, record, stop)
    return _run_dask(specs, record, stop, None, None, outcome)


def run_cells(specs: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """:func:`run_cell` for each spec: one Dask task of a batched sweep."""
    return [run_cell(spec) for spec in specs]


def _reason(exc: BaseException | None) -> str:
    from distributed import KilledWorker
    if isinstance(exc, KilledWorker):
        return (f"KilledWorker: every worker that ran this cell died ({exc}); a cell that "
                "crashes its process (out of memory, a crash in a solver)")
    if exc is None:
        return "the task ended without a result"
    return f"{type(exc).__name__}: {first_line(exc)}"


def _run_dask(specs: list[dict[str, Any]], record: Callable[[dict[str, Any]], None],
              stop: Callable[[], bool], workers: int | None, scheduler: str | None,
              outcome: SweepOutcome) -> bool:
    from distributed import as_completed
    if stop():
        return True
    t0 = time.perf_counter()
    client, cluster = open_cluster(workers, scheduler)
    outcome.startup_s = time.perf_counter() - t0
    token = uuid.uuid4().hex[:8]
    b = outcome.batch
    pending = deque(specs[i:i + b] for i in range(0, len(specs), b))
    running: dict[Any, tuple[list[dict[str, Any]], int]] = {}
    done = as_completed(loop=client.loop)
    interrupted = False
    try:
        threads = sum(w.get("nthreads", 1)
                      for w in client.scheduler_info().get("workers", {}).values())
        window = max(8, 2 * threads)

        def submit(unit: list[dict[str, Any]], attempt: int = 0) -> None:
            cells = "-".join(str(spec["cell"]) for spec in (unit[0], unit[-1])[:len(unit)])
            fut = client.submit(run_cells, unit, pure=False, retries=1,
                                key=f"apmpc-sweep-{token}-cells-{cells}-{attempt}")
            running[fut] = (unit, attempt)
            done.add(fut)

        def collect(fut: Any) -> None:
            unit, attempt = running.pop(fut)
            if fut.status == "finished":
                try:
                    rows = fut.result()
                except Exception as exc:           # the result could not be fetched
                    rows = [failed_row(spec, _reason(exc)) for spec in unit]
            elif fut.status == "cancelled":
                if attempt < RESUBMISSIONS and not stop():
                    submit(unit, attempt + 1)
                    return
                rows = [failed_row(spec, "the task was cancelled by the cluster (a restarted "
                                         "scheduler or a lost connection), "
                                         f"{attempt + 1} times") for spec in unit]
            elif fut.status == "error" and len(unit) > 1 and not stop():
                for spec in unit:                  # one task per cell: only the culprit fails
                    submit([spec])
                return
            elif fut.status == "error":
                try:
                    problem = fut.exception()
                except Exception as err:
                    problem = err
                rows = [failed_row(spec, _reason(problem)) for spec in unit]
            else:       # finished, then lost with its worker before we took it: recomputed
                running[fut] = (unit, attempt)
                done.add(fut)
                return
            for row in rows:
                record(row)

        while pending and len(running) < window:
            submit(pending.popleft())
        while running:
            if stop():
                interrupted = True
                break
            batch = done.next_batch(block=False)
            if not batch:
                time.sleep(0.05)
                continue
            for fut in batch:
                if fut in running:
                    collect(fut)
            while pending and len(running) < window and not stop():
                submit(pending.popleft())
        if pending and not running:
            interrupted = True
    except KeyboardInterrupt:
        interrupted = True
    finally:
        with contextlib.suppress(Exception, KeyboardInterrupt):    # a store not writable
            for fut in [f for f in running if f.status == "finished"]:
                collect(fut)                       # finished while we stopped: kept
        with contextlib.suppress(Exception, KeyboardInterrupt):
            client.cancel(list(running), force=True)
        try:
            client.close()
            if cluster is not None:
                cluster.close()
        except (Exception, KeyboardInterrupt):
            pass
    return interrupted
