"""The worker plugin of the LocalCluster a sweep starts (imported only when a sweep runs on
Dask: it needs ``distributed``)."""

from __future__ import annotations

import signal
import threading
from typing import Any

from distributed import WorkerPlugin

from ._blas import limit_blas


class WorkerSetup(WorkerPlugin):
    """One BLAS thread, and SIGINT ignored: a Ctrl-C at the terminal reaches the whole process
    group, and the sweep's own process stops its workers (they are not to die first, each with
    a traceback)."""

    name = "apmpc-sweep-worker-setup"
    idempotent = True

    def setup(self, worker: Any) -> None:
        limit_blas()
        if threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGINT, signal.SIG_IGN)
