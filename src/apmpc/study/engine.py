"""The sweep engine's executors, and the rule that picks one.

The engine runs independent tasks (a sweep's cells, :func:`apmpc.study.sweep.run_sweep`; the
counts of ``apmpc capacity``; the runs of ``apmpc reproduce all``,
:func:`apmpc.study.reproduce.reproduce`) either serially in this process or on Dask workers
(a ``LocalCluster`` it starts, :func:`open_cluster`, or an existing scheduler).  An
:class:`Engine` starts its workers at most once, when first needed, and keeps them until it is
closed: every later batch of tasks (the next count of a capacity search, the next target)
finds them running.

**The rule** (:func:`choose`).  For n tasks of an estimated c seconds each, w worker
processes and S the workers' start cost (:data:`START_COST_S` for a LocalCluster not yet
started: the cluster and the workers' first import of apmpc; :data:`CONNECT_COST_S` for a
scheduler not yet connected; 0 once the workers run):

- **serially in this process** when w = 1, n <= 1, or when the time the workers would save,
  n c (1 - 1/w), is at most S;
- otherwise **on the workers, b tasks per Dask task**: b = ceil(:data:`TASK_S` / c), so that a
  short task's overhead (scheduling, transfer: a few ms) stays small against its work, but at
  most ceil(n / (2 w)), so that every worker still gets two Dask tasks or more.

c is declared by the caller (:attr:`apmpc.thesis.Target.seconds` for a target,
``run_sweep(cost=...)``, ``Engine.map(cost=...)``) or measured: the wall time of the first
task, run in this process before deciding (its result is kept).  Once the workers run, a
batch whose cost is not known goes to them one task per Dask task.
"""

from __future__ import annotations

import logging
import math
import os
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any

from .._validation import positive_int, positive_scalar
from ..errors import InputError
from ..scenario.checks import first_line
from ._blas import BLAS_ENV

#: The Dask configuration of the LocalCluster's workers: no statistical profiler (sampling the
#: worker's stack every 10 ms holds the GIL: measured, 25 % more time per cell of Fig. 4.13).
WORKER_CONFIG = {"distributed.worker.profile.enabled": False}
#: The start cost of a LocalCluster of 2 workers on the development machine (2 shared cores),
#: seconds: starting it and the workers' first import of apmpc (issue 29: 8 cells of 0.23 s
#: took 14.6-15.0 s on 2 fresh workers against 4.7-5.2 s serially; 27 s measured under load).
START_COST_S = 12.0
#: The cost of connecting to a running scheduler, seconds.
CONNECT_COST_S = 1.0
#: The least work worth one Dask task, seconds: shorter tasks are batched up to it.
TASK_S = 0.5
#: The executors :func:`choose` picks.
SERIAL, WORKERS = "serial", "workers"


@dataclass(frozen=True)
class Plan:
    """:func:`choose`'s decision: ``executor`` (:data:`SERIAL` or :data:`WORKERS`), the
    tasks per Dask task ``batch``, and why, in one line."""

    executor: str
    batch: int
    reason: str


def choose(tasks: int, cost: float, workers: int, start_cost: float) -> Plan:
    """Serial or on the workers, and how many tasks per Dask task (module docstring).

    Parameters
    ----------
    tasks : int
        Independent tasks to run (n).
    cost : float
        Their estimated wall time each, seconds (c).
    workers : int
        Worker processes (w).
    start_cost : float
        Seconds until the workers run (S): 0 when they already do.

    Raises
    ------
    InputError
        A count that is not a non-negative integer, or a time that is not a number >= 0.
    """
    tasks = positive_int(tasks, "tasks", minimum=0)
    workers = positive_int(workers, "workers")
    cost = positive_scalar(cost, "cost", allow_zero=True)
    start_cost = positive_scalar(start_cost, "start_cost", allow_zero=True)
    work = tasks * cost
    if workers <= 1 or tasks <= 1:
        return Plan(SERIAL, 1, f"{tasks} task{'s' * (tasks != 1)} on {workers} worker"
                               f"{'s' * (workers != 1)}: nothing to share")
    saved = work * (1.0 - 1.0 / workers)
    if saved <= start_cost:
        return Plan(SERIAL, 1, f"{tasks} tasks of {cost:.3g} s: {workers} workers would save "
                               f"{saved:.3g} s, not more than their start ({start_cost:.3g} s)")
    batch = max(1, min(math.ceil(TASK_S / max(cost, 1e-9)), math.ceil(tasks / (2 * workers))))
    return Plan(WORKERS, batch, f"{tasks} tasks of {cost:.3g} s: {workers} workers save "
                                f"{saved:.3g} s against their start ({start_cost:.3g} s); "
                                f"{batch} per Dask task")


