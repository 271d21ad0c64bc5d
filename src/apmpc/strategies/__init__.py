"""Controller-side strategies and their registry (names used in scenario files).

Each entry says which ``[controller]`` keys the strategy accepts and how to build it from a
scenario; later issues add entries with :func:`register`.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any

from ..errors import InputError
from .base import SolveLog, Strategy
from .feedback_triggers import EventTriggeredFeedback, SelfTriggeredFeedback
from .periodic import PeriodicLinearMPC, PeriodicNonlinearMPC

if TYPE_CHECKING:
    from ..scenario import BuildContext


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


def _register_builtin() -> None:
    from . import _builders  # noqa: F401  (registers the built-in strategies)


_register_builtin()

__all__ = [
    "EventTriggeredFeedback",
    "PeriodicLinearMPC",
    "PeriodicNonlinearMPC",
    "SelfTriggeredFeedback",
    "SolveLog",
    "Strategy",
    "StrategyInfo",
    "available",
    "lookup",
    "register",
]
