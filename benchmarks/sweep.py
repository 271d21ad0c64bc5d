"""The sweep engine on 2 local Dask workers against the serial run, and its per-cell overhead
against a bare ``Scenario.run`` (issue 14).

1. **Fig. 4.13 as a sweep.**  ``apmpc reproduce fig-4.13`` runs Algorithm 4.2 on Example 4.2
   (the unicycle, ``thesis:example-4.2`` with ``ALG_4_2_EX_4_2``) over [0, 100] for
   N = 1..100: 100 runs that differ in ``controller.N`` only (not in the initial state).  Here
   they are one sweep, ``[set]`` the target's keys and ``[grid] "controller.N" = [1, ...,
   100]``, run (a) serially in this process (``run_sweep(serial=True)``, after one unrecorded
   warm-up run) and (b) on a LocalCluster of 2 worker processes started by the sweep
   (``run_sweep(workers=2)``: the wall time includes starting the cluster and the workers'
   first import of apmpc; the ratio without that start is given too).  Reported: each mode's
   wall time, the per-cell wall times (median, p10, p90, max), the speed-up (target >= 1.7 on
   2 cores), that both tables agree cell for cell (wall times excepted), and that the
   transmissions counted by the sweep are those the target counts (distinct report instants in
   [0, 100]) for N = 1, 50, 100 run directly.  ``--quick``: N = 1..10.
2. **Overhead per cell.**  40 cells of ``example:dc-motor`` over 2 s (a few hundredths of a
   second each) with random initial states: the bare loop (``scenario_from_dict(data).run()``
   per cell, the data prepared beforehand) against the serial engine (the whole
   ``run_sweep(serial=True)``: overrides, rows, a durable part per cell, the manifest and the
   consolidated parquet) and against Dask with one worker process on an existing,
   warmed-up LocalCluster (``run_sweep(scheduler=...)``, connecting excluded): (engine - bare)
   / cells, 3 rounds in alternation, medians and range.

This process runs with one BLAS thread, as the engine's cells and workers do.  The machine has
2 cores shared with whatever else runs (load averages recorded): the numbers are this machine's
on this day; nothing here is asserted.

Run:  ``python benchmarks/sweep.py [--quick]``; results go to benchmarks/results/sweep.json.
"""

from __future__ import annotations

import argparse
import logging
import os
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
from _stats import machine, summary, write_results

from apmpc.scenario.loading import scenario_from_dict
from apmpc.scenario.thesis_examples import ALG_4_2_EX_4_2, example
from apmpc.study import load_sweep, run_sweep, sweep_from_dict
from apmpc.study._blas import limit_blas

WALL = ("wall_time_s", "decision_time.", "solve_time.")


def fig_4_13_sweep(Ns: list[int]) -> Any:
    fixed = {k: v for k, v in ALG_4_2_EX_4_2.items() if k != "controller.N"}
    fixed |= {"simulation.duration": 100.0, "simulation.output_step": 0.05}
    return sweep_from_dict({"name": "fig-4.13", "scenario": "thesis:example-4.2",
                            "set": fixed, "grid": {"controller.N": Ns}},
                           source="<fig-4.13>")


def direct_count(N: int) -> int:
    """The count of ``apmpc reproduce fig-4.13`` for one N."""
    res = scenario_from_dict(example("example-4.2", {
        **ALG_4_2_EX_4_2, "controller.N": N, "simulation.duration": 100.0,
        "simulation.output_step": 0.05})).run()
    return sum(1 for t in set(res.report_times) if t <= 100.0 + 1e-9)


def comparable(frame: pd.DataFrame) -> pd.DataFrame:
    return frame[[c for c in frame.columns if not c.startswith(WALL)]]


