"""Studies over many runs: parameter sweeps (:mod:`apmpc.study.sweep`) and their results store
(:mod:`apmpc.study.store`, read with :func:`load_sweep`), on the sweep engine, which runs
independent tasks serially or on Dask workers, whichever pays (:mod:`apmpc.study.engine`),
and ``apmpc reproduce`` on it (:mod:`apmpc.study.reproduce`).

This layer sits above the scenario files (a sweep varies dotted keys of a scenario) and below
the command line (``apmpc sweep``).  Dask, pyarrow and pandas are imported when a sweep runs
or its results are read, not with the package.
"""

from .engine import Engine, Plan, choose
from .reproduce import reproduce
from .store import StoreError, load_sweep
from .sweep import SweepOutcome, run_cell, run_sweep
from .sweep_file import Cell, Sweep, read_sweep, sweep_from_dict

__all__ = ["Cell", "Engine", "Plan", "StoreError", "Sweep", "SweepOutcome", "choose",
           "load_sweep", "read_sweep", "reproduce", "run_cell", "run_sweep", "sweep_from_dict"]
