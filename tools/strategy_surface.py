"""The public surface of :class:`apmpc.loop.strategy.Strategy` and of its mixins, as markdown.

For every member of the base (methods, properties, the abstract hooks ``_decide`` and
``_new_session_state`` a scheme implements) one row: its kind, the class that defines it,
which strategy classes override it (define it in their own body), and how many modules of
apmpc outside the strategies use a member of that name (the loop's, the network's and the
scenario layer's reads; a textual count, so a common name such as ``reset`` also counts other
objects' members).  The strategy classes are
every :class:`Strategy` subclass defined in :mod:`apmpc.strategies` (the classes behind the
registered built-ins of :data:`apmpc.scenario.registry.STRATEGIES`, their bases and
:class:`Tracking`).  Each optional
mixin of :mod:`apmpc.loop.strategy` (a class whose name ends in ``Mixin``) gets a table of its
own, listing the strategies that include it.

Usage::

    .venv/bin/python tools/strategy_surface.py > docs/measurements/strategy-surface.md
"""

from __future__ import annotations

import inspect
import pkgutil
import re
from importlib import import_module
from pathlib import Path

import apmpc.scenario.builders  # registers the built-in strategies
import apmpc.strategies
from apmpc.loop import strategy as base_module
from apmpc.loop.strategy import Strategy
from apmpc.scenario.registry import STRATEGIES

#: Protected members that are part of the contract (a scheme implements or extends them).
HOOKS = {"_decide", "_new_session_state"}


def strategy_classes() -> list[type]:
    """Every Strategy subclass defined in a module of apmpc.strategies, in definition order."""
    found: dict[str, type] = {}
    for info in pkgutil.iter_modules(apmpc.strategies.__path__):
        module = import_module(f"apmpc.strategies.{info.name}")
        own = [cls for _, cls in inspect.getmembers(module, inspect.isclass)
               if issubclass(cls, Strategy) and cls is not Strategy
               and cls.__module__ == module.__name__]
        for cls in sorted(own, key=lambda c: inspect.getsourcelines(c)[1]):
            found[cls.__qualname__] = cls
    return list(found.values())


def mixins() -> list[type]:
    """The optional mixins of apmpc.loop.strategy."""
    return [cls for name, cls in inspect.getmembers(base_module, inspect.isclass)
            if name.endswith("Mixin") and cls.__module__ == base_module.__name__]


def members(cls: type) -> list[str]:
    """The public members of ``cls`` (its own and inherited, not object's) and its hooks."""
    names = []
    for name in dir(cls):
        if (name.startswith("_") and name not in HOOKS) or hasattr(object, name):
            continue
        value = inspect.getattr_static(cls, name)
        if callable(value) or isinstance(value, property | staticmethod | classmethod):
            names.append(name)
    return sorted(names, key=lambda n: (n.startswith("_"), n))


def owner(cls: type, name: str) -> type:
    return next(k for k in cls.__mro__ if name in vars(k))


def kind(cls: type, name: str) -> str:
    value = inspect.getattr_static(cls, name)
    if isinstance(value, property):
        return "property"
    if isinstance(value, staticmethod):
        return "staticmethod"
    if getattr(value, "__isabstractmethod__", False):
        return "**abstract**"
    return "method"


def loop_readers(name: str) -> list[str]:
    """The modules of apmpc outside the strategies (and the contract itself) that use
    ``.name``: what the loop, the network and the scenario layer read of a strategy."""
    root = Path(apmpc.strategies.__file__).parents[1]
    pattern = re.compile(rf"\.{re.escape(name)}\b")
    found = []
    for path in sorted(root.rglob("*.py")):
        rel = path.relative_to(root).as_posix()
        if rel.startswith("strategies/") or rel == "loop/strategy.py":
            continue
        if pattern.search(path.read_text(encoding="utf-8")):
            found.append(rel.removesuffix(".py").replace("/", "."))
    return found


def table(base: type, classes: list[type], names: list[str] | None = None) -> list[str]:
    rows = ["| member | kind | defined in | overridden by | read outside the strategies |",
            "|---|---|---|---|---|"]
    for name in members(base) if names is None else names:
        where = owner(base, name)
        over = [cls.__name__ for cls in classes
                if name in vars(cls) and cls is not where and issubclass(cls, base)]
        readers = loop_readers(name)
        rows.append(f"| `{name}` | {kind(base, name)} | `{where.__name__}` | "
                    f"{', '.join(over) if over else '—'} | "
                    f"{len(readers) if readers else '—'} |")
    return rows


def main() -> None:
    classes = strategy_classes()
    names = [info.name for info in STRATEGIES.entries()]
    lines = ["# The Strategy contract", "",
             f"Registered built-ins: {', '.join(f'`{n}`' for n in names)}.", "",
             f"Strategy classes ({len(classes)}): "
             + ", ".join(f"`{c.__name__}`" for c in classes) + ".", "",
             f"## `Strategy` ({len(members(Strategy))} members, "
             f"{sum(kind(Strategy, n) == '**abstract**' for n in members(Strategy))} abstract)",
             "", *table(Strategy, classes)]
    for mixin in mixins():
        users = [c.__name__ for c in classes if issubclass(c, mixin)]
        own = [n for n in members(mixin) if owner(mixin, n) is not Strategy]
        doc = " ".join((inspect.getdoc(mixin) or "").split("\n\n")[0].split())
        lines += ["", f"## `{mixin.__name__}` ({len(own)} members of its own; included by "
                  f"{', '.join(users) if users else 'none'})", "", doc, "",
                  *table(mixin, classes, own)]
    print("\n".join(lines))


if __name__ == "__main__":
    main()
