"""The registry of strategies by the names used in scenario files (``[controller] strategy``).

Each entry says which ``[controller]`` keys the strategy accepts and how to build it from a
scenario (:mod:`apmpc.scenario.builders` registers the built-in ones); a new strategy is one
class in :mod:`apmpc.strategies` plus one :func:`register` call.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from .._validation import instance
from ..errors import InputError
from ..loop.strategy import Strategy

if TYPE_CHECKING:
    from .loading import BuildContext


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
    keys : dict
        Accepted ``[controller]`` keys and what they mean.
    build : callable
        ``build(context) -> Strategy``.
    """

    name: str
    aliases: tuple[str, ...]
    summary: str
    keys: dict[str, str]
    build: Callable[[BuildContext], Strategy] = field(repr=False)


_REGISTRY: dict[str, StrategyInfo] = {}


def register(info: StrategyInfo) -> StrategyInfo:
    """Add a strategy to the registry (one registered under the same name is replaced).

    Raises
    ------
    InputError
        ``info`` is not a StrategyInfo, or one of its fields has the wrong type.
    """
    instance(info, "info", StrategyInfo, "a StrategyInfo")
    for name, kinds, what in (("name", str, "a string"), ("aliases", tuple, "a tuple of strings"),
                              ("summary", str, "a string"),
                              ("keys", dict, "a dict of [controller] keys to their meanings"),
                              ("build", Callable, "a function build(context) -> Strategy")):
        instance(getattr(info, name), f"info.{name}", kinds, what)
    names = (info.name, *info.aliases)
    if not all(isinstance(n, str) and n.strip() for n in names):
        raise InputError(f"expected a name and aliases that are non-empty strings, got "
                         f"{names!r}", key="info.aliases" if info.name.strip() else "info.name",
                         source="argument")
    if not all(isinstance(k, str) for k in info.keys):
        raise InputError(f"expected [controller] key names (strings), got {list(info.keys)!r}",
                         key="info.keys", source="argument")
    _REGISTRY[info.name] = info
    return info


def available() -> list[StrategyInfo]:
    """Every registered strategy."""
    return list(_REGISTRY.values())


def lookup(name: Any, key: str = "[controller] strategy") -> StrategyInfo:
    """The strategy registered under a name or alias."""
    for info in _REGISTRY.values():
        if name == info.name or name in info.aliases:
            return info
    valid = ", ".join(f"{i.name}" + (f" ({', '.join(i.aliases)})" if i.aliases else "")
                      for i in _REGISTRY.values())
    raise InputError(f"unknown strategy {name!r}; valid strategies: {valid}", key=key)
