"""Functions of heavy scipy subpackages, imported on their first call.

``import apmpc`` imports only what building and running a loop needs at once: scipy.optimize,
scipy.integrate (which imports scipy.optimize and scipy.spatial), scipy.signal and scipy.stats
take up to a second or more together to import and are needed by few code paths, so the
modules that use one of their functions bind it here instead::

    brentq = lazy("scipy.optimize", "brentq")

and the subpackage is imported when ``brentq`` is first called (later calls cost a lookup in
``sys.modules``).  ``tests/test_import_time.py`` checks which subpackages ``import apmpc``
leaves out.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from typing import Any


def lazy(module: str, name: str) -> Callable[..., Any]:
    """A function that calls ``module.name``, importing ``module`` on the first call."""

    def call(*args: Any, **kwargs: Any) -> Any:
        return getattr(importlib.import_module(module), name)(*args, **kwargs)

    call.__name__ = call.__qualname__ = name
    call.__doc__ = f"{module}.{name}, imported on its first call (see apmpc.numerics._lazy)."
    return call
