"""Dotted overrides of a scenario table (``apmpc run --set``, ``load_scenario(overrides=)``,
the cells of a sweep) and the switch of a scenario's strategy (network files, sweeps).

A dotted key names an entry of the parsed scenario table: ``controller.strategy``,
``channel.loss``, ``simulation.x0``, ``channel.uplink.delay`` (missing tables on the way are
created).  Its first part must be a section of a scenario file (``plant``, ``controller``,
... :data:`~apmpc.scenario.schema.SECTION_NAMES`) or a top-level key (``name``,
``description``); everything else is validated when the scenario is built, with the usual
one-line messages naming ``[section] key``.

Setting ``controller.strategy`` to another strategy keeps only the scenario's
``[controller]`` keys that the new strategy takes (:func:`controller_for`); keys given as
overrides are kept whatever the strategy (a key it does not take is then bad input).

Removing a key (``apmpc run --unset``, ``apmpc sweep --unset``, the ``unset`` list of a sweep
file and of a network file's ``[[loop]]``: :func:`unset_keys`) happens before any value is
set, so that a section can be replaced whole (``--unset estimator --set estimator.kind=ekf``:
the Kalman filter's own keys go with it).
"""

from __future__ import annotations

import copy
import tomllib
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np

from .._validation import instance
from ..errors import InputError
from . import registry
from .schema import TOP_LEVEL

#: The option the string form ``KEY=VALUE`` comes from (the key of its InputErrors).
SET_OPTION = "--set"


def parse_value(text: str) -> Any:
    """The value of ``KEY=VALUE``: a TOML value (``8``, ``0.1``, ``true``, ``[1, 0]``,
    ``"periodic"``, ``{x_min = [-1]}``), or else the text itself as a string
    (``periodic``)."""
    try:
        parsed = tomllib.loads(f"v = {text}")
    except (tomllib.TOMLDecodeError, RecursionError):
        return text
    return parsed["v"] if set(parsed) == {"v"} else text


def parse_override(item: str, key: str = SET_OPTION) -> tuple[str, Any]:
    """``"controller.M=8"`` -> ``("controller.M", 8)`` (:func:`parse_value`); a malformed item
    (no ``=``, an empty key or value) is an InputError with ``key``."""
    if not isinstance(item, str) or "=" not in item:
        raise InputError(f"expected KEY=VALUE (e.g. controller.M=8), got {item!r}", key=key)
    name, _, text = item.partition("=")
    name = name.strip()
    if not name:
        raise InputError(f"expected KEY=VALUE with a dotted scenario key before '=', got "
                         f"{item!r}", key=key)
    if not text.strip():
        raise InputError(f"expected a value after '=' in {item!r} (a TOML value, e.g. 0.1, "
                         "[1, 0], \"text\")", key=key)
    return name, parse_value(text.strip())


def check_key(path: str, key: str = SET_OPTION) -> list[str]:
    """The parts of a dotted scenario key; InputError (with ``key``) unless its first part is
    a scenario section or a top-level key and no part is empty."""
    if not isinstance(path, str):
        raise InputError(f"expected a dotted scenario key (section.key), got {path!r}", key=key)
    parts = path.split(".")
    if any(not p.strip() for p in parts):
        raise InputError(f"{path!r} is not a dotted scenario key (section.key): a part is "
                         "empty", key=key)
    parts = [p.strip() for p in parts]
    if parts[0] not in TOP_LEVEL:
        raise InputError(f"{path!r}: a scenario has no section {parts[0]!r}; expected one of "
                         f"{', '.join(TOP_LEVEL)}", key=key)
    return parts


#: The option that removes a key (:func:`command_line_overrides`).
UNSET_OPTION = "--unset"


