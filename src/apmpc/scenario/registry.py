"""The registry of strategies by the names used in scenario files (``[controller] strategy``).

Each entry says which ``[controller]`` keys the strategy accepts and how to build it from a
scenario (:mod:`apmpc.scenario.builders` registers the built-in ones); a new strategy is one
class in :mod:`apmpc.strategies` plus one :func:`register` call.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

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
    """Add a strategy to the registry."""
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
