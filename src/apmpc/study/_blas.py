"""One BLAS thread per process, for the sweep engine's tasks and workers (the matrices are
small, and idle BLAS threads spin whole cores)."""

from __future__ import annotations

#: The environment of the workers of a LocalCluster: one BLAS thread each.
BLAS_ENV = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1",
            "BLIS_NUM_THREADS": "1", "VECLIB_MAXIMUM_THREADS": "1", "NUMEXPR_NUM_THREADS": "1"}

_LIMITED = False


def limit_blas() -> None:
    """One BLAS thread in this process (once)."""
    global _LIMITED
    if not _LIMITED:
        from threadpoolctl import threadpool_limits
        threadpool_limits(limits=1, user_api="blas")
        _LIMITED = True