def unset_keys(keys: object, key: str = UNSET_OPTION,
               given: Mapping[str, str] | None = None) -> list[str]:
    """The dotted scenario keys of a list of keys to remove (``--unset``, the ``unset`` list
    of a sweep file or of a network file's ``[[loop]]``), each checked by :func:`check_key`.

    A removal is applied to the scenario's table before any value is set (so ``--unset
    estimator --set estimator.kind=ekf`` replaces the whole ``[estimator]`` table):
    ``given`` maps the dotted keys that are set to where they come from (``"--set"``,
    ``"[grid]"``, ``"[[loop]] 2 controller"``), and a removed key that is also set, or lies
    inside a set key (``controller.M`` under a set ``controller``), is refused: the value
    would go over it.

    Raises
    ------
    InputError
        With ``key``: not a list of strings, a key that :func:`check_key` refuses, a key
        given twice (in any spelling) or inside another removed one, a removed key also set.
    """
    if isinstance(keys, str) or not isinstance(keys, list | tuple):
        text = repr(keys)
        raise InputError(f"expected a list of dotted scenario keys to remove (e.g. "
                         f"[\"estimator\", \"plant.process_noise\"]), got "
                         f"{text if len(text) <= 60 else text[:57] + '...'}", key=key)
    out: list[str] = []
    for name in keys:
        path = ".".join(check_key(name, key))
        for other in out:
            if path == other:
                raise InputError(f"{path!r} is given twice; give it once", key=key)
            if path.startswith(other + ".") or other.startswith(path + "."):
                inner, outer = (path, other) if len(path) > len(other) else (other, path)
                raise InputError(f"{inner!r} lies inside {outer!r}, which is removed too; "
                                 "give one of them", key=key)
        for set_key, where in (given or {}).items():
            if path == set_key:
                raise InputError(f"{path!r} is both set ({where}) and removed ({key})",
                                 key=key)
            if path.startswith(set_key + "."):
                raise InputError(f"{path!r} is removed ({key}) inside {set_key!r}, which "
                                 f"{where} sets whole; give one of them", key=key)
        out.append(path)
    return out


def command_line_overrides(sets: Sequence[str] | None, unsets: Sequence[str] | None
                           ) -> dict[str, Any] | None:
    """The overrides of ``--set KEY=VALUE`` and ``--unset KEY`` as one mapping for
    :func:`apply_overrides`: the removed keys first (:func:`unset_keys`; mapped to None, which
    removes a key, or a whole section when KEY is one, e.g. ``--unset estimator``), then the
    set ones in the order given.  None when there are none.

    Raises
    ------
    InputError
        A malformed item (key ``--set`` or ``--unset``), or a key both set and removed.
    """
    sets_given: dict[str, Any] = {}
    for item in sets or ():
        name, value = parse_override(item, SET_OPTION)
        sets_given[".".join(check_key(name, SET_OPTION))] = value
    removed = unset_keys(list(unsets or ()), UNSET_OPTION,
                         given=dict.fromkeys(sets_given, SET_OPTION))
    out = {**dict.fromkeys(removed), **sets_given}
    return out or None


def controller_for(controller: Mapping[str, Any] | None, strategy: str | None = None,
                   strategy_keys: Mapping[str, Mapping[str, Any]] | None = None
                   ) -> dict[str, Any]:
    """A ``[controller]`` table for ``strategy`` (None: the table's own).

    Switching to another strategy keeps only the keys the new strategy takes (its
    :attr:`~apmpc.scenario.registry.StrategyInfo.keys`); then the keys of the entry of
    ``strategy_keys`` (strategy name or alias -> ``[controller]`` keys: the ``[strategies]``
    table of a network or sweep file) that names the chosen strategy go over them.

    Raises
    ------
    InputError
        An unknown strategy (key ``[controller] strategy``).
    """
    ctl = dict(controller or {})
    if strategy is not None and strategy != ctl.get("strategy"):
        info = registry.lookup(strategy)
        ctl = {k: v for k, v in ctl.items() if k in info.keys}
        ctl["strategy"] = strategy
    if strategy_keys and "strategy" in ctl:
        chosen = registry.lookup(ctl["strategy"]).name
        for name, table in strategy_keys.items():
            if registry.lookup(name).name == chosen:
                ctl.update(copy.deepcopy(dict(table)))
    return ctl


