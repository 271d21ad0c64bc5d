"""Start-up (issue 29): ``import apmpc`` leaves the heavy optional packages to the code paths
that use them (a structural check of ``sys.modules`` in a fresh interpreter; the times
themselves are measured in benchmarks/import_time.py, never asserted)."""

from __future__ import annotations

import subprocess
import sys

import pytest

#: Imported only where used: each costs from 0.1 s to over a second to import.
DEFERRED = ("scipy.signal", "scipy.stats", "scipy.optimize", "scipy.integrate", "scipy.spatial",
            "dask", "pandas", "pyarrow", "plotly", "matplotlib")


def _loaded_after(code: str) -> set[str]:
    probe = (f"import sys; {code}; print(' '.join(m for m in {DEFERRED!r} "
             "if m in sys.modules))")
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True,
                         check=True, timeout=120)
    return set(out.stdout.split())


def test_import_apmpc_leaves_the_heavy_packages_unimported() -> None:
    assert _loaded_after("import apmpc") == set()


def test_the_command_line_module_leaves_them_unimported_too() -> None:
    """``apmpc --version`` and every command pay at least ``import apmpc.cli``."""
    assert _loaded_after("import apmpc.cli") == set()


def test_a_deferred_function_imports_its_package_on_first_call() -> None:
    """``apmpc.numerics._lazy.lazy`` binds a function whose package is imported at its first
    call, and the call returns the function's own result."""
    probe = ("import sys; from apmpc.numerics._lazy import lazy; "
             "f = lazy('scipy.optimize', 'brentq'); before = 'scipy.optimize' in sys.modules; "
             "root = f(lambda x: x * x - 2.0, 0.0, 2.0, xtol=1e-14); "
             "print(before, 'scipy.optimize' in sys.modules, repr(root), f.__name__)")
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True,
                         check=True, timeout=120).stdout.split()
    assert out[:2] == ["False", "True"]
    assert float(out[2]) == pytest.approx(2.0 ** 0.5, abs=1e-12)
    assert out[3] == "brentq"
