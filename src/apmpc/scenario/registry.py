"""The registry of strategies by the names used in scenario files (``[controller] strategy``).

Each entry says which ``[controller]`` keys the strategy accepts, each with its type, default,
unit, meaning and thesis symbol (an :class:`apmpc._registry.Key`), and how to build it from a
scenario (:mod:`apmpc.scenario.builders` registers the built-in ones).  These keys are the
``[controller]`` part of the scenario schema: validation (:mod:`apmpc.scenario.build`), the
strategy switch of ``--set controller.strategy=`` (:mod:`apmpc.scenario.overrides`) and the
scenario reference (``tools/scenario_reference.py``) read them from here.  A new strategy is one
class plus one :class:`StrategyInfo`.  Inside apmpc, :func:`register` adds it; a third-party
package adds it without touching apmpc, through an entry point of the group
``apmpc.strategies`` naming the StrategyInfo (or a list of them)::

    [project.entry-points."apmpc.strategies"]
    my-scheme = "my_package.scheme:INFO"

``apmpc list`` shows where each strategy came from; a plug-in that cannot be loaded is one line
naming its package and the error, and the others load (:mod:`apmpc._registry`).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from .._registry import BUILT_IN, Key, Registered, Registry
from .._validation import instance
from ..errors import InputError
from ..loop.strategy import Strategy

if TYPE_CHECKING:
    from .context import BuildContext


@dataclass(frozen=True)
class StrategyInfo:
    """A registered strategy.

    Attributes
    ----------
    name : str
        The name used in ``[controller] strategy``.
    aliases : tuple of str
        Accepted alternatives (the thesis's algorithm numbers).
    summary : str
        One line for ``apmpc list``.
    keys : mapping of str to Key
        Accepted ``[controller]`` keys: each one's type, default, meaning, unit and symbol.
        A key given by its meaning alone (a string, as plug-ins written before the keys had
        types do) becomes ``Key(type="see the strategy", default="see the meaning",
        meaning=text)``.
    build : callable
        ``build(context) -> Strategy``.
    """

    name: str
    aliases: tuple[str, ...]
    summary: str
    keys: Mapping[str, Key]
    build: Callable[[BuildContext], Strategy] = field(repr=False)

    def __post_init__(self) -> None:
        if isinstance(self.keys, Mapping):
            object.__setattr__(self, "keys", {k: meaning_only(v) if isinstance(v, str) else v
                                              for k, v in self.keys.items()})


def meaning_only(meaning: str) -> Key:
    """The Key of a ``[controller]`` key a strategy describes by its meaning alone."""
    return Key("see the strategy", "see the meaning", meaning)


def _check(info: StrategyInfo) -> None:
    """The fields of a StrategyInfo have their types (an InputError naming the field)."""
    instance(info, "info", StrategyInfo, "a StrategyInfo")
    fields: tuple[tuple[str, Any, str], ...] = (
        ("name", str, "a string"), ("aliases", tuple, "a tuple of strings"),
        ("summary", str, "a string"),
        ("keys", Mapping, "a mapping of [controller] keys to their Key (or meaning)"),
        ("build", Callable, "a function build(context) -> Strategy"))
    for name, kinds, what in fields:
        instance(getattr(info, name), f"info.{name}", kinds, what)
    names = (info.name, *info.aliases)
    if not all(isinstance(n, str) and n.strip() for n in names):
        raise InputError(f"expected a name and aliases that are non-empty strings, got "
                         f"{names!r}", key="info.aliases" if info.name.strip() else "info.name",
                         source="argument")
    if not all(isinstance(k, str) for k in info.keys):
        raise InputError(f"expected [controller] key names (strings), got {list(info.keys)!r}",
                         key="info.keys", source="argument")
    for k, v in info.keys.items():
        instance(v, f"info.keys[{k!r}]", Key, "a Key (type, default, meaning, unit, symbol) "
                 "or the key's meaning")


STRATEGIES: Registry[StrategyInfo] = Registry(
    "strategy", "apmpc.strategies", StrategyInfo,
    names=lambda info: (info.name, *info.aliases), check=_check)


def register(info: StrategyInfo) -> StrategyInfo:
    """Add a strategy to the registry (one registered under the same name is replaced).

    Raises
    ------
    InputError
        ``info`` is not a StrategyInfo, or one of its fields has the wrong type.
    """
    return STRATEGIES.add(info, BUILT_IN)


def available() -> list[StrategyInfo]:
    """Every registered strategy: the built-in ones, then the plug-ins'."""
    return STRATEGIES.entries()


def registered() -> list[Registered[StrategyInfo]]:
    """Every registered strategy with its origin ("built-in", or the plug-in's package)."""
    return list(STRATEGIES.registered())


def lookup(name: Any, key: str = "[controller] strategy") -> StrategyInfo:
    """The strategy registered under a name or alias."""
    found = STRATEGIES.find(name)
    if found is not None:
        return found.entry
    valid = ", ".join(f"{i.name}" + (f" ({', '.join(i.aliases)})" if i.aliases else "")
                      for i in available())
    broken = "".join(f"; {line}" for line in STRATEGIES.broken)
    raise InputError(f"unknown strategy {name!r}; valid strategies: {valid}{broken}", key=key)