def _plain(value: Any) -> Any:
    """numpy values as Python values (a scenario table holds TOML values)."""
    if isinstance(value, np.ndarray):
        return value.tolist()
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, Mapping):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_plain(v) for v in value]
    return value


def _items(overrides: Mapping[str, Any] | Sequence[str], key: str) -> list[tuple[str, Any]]:
    if isinstance(overrides, Mapping):
        return [(k, v) for k, v in overrides.items()]
    if isinstance(overrides, str):
        return [parse_override(overrides, key)]
    return [parse_override(item, key) for item in overrides]


def apply_overrides(data: Mapping[str, Any], overrides: Mapping[str, Any] | Sequence[str], *,
                    strategy_keys: Mapping[str, Mapping[str, Any]] | None = None,
                    key: str = SET_OPTION) -> dict[str, Any]:
    """A deep copy of a parsed scenario table with dotted keys set.

    Parameters
    ----------
    data : dict
        The parsed scenario table (not changed).
    overrides : mapping or sequence of str
        ``{"controller.strategy": "periodic", "channel.loss": 0.1, "simulation.x0": [1, 0]}``,
        or strings ``"KEY=VALUE"`` whose value is read as a TOML value, falling back to the
        bare string (:func:`parse_override`).  In a mapping, a value of None removes the key.
        Set in order, except ``controller.strategy``, which is switched first
        (:func:`controller_for`), so that keys given with it are never dropped.
    strategy_keys : mapping, optional
        ``[controller]`` keys per strategy (a ``[strategies]`` table): those of the chosen
        strategy go over the scenario's before the other overrides are set.
    key : str
        The key of the InputErrors about the overrides themselves (default ``--set``).

    Raises
    ------
    InputError
        A malformed item, a first part that is not a scenario section or top-level key, a
        path through a value that is not a table, an unknown strategy.
    """
    instance(data, "data", Mapping, "a scenario table (dict of sections)")
    instance(overrides, "overrides", (Mapping, list, tuple, str), "a mapping of dotted keys to "
             "values, or a list of KEY=VALUE strings")
    if strategy_keys is not None:
        instance(strategy_keys, "strategy_keys", Mapping, "a mapping of strategy names to "
                 "[controller] tables")
        for name, table in strategy_keys.items():
            instance(table, f"strategy_keys[{name!r}]", Mapping, "a table of [controller] keys")
    instance(key, "key", str, "a string (the key of the messages about the overrides)")
    items = [(check_key(path, key), _plain(value)) for path, value in _items(overrides, key)]
    out = copy.deepcopy(dict(data))
    strategy = None
    for parts, value in items:
        if parts == ["controller", "strategy"] and value is not None:
            strategy = value
    if strategy is not None or strategy_keys:
        current = out.get("controller")
        if current is None or isinstance(current, dict):
            out["controller"] = controller_for(current, strategy, strategy_keys)
    for parts, value in items:
        target: Any = out
        for i, part in enumerate(parts[:-1]):
            nxt = target.get(part)
            if nxt is None:
                if value is None:
                    break
                nxt = target[part] = {}
            elif not isinstance(nxt, dict):
                where, text = ".".join(parts[:i + 1]), repr(nxt)
                text = text if len(text) <= 60 else text[:57] + "..."
                raise InputError(f"cannot {'remove' if value is None else 'set'} "
                                 f"{'.'.join(parts)!r}: {where!r} is "
                                 f"{type(nxt).__name__} {text}, not a table", key=key)
            target = nxt
        else:
            if value is None:
                target.pop(parts[-1], None)
            else:
                target[parts[-1]] = copy.deepcopy(value)
    return out
