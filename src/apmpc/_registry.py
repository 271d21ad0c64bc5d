"""One registry shape for every part a researcher plugs in: strategies, plant models, channels
and loss models, MACs, QP/LP and NLP backends.

A :class:`Registry` holds entries of one kind under their names and aliases, each with where it
came from: ``"built-in"`` for apmpc's own, or the distribution (package and version) of a
third-party plug-in.  Plug-ins register through the entry-point group of the kind (for
strategies ``apmpc.strategies``): each entry point names an entry, or a list of entries, and is
loaded the first time the registry is read.  The built-in parts register through
:meth:`Registry.add` exactly as a plug-in's entries are added.  A plug-in that fails to import,
or names something that is not an entry of the kind, is recorded as one line naming its
package and the error (:attr:`Registry.broken`); it never stops the built-ins or the other
plug-ins from loading.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from importlib.metadata import EntryPoint, entry_points
from typing import Generic, Protocol, TypeVar

from .errors import InputError

T = TypeVar("T")

BUILT_IN = "built-in"


@dataclass(frozen=True)
class Key:
    """One key an entry accepts (a scenario key, a solver option, a channel parameter).

    Attributes
    ----------
    type : str
        What the value is ("number", "n x n matrix", "string", ...).
    default : str
        Its value when left out ("required" when it must be given, "-" when leaving it out
        switches the feature off).
    meaning : str
        What it sets, in one sentence.
    unit : str
        Its unit ("s", "1", ... ; "" when it has none, "of x" / "of u" for the state's and
        input's own units).
    symbol : str
        The thesis's symbol, with the equation or assumption that defines it ("" when none).
    """

    type: str
    default: str
    meaning: str
    unit: str = ""
    symbol: str = ""


class Described(Protocol):
    """What every registered entry says about itself: its name, its aliases, one line for
    ``apmpc list``, and the keys it accepts (each kind adds its own ``build``)."""

    @property
    def name(self) -> str: ...

    @property
    def aliases(self) -> tuple[str, ...]: ...

    @property
    def summary(self) -> str: ...

    @property
    def keys(self) -> Mapping[str, Key]: ...


def _name_and_aliases(entry: object) -> tuple[str, ...]:
    return (entry.name, *entry.aliases)  # type: ignore[attr-defined]


@dataclass(frozen=True)
class Registered(Generic[T]):
    """An entry and where it came from (``"built-in"``, or ``"PACKAGE VERSION"``)."""

    entry: T
    origin: str


def _origin(ep: EntryPoint) -> str:
    dist = ep.dist
    return f"{dist.name} {dist.version}" if dist is not None else ep.value


class Registry(Generic[T]):
    """The entries of one kind of part, by name and alias.

    Parameters
    ----------
    kind : str
        What the entries are, for messages ("strategy").
    group : str
        The entry-point group third-party packages register under ("apmpc.strategies").
    entry_type : type
        The type every entry has.
    check : callable
        Validates an entry before it is added (raises :class:`apmpc.InputError`).
    names : callable, optional
        ``names(entry) -> (name, *aliases)``; by default the entry's ``name`` and ``aliases``
        (:class:`Described`).
    """

    def __init__(self, kind: str, group: str, entry_type: type[T],
                 check: Callable[[T], None],
                 names: Callable[[T], tuple[str, ...]] = _name_and_aliases) -> None:
        self.kind = kind
        self.group = group
        self.entry_type = entry_type
        self._names = names
        self._check = check
        self._entries: dict[str, Registered[T]] = {}
        self._plugins_loaded = False
        #: One line per plug-in that could not be loaded: its package and the error.
        self.broken: list[str] = []

    def add(self, entry: T, origin: str = BUILT_IN) -> T:
        """Register ``entry`` (one registered under the same name is replaced)."""
        self._check(entry)
        self._entries[self._names(entry)[0]] = Registered(entry, origin)
        return entry

    def _load_plugins(self) -> None:
        if self._plugins_loaded:
            return
        self._plugins_loaded = True
        for ep in entry_points(group=self.group):
            origin = _origin(ep)
            try:
                loaded = ep.load()
                found = loaded if isinstance(loaded, list | tuple) else [loaded]
                for entry in found:
                    if not isinstance(entry, self.entry_type):
                        raise TypeError(f"{ep.value} is a {type(entry).__name__}, not a "
                                        f"{self.entry_type.__name__}")
                    self.add(entry, origin)
            except Exception as exc:    # a broken plug-in never stops the others
                self.broken.append(f"the {self.kind} plug-in {ep.name!r} of {origin} could "
                                   f"not be loaded: {type(exc).__name__}: {exc}")

    def registered(self) -> Iterator[Registered[T]]:
        """Every entry with its origin, built-in ones first."""
        self._load_plugins()
        return iter(list(self._entries.values()))

    def entries(self) -> list[T]:
        """Every entry."""
        return [r.entry for r in self.registered()]

    def get(self, name: str) -> T:
        """The entry registered under a name or alias that the caller has checked is one
        (``choice`` over :meth:`names`); a KeyError otherwise."""
        found = self.find(name)
        if found is None:
            raise KeyError(name)
        return found.entry

    def names(self) -> tuple[str, ...]:
        """The names of the entries (not their aliases)."""
        return tuple(self._names(r.entry)[0] for r in self.registered())

    def find(self, name: object) -> Registered[T] | None:
        """The entry registered under a name or alias, or None."""
        for r in self.registered():
            if name in self._names(r.entry):
                return r
        return None

    def choice(self, name: object, key: str) -> T:
        """The entry registered under ``name``, or an InputError naming ``key``, the valid
        names (with their aliases) and any plug-in that could not be loaded."""
        found = self.find(name)
        if found is not None:
            return found.entry
        valid = ", ".join(
            names[0] + (f" ({', '.join(names[1:])})" if len(names) > 1 else "")
            for names in (self._names(r.entry) for r in self.registered()))
        broken = "".join(f"; {line}" for line in self.broken)
        raise InputError(f"unknown {self.kind} {name!r}; valid: {valid}{broken}", key=key)