def speedup(tmp: Path, Ns: list[int]) -> dict[str, Any]:
    sweep = fig_4_13_sweep(Ns)
    direct_count(1)                                     # warm-up (unrecorded)
    load = [os.getloadavg()]
    serial = run_sweep(sweep, tmp / "serial", serial=True)
    load.append(os.getloadavg())
    dask = run_sweep(sweep, tmp / "dask", workers=2)
    load.append(os.getloadavg())
    a, b = load_sweep(tmp / "serial"), load_sweep(tmp / "dask")
    equal = bool(comparable(a).equals(comparable(b)))
    checks = {N: direct_count(N) for N in (Ns[0], Ns[len(Ns) // 2], Ns[-1])}
    swept = dict(zip(a["controller.N"].astype(int), a["transmissions"].astype(int),
                     strict=True))
    out = {
        "cells": len(sweep),
        "ok": [serial.ok, dask.ok],
        "serial": {"elapsed_s": serial.elapsed_s, "cell_wall_s": summary(a.wall_time_s)},
        "dask_2_workers": {"elapsed_s": dask.elapsed_s, "startup_s": dask.startup_s,
                           "cell_wall_s": summary(b.wall_time_s)},
        "speedup": serial.elapsed_s / dask.elapsed_s,
        "speedup_without_startup": serial.elapsed_s / (dask.elapsed_s - dask.startup_s),
        "tables_agree": equal,
        "transmissions": {"N": a["controller.N"].astype(int).tolist(),
                          "count": a["transmissions"].astype(int).tolist()},
        "direct_counts_match": all(swept[N] == c for N, c in checks.items()),
        "direct_counts": {str(N): c for N, c in checks.items()},
        "load_average": load,
    }
    print(f"fig-4.13, {len(sweep)} cells: serial {serial.elapsed_s:.1f} s, 2 workers "
          f"{dask.elapsed_s:.1f} s (start {dask.startup_s:.1f} s): speed-up "
          f"{out['speedup']:.2f} ({out['speedup_without_startup']:.2f} without the start); "
          f"per cell serial median {a.wall_time_s.median():.2f} s, on a worker "
          f"{b.wall_time_s.median():.2f} s; tables agree: {equal}; counts match the "
          f"target: {out['direct_counts_match']}")
    return out


def overhead(tmp: Path, cells: int = 40, rounds: int = 3) -> dict[str, Any]:
    from distributed import LocalCluster
    sweep = sweep_from_dict({"scenario": "example:dc-motor",
                             "set": {"simulation.duration": 2.0},
                             "random": {"n": cells, "seed": 0,
                                        "simulation.x0": {"box": [[-1, 1], [-0.5, 0.5]]}}},
                            source="<overhead>")
    datas = [sweep.cell_data(c) for c in sweep.cells()]
    bare, serial, dask = [], [], []
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=True,
                      dashboard_address=None, silence_logs=logging.ERROR) as cluster:
        run_sweep(sweep_from_dict({"scenario": "example:dc-motor",
                                   "set": {"simulation.duration": 0.5}}, source="<warm>"),
                  tmp / "warm", scheduler=cluster.scheduler_address)
        for r in range(rounds):
            t0 = time.perf_counter()
            for data in datas:
                scenario_from_dict(data, source="example:dc-motor").run()
            bare.append(time.perf_counter() - t0)
            o = run_sweep(sweep, tmp / f"serial-{r}", serial=True)
            serial.append(o.elapsed_s)
            o = run_sweep(sweep, tmp / f"dask-{r}", scheduler=cluster.scheduler_address)
            dask.append(o.elapsed_s - o.startup_s)
    per = {"bare_cell_s": [b / cells for b in bare],
           "serial_overhead_per_cell_s": [(s - b) / cells for s, b in zip(serial, bare,
                                                                          strict=True)],
           "dask_1_worker_overhead_per_cell_s": [(d - b) / cells for d, b in zip(
               dask, bare, strict=True)]}
    out = {"cells": cells, "rounds": rounds, "bare_total_s": bare, "serial_total_s": serial,
           "dask_1_worker_total_s": dask,
           **{k: {"median": float(np.median(v)), "min": float(min(v)), "max": float(max(v))}
              for k, v in per.items()}}
    print(f"overhead per cell ({cells} cells of {1e3 * out['bare_cell_s']['median']:.0f} ms): "
          f"serial engine {1e3 * out['serial_overhead_per_cell_s']['median']:.1f} ms, Dask "
          f"(1 worker) {1e3 * out['dask_1_worker_overhead_per_cell_s']['median']:.1f} ms")
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--quick", action="store_true", help="N = 1..10 for the speed-up")
    args = ap.parse_args()
    limit_blas()                # one BLAS thread here too, as in the engine's cells and workers
    Ns = list(range(1, 11 if args.quick else 101))
    with tempfile.TemporaryDirectory(prefix="apmpc-sweep-bench-") as tmp:
        results = {"machine": machine(), "quick": args.quick,
                   "fig_4_13": speedup(Path(tmp), Ns), "overhead": overhead(Path(tmp))}
    write_results("sweep", results)


if __name__ == "__main__":
    main()
