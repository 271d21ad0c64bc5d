"""The package's architecture (docs/design.md, "Layout"): layers that import downwards only, and
every strategy reachable from the top-level package."""

from __future__ import annotations

import inspect
from pathlib import Path

import apmpc
import apmpc.strategies

ROOT = Path(__file__).resolve().parents[1]


def test_layers_import_downwards_only() -> None:
    """The import-linter contract of pyproject.toml: no module imports a layer above its own
    (and so there is no import cycle between layers)."""
    from importlinter.cli import lint_imports
    assert lint_imports(config_filename=str(ROOT / "pyproject.toml"), no_cache=True,
                        no_logo=True) == 0


def test_every_module_belongs_to_a_layer() -> None:
    """A new top-level module or package must be placed in the contract, or the contract would
    not check it."""
    import tomllib
    layers = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["importlinter"][
        "contracts"][0]["layers"]
    named = {name.strip().split(".")[1] for layer in layers for name in layer.split("|")}
    pkg = ROOT / "src" / "apmpc"
    found = {p.stem for p in pkg.glob("*.py") if p.stem not in ("__init__", "__main__")}
    found |= {p.parent.name for p in pkg.glob("*/__init__.py")}
    assert found - {"examples"} <= named, sorted(found - named)


def test_every_strategy_is_exported() -> None:
    """Every concrete Strategy of apmpc.strategies is importable from apmpc itself."""
    concrete = {name for name, obj in vars(apmpc.strategies).items()
                if inspect.isclass(obj) and issubclass(obj, apmpc.Strategy)
                and not inspect.isabstract(obj)}
    assert concrete, "no strategies found"
    missing = {name for name in concrete if getattr(apmpc, name, None) is not
               getattr(apmpc.strategies, name)}
    assert not missing, sorted(missing)
