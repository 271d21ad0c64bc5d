"""Start-up (issue 29): ``import apmpc`` leaves the heavy optional packages to the code paths
that use them, binds its public names on first use (PEP 562), and ``apmpc --version`` imports
no numerical layer (structural checks of what a fresh interpreter imports; the times
themselves are measured in benchmarks/import_time.py, never asserted)."""

from __future__ import annotations

import ast
import importlib
import importlib.metadata
import pkgutil
import subprocess
import sys
from pathlib import Path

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


#: What ``apmpc --version`` must not import: the numerical stack and the library's layers (the
#: version path needs typer, rich, apmpc.cli and apmpc.errors only).
NOT_FOR_THE_VERSION = ("numpy", "scipy", "casadi", "daqp", "apmpc.loop", "apmpc.models",
                       "apmpc.numerics", "apmpc.ocp", "apmpc.scenario", "apmpc.sets",
                       "apmpc.strategies", "apmpc.study", "apmpc.net", "apmpc.thesis")


def _imported_by(args: list[str]) -> tuple[str, set[str]]:
    """The standard output of ``python -X importtime ARGS`` and every module it imported (one
    line per module on stderr, whatever the code path that imported it)."""
    proc = subprocess.run([sys.executable, "-X", "importtime", *args], capture_output=True,
                          text=True, check=True, timeout=120)
    modules = {line.rsplit("|", 1)[1].strip() for line in proc.stderr.splitlines()
               if line.startswith("import time:") and "|" in line}
    return proc.stdout, modules


def test_the_version_path_imports_no_numerical_layer() -> None:
    """``apmpc --version`` (``python -m apmpc --version``: the console script's ``main``)
    prints the version having imported neither numpy, scipy nor casadi, nor any layer of
    the library."""
    import apmpc
    out, modules = _imported_by(["-m", "apmpc", "--version"])
    assert out.strip() == importlib.metadata.version("apmpc") == apmpc.__version__
    assert "apmpc.cli" in modules and "typer" in modules     # the probe sees the imports
    loaded = {m for m in modules for heavy in NOT_FOR_THE_VERSION
              if m == heavy or m.startswith(heavy + ".")}
    assert not loaded, sorted(loaded)


def test_import_apmpc_binds_its_names_on_first_use() -> None:
    """``import apmpc`` imports none of its subpackages (PEP 562); the first ``apmpc.simulate``
    imports apmpc.loop.simulation, and that name only."""
    probe = ("import sys, apmpc; before = sorted(m for m in sys.modules if m.startswith("
             "'apmpc.')); apmpc.simulate; print(before, 'apmpc.loop.simulation' in sys.modules,"
             " 'apmpc.scenario' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True,
                         check=True, timeout=120).stdout.split()
    assert out == ["[]", "True", "False"]


def test_the_lazy_names_are_the_imports_type_checkers_read() -> None:
    """The table ``apmpc.__getattr__`` imports from is the ``if TYPE_CHECKING:`` block that
    type checkers and the API reference read, name for name and module for module; it covers
    ``__all__``; every name is the object of its module; ``dir(apmpc)`` lists them all with the
    subpackages; an unknown name is the standard AttributeError (and ImportError for
    ``from apmpc import``)."""
    import apmpc
    tree = ast.parse(Path(apmpc.__file__).read_text())
    guarded = next(node for node in tree.body if isinstance(node, ast.If)
                   and isinstance(node.test, ast.Name) and node.test.id == "TYPE_CHECKING")
    static = {alias.name: "." * imp.level + (imp.module or "") for imp in guarded.body
              if isinstance(imp, ast.ImportFrom) for alias in imp.names}
    assert static == apmpc._MODULE_OF
    assert set(apmpc.__all__) == {*static, "__version__"}
    for name, module in static.items():
        assert getattr(apmpc, name) is getattr(importlib.import_module(module, "apmpc"), name)
    packages = {m.name for m in pkgutil.iter_modules(apmpc.__path__) if not m.name.startswith("_")}
    assert set(apmpc._SUBMODULES) == packages
    assert {*apmpc.__all__, *packages} <= set(dir(apmpc))
    with pytest.raises(AttributeError, match=r"^module 'apmpc' has no attribute 'simulat'$"):
        apmpc.simulat  # noqa: B018
    with pytest.raises(ImportError, match="cannot import name 'simulat' from 'apmpc'"):
        exec("from apmpc import simulat", {})
