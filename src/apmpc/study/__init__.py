"""Studies over many runs: parameter sweeps on Dask distributed (:mod:`apmpc.study.sweep`) and
their results store (:mod:`apmpc.study.store`, read with :func:`load_sweep`).

This layer sits above the scenario files (a sweep varies dotted keys of a scenario) and below
the command line (``apmpc sweep``).  Dask, pyarrow and pandas are imported when a sweep runs
or its results are read, not with the package.
"""

from .store import StoreError, load_sweep
from .sweep import Cell, Sweep, SweepOutcome, read_sweep, run_cell, run_sweep, sweep_from_dict

__all__ = ["Cell", "StoreError", "Sweep", "SweepOutcome", "load_sweep", "read_sweep",
           "run_cell", "run_sweep", "sweep_from_dict"]