def open_cluster(workers: int | None, scheduler: str | None) -> tuple[Any, Any]:
    """(client, cluster we started or None): the existing ``scheduler``, or a LocalCluster of
    ``workers`` processes (default ``os.cpu_count()``), one thread and one BLAS thread each,
    without Dask's profiler, SIGINT ignored in the workers."""
    from distributed import Client, LocalCluster
    if scheduler is not None:
        try:
            return Client(scheduler, timeout="20s", set_as_default=False), None
        except (OSError, TimeoutError, ValueError) as exc:
            raise InputError(f"cannot connect to the Dask scheduler at {scheduler!r}: "
                             f"{first_line(exc)}", key="--scheduler") from None
    import dask
    with dask.config.set(WORKER_CONFIG):    # the nannies pass it on to their workers
        cluster = LocalCluster(n_workers=workers or os.cpu_count() or 1,
                               threads_per_worker=1, processes=True, dashboard_address=None,
                               silence_logs=logging.ERROR, env=dict(BLAS_ENV))
    client = None
    try:
        from ._worker import WorkerSetup
        client = Client(cluster, set_as_default=False)
        client.register_plugin(WorkerSetup())
        return client, cluster
    except BaseException:
        if client is not None:
            client.close()
        cluster.close()
        raise


def run_batch(fn: Callable[[Any], Any], items: list[Any]) -> list[Any]:
    """``[fn(x) for x in items]``: one Dask task of :meth:`Engine.map`."""
    return [fn(x) for x in items]


class Engine:
    """Workers started once, when first needed, and reused until :meth:`close` (or the end
    of a ``with`` block); the rule of the module docstring for each batch of tasks.

    Parameters
    ----------
    workers : int, optional
        Processes of the LocalCluster (default ``os.cpu_count()``); 1: every task in this
        process.
    scheduler : str, optional
        ``tcp://HOST:PORT`` of an existing Dask cluster, used as it is (every batch on it).
    """

    def __init__(self, workers: int | None = None, scheduler: str | None = None):
        if workers is not None and scheduler is not None:
            raise InputError("give either --workers (a local cluster) or --scheduler (an "
                             "existing one), not both", key="--scheduler")
        self.workers, self.scheduler = workers, scheduler
        self.client: Any = None
        self._cluster: Any = None
        #: Wall time of starting (or connecting to) the workers, seconds.
        self.startup_s = 0.0

    @property
    def threads(self) -> int:
        """Worker threads: those of the running cluster, else the ones it would start."""
        if self.client is not None:
            info = self.client.scheduler_info().get("workers", {})
            return sum(w.get("nthreads", 1) for w in info.values()) or 1
        return self.workers or os.cpu_count() or 1

    @property
    def start_cost(self) -> float:
        """S of the rule: 0 once the workers run."""
        if self.client is not None:
            return 0.0
        return CONNECT_COST_S if self.scheduler is not None else START_COST_S

    def plan(self, tasks: int, cost: float) -> Plan:
        """:func:`choose` for this engine (a scheduler given: always on it)."""
        plan = choose(tasks, cost, self.threads, self.start_cost)
        if self.scheduler is not None and plan.executor == SERIAL and tasks:
            return Plan(WORKERS, 1, f"the scheduler {self.scheduler} was given")
        return plan

    def open(self) -> Any:
        """The Dask client, the workers started (or connected to) on the first call."""
        if self.client is None:
            t0 = time.perf_counter()
            self.client, self._cluster = open_cluster(self.workers, self.scheduler)
            self.startup_s = time.perf_counter() - t0
        return self.client

    def submit(self, fn: Callable[..., Any], *args: Any, priority: int = 0) -> Any:
        """``fn(*args)`` on a worker (a Dask future; higher ``priority`` runs first)."""
        return self.open().submit(fn, *args, pure=False, retries=1, priority=priority)

    def map(self, fn: Callable[[Any], Any], items: Iterable[Any], *,
            cost: float | None = None, done: Callable[[int], None] | None = None
            ) -> list[Any]:
        """``[fn(x) for x in items]``, serially here or batched on the workers by the rule
        (``cost``: seconds per item, else measured on the first item, run here, while the
        workers do not run yet).  ``fn`` must be importable by the workers (a module's
        function).  ``done(k)`` after each item (or batch) is done."""
        items = list(items)
        out: list[Any] = []
        if cost is None and self.client is None and len(items) > 1:
            t0 = time.perf_counter()
            out.append(fn(items[0]))
            cost = time.perf_counter() - t0
            if done is not None:
                done(1)
        rest = items[len(out):]
        plan = self.plan(len(rest), TASK_S if cost is None else cost)
        if plan.executor == SERIAL:
            for x in rest:
                out.append(fn(x))
                if done is not None:
                    done(len(out))
            return out
        client = self.open()
        batches = [rest[i:i + plan.batch] for i in range(0, len(rest), plan.batch)]
        futures = [client.submit(run_batch, fn, b, pure=False, retries=1) for b in batches]
        if done is not None:
            from distributed import as_completed
            finished = len(out)
            for fut in as_completed(futures, loop=client.loop):
                finished += len(batches[futures.index(fut)])
                done(finished)
        return out + [r for rows in client.gather(futures) for r in rows]

    def close(self) -> None:
        """Stop the workers this engine started (a given scheduler's keep running)."""
        client, cluster, self.client, self._cluster = self.client, self._cluster, None, None
        try:
            if client is not None:
                client.close()
        finally:
            if cluster is not None:
                cluster.close()

    def __enter__(self) -> Engine:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
