"""Sweep files (docs/design.md, "Overrides and parameter sweeps"): reading and validating one,
and its cells: the fixed overrides, the grid's product and the random draws, each a scenario
with its own overrides (:class:`Sweep`, :class:`Cell`); :mod:`apmpc.study.sweep` runs them."""

from __future__ import annotations

import hashlib
import itertools
import json
import math
import os
import re
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .._validation import boolean, file_path, instance, positive_int
from .._validation import seed as seed_value
from ..errors import InputError
from ..scenario import registry
from ..scenario.checks import check_keys
from ..scenario.loading import EXAMPLE_PREFIX, THESIS_PREFIX, read_file
from ..scenario.overrides import UNSET_OPTION, apply_overrides, check_key, unset_keys

SWEEP_KEYS = ("name", "description", "scenario", "unset", "set", "grid", "random",
              "strategies", "allow_large")
DISTRIBUTIONS = ("box", "uniform", "choice")
#: The size budget of a sweep: the largest number of cells it may expand to, unless the file
#: sets ``allow_large = true`` (as ``[simulation] allow_large`` lifts a scenario's budget).
MAX_CELLS = 10**5
@dataclass(frozen=True)
class Cell:
    """One cell: its position in the expansion and the values of the swept keys."""

    index: int
    values: dict[str, Any]


@dataclass
class Sweep:
    """A validated sweep file (module docstring)."""

    name: str
    source: str
    scenario: str                       # as resolved: an absolute path, example: or thesis:
    scenario_data: dict[str, Any]
    scenario_base: Path | None
    fixed: dict[str, Any] = field(default_factory=dict)
    #: The dotted keys removed from the scenario before ``[set]`` (the file's ``unset``, and
    #: the extra ones :func:`sweep_from_dict` was given).
    unset: list[str] = field(default_factory=list)
    grid: dict[str, list[Any]] = field(default_factory=dict)
    random: dict[str, dict[str, Any]] = field(default_factory=dict)
    samples: int = 0
    seed: int = 0
    strategies: dict[str, dict[str, Any]] = field(default_factory=dict)
    description: str | None = None
    allow_large: bool = False
    #: One line per doubtful entry of the file (a grid value given twice, run once).
    warnings: list[str] = field(default_factory=list)
    _cells: list[Cell] | None = field(default=None, repr=False)

    @property
    def keys(self) -> list[str]:
        """The swept keys: the grid's, then the random ones (the store's columns)."""
        return [*self.grid, *self.random]

    def __len__(self) -> int:
        return math.prod(len(v) for v in self.grid.values()) * max(self.samples, 1)

    def cells(self) -> list[Cell]:
        """Every cell, by index (module docstring)."""
        if self._cells is None:
            rng = np.random.default_rng(self.seed)
            draws = [{k: _draw(spec, rng) for k, spec in self.random.items()}
                     for _ in range(self.samples)] or [{}]
            points = itertools.product(*self.grid.values())
            self._cells = [Cell(g * len(draws) + r, {**dict(zip(self.grid, point,
                                                                   strict=True)), **draw})
                           for g, point in enumerate(points) for r, draw in enumerate(draws)]
        return self._cells

    def base_data(self) -> dict[str, Any]:
        """The scenario's table with the ``unset`` keys removed and ``[set]`` applied."""
        return apply_overrides(apply_overrides(self.scenario_data, dict.fromkeys(self.unset),
                                               key="unset"), self.fixed, key="[set]")

    def cell_data(self, cell: Cell) -> dict[str, Any]:
        """The scenario table of one cell (module docstring)."""
        return apply_overrides(self.base_data(), cell.values, strategy_keys=self.strategies,
                               key=f"cell {cell.index}")

    def manifest(self) -> dict[str, Any]:
        """``cells.json``: the keys, the cells, and a fingerprint of everything a cell's
        result depends on (the scenario's table, unset, [set], [strategies], every cell's
        values)."""
        cells = [{"cell": c.index, "values": c.values} for c in self.cells()]
        removed = {"unset": self.unset} if self.unset else {}   # a store made before unset:
        digest = hashlib.sha256(json.dumps(                      # the same fingerprint
            {"scenario": self.scenario_data, **removed, "set": self.fixed,
             "strategies": self.strategies, "cells": cells},
            sort_keys=True, default=str).encode()).hexdigest()
        return {"sweep": self.source, "name": self.name, "scenario": self.scenario,
                "keys": self.keys, "total": len(cells), "fingerprint": digest, "cells": cells}

    def to_toml(self) -> str:
        """The sweep as resolved, as a sweep file (``DIR/sweep.toml``)."""
        lines = [f"# the sweep {self.source} as resolved: {len(self)} cells",
                 f"name = {_toml(self.name)}"]
        if self.description is not None:
            lines.append(f"description = {_toml(self.description)}")
        lines.append(f"scenario = {_toml(self.scenario)}")
        if self.unset:
            lines.append(f"unset = {_toml(self.unset)}")
        if self.allow_large:
            lines.append("allow_large = true")
        for title, table in (("set", self.fixed), ("grid", self.grid)):
            if table:
                lines += ["", f"[{title}]", *(f"{_toml_key(k)} = {_toml(v)}"
                                              for k, v in table.items())]
        if self.random:
            lines += ["", "[random]", f"n = {self.samples}", f"seed = {self.seed}",
                      *(f"{_toml_key(k)} = {_toml(v)}" for k, v in self.random.items())]
        if self.strategies:
            lines += ["", "[strategies]", *(f"{_toml_key(k)} = {_toml(v)}"
                                            for k, v in self.strategies.items())]
        return "\n".join(lines) + "\n"


def _toml_key(key: str) -> str:
    return key if re.fullmatch(r"[A-Za-z0-9_-]+", key) else json.dumps(key)


def _toml(value: Any) -> str:
    """A TOML value (the values a parsed TOML file holds)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        return str(value)
    if isinstance(value, float):
        return repr(value) if math.isfinite(value) else ("nan" if math.isnan(value) else
                                                         "inf" if value > 0 else "-inf")
    if isinstance(value, str):
        return json.dumps(value)
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_toml(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{_toml_key(str(k))} = {_toml(v)}"
                               for k, v in value.items()) + "}"
    raise TypeError(f"not a TOML value: {value!r}")


def _draw(spec: dict[str, Any], rng: np.random.Generator) -> Any:
    (kind, arg), = spec.items()
    if kind == "box":
        return [float(rng.uniform(lo, hi)) for lo, hi in arg]
    if kind == "uniform":
        return float(rng.uniform(arg[0], arg[1]))
    return arg[int(rng.integers(len(arg)))]


# ---------------------------------------------------------------------------------------------
# reading a sweep file


#: Where the shipped sweep files are (``example:NAME`` names NAME.toml there).
STUDIES_DIR = Path(__file__).resolve().parent.parent / "examples" / "studies"


def example_studies() -> dict[str, Path]:
    """The sweep files shipped with the package: ``{"example:NAME": path}``."""
    return {f"{EXAMPLE_PREFIX}{p.stem}": p for p in sorted(STUDIES_DIR.glob("*.toml"))}


def read_sweep(path: str | os.PathLike[str], *, unset: Iterable[str] = ()) -> Sweep:
    """Read and validate a sweep file (module docstring): a path, or ``example:NAME`` for one
    shipped with the package (:func:`example_studies`); InputError names the file and key.
    ``unset``: as :func:`sweep_from_dict`."""
    name = file_path(path, "path")
    if name.startswith(EXAMPLE_PREFIX):
        shipped = example_studies()
        if name not in shipped:
            raise InputError(f"no such example study; expected one of {', '.join(shipped)}",
                             source=name)
        data, _, base = read_file(shipped[name])
        return sweep_from_dict(data, source=name, base=base, unset=unset)
    data, source, base = read_file(Path(name))
    return sweep_from_dict(data, source=source, base=base, unset=unset)


def sweep_from_dict(data: dict[str, Any], *, source: str = "<sweep>",
                    base: Path | None = None, unset: Iterable[str] = ()) -> Sweep:
    """Validate a parsed sweep table (``base``: the directory a relative scenario path starts
    from; None: the current directory).  ``unset``: dotted keys removed from the scenario
    besides the file's ``unset`` list (``apmpc sweep --unset``; its messages name
    ``--unset``)."""
    instance(data, "data", dict, "a sweep table (dict of the sweep file's keys)")
    instance(source, "source", str, "a string (the sweep's name in messages)")
    if base is not None:
        base = Path(file_path(base, "base"))
    try:
        return _sweep(data, source, base, unset)
    except InputError as exc:
        raise exc.located(source=source) from None


def _flat(table: dict[str, Any], leaf: Callable[[Any], bool], prefix: tuple[str, ...] = ()
          ) -> Iterator[tuple[tuple[str, ...], Any]]:
    """(the parts of a key as the file spells it, value) of a table whose sub-tables nest
    dotted keys (a value for which ``leaf`` holds ends a key)."""
    for k, v in table.items():
        parts = (*prefix, str(k))
        if isinstance(v, dict) and not leaf(v):
            if not v:
                raise InputError("is an empty table; expected a value", key=".".join(parts))
            yield from _flat(v, leaf, parts)
        else:
            yield parts, v


def _spelling(parts: tuple[str, ...], section: str) -> str:
    """How the file spelled a key: ``"a.b"`` (quoted), or ``a.b`` (dotted, or ``[S.a] b``)."""
    dotted = ".".join(_toml_key(p) for p in parts)
    if len(parts) == 1:
        return dotted
    inner = ".".join(_toml_key(p) for p in parts[:-1])
    return f"{dotted} (or {_toml_key(parts[-1])} in [{section}.{inner}])"


def _entries(data: dict[str, Any], section: str, leaf: Callable[[Any], bool]
             ) -> dict[str, Any]:
    """The entries of ``[section]`` by dotted scenario key (checked); a key the file gives
    twice, quoted (``"controller.M"``) and dotted (``controller.M``, ``[grid.controller]``),
    is an error naming both spellings."""
    out: dict[str, Any] = {}
    spelled: dict[str, str] = {}
    table = _table(data, section)
    try:
        flat = list(_flat(table, leaf))
    except InputError as exc:
        raise InputError(exc.message, key=f"[{section}] {exc.key}") from None
    for parts, value in flat:
        where = f"[{section}] {'.'.join(parts)}"
        name = ".".join(check_key(".".join(parts), where))
        if name in out:
            raise InputError(f"is given twice: as {spelled[name]} and as "
                             f"{_spelling(parts, section)}; give it once",
                             key=f"[{section}] {name}")
        out[name], spelled[name] = value, _spelling(parts, section)
    return out


def _unique(values: list[Any], where: str, source: str, warnings: list[str]) -> list[Any]:
    """A grid list without its repeated values (each would run the same cells again), and a
    warning naming each value given more than once."""
    seen: dict[str, int] = {}
    out = []
    for v in values:
        text = json.dumps(v, sort_keys=True, default=str)
        if text not in seen:
            out.append(v)
        seen[text] = seen.get(text, 0) + 1
    for text, count in seen.items():
        if count > 1:
            shown = text if len(text) <= 60 else text[:57] + "..."
            warnings.append(f"{source}: {where}: the value {shown} is given {count} times; "
                            "its cells run once")
    return out


def _table(data: dict[str, Any], name: str) -> dict[str, Any]:
    table = data.get(name, {})
    if not isinstance(table, dict):
        raise InputError(f"expected a table, got {type(table).__name__}", key=f"[{name}]")
    return table


def _sweep(data: dict[str, Any], source: str, base: Path | None, extra_unset: Iterable[str]
           ) -> Sweep:
    check_keys(data, SWEEP_KEYS, "(top level)")
    name = data.get("name", Path(source).stem)
    if not isinstance(name, str):
        raise InputError("expected a string", key="name")
    description = data.get("description")
    if description is not None and not isinstance(description, str):
        raise InputError("expected a string", key="description")
    ref = data.get("scenario")
    if not isinstance(ref, str) or not ref:
        raise InputError("is required: a scenario file (relative to the sweep file), "
                         "example:NAME or thesis:NAME", key="scenario")
    if ref.startswith((EXAMPLE_PREFIX, THESIS_PREFIX)):
        resolved = ref
    else:
        p = Path(ref)
        resolved = str((p if p.is_absolute() or base is None else base / p).resolve())
    try:
        scenario_data, _, scenario_base = read_file(resolved)
    except InputError as exc:
        raise InputError(exc.one_line(), key="scenario") from None

    fixed = _entries(data, "set", lambda v: False)
    warnings: list[str] = []
    grid: dict[str, list[Any]] = {}
    if "grid" in data and not _table(data, "grid"):
        raise InputError("is an empty table; give the dotted keys to sweep, each with a list "
                         "of values, or leave [grid] out", key="[grid]")
    for key, values in _entries(data, "grid", lambda v: False).items():
        where = f"[grid] {key}"
        if not isinstance(values, list):
            raise InputError(f"expected a list of values, got {_short(values)}", key=where)
        if not values:
            raise InputError("is an empty list; expected the values to sweep", key=where)
        grid[key] = _unique(values, where, source, warnings)
    random_table = dict(_table(data, "random"))
    samples, seed = 0, 0
    random: dict[str, dict[str, Any]] = {}
    if "random" in data:
        n = random_table.pop("n", None)
        seed = seed_value(random_table.pop("seed", 0), "[random] seed")
        for key, spec in _entries({"random": random_table}, "random", lambda v: any(
                k in DISTRIBUTIONS for k in v)
                or not all(isinstance(x, dict) for x in v.values())).items():
            random[key] = _distribution(spec, f"[random] {key}")
        if not random:
            raise InputError("gives no key to sample (e.g. \"simulation.x0\" = {box = "
                             "[[-1, 1], [-1, 1]]})", key="[random]")
        if n is None:
            raise InputError("is required: the number of samples", key="[random] n")
        samples = positive_int(n, "[random] n")
    if not grid and not random:
        raise InputError("nothing to sweep: the file has no [grid] lists and no [random] "
                         "keys; give [grid] \"section.key\" = [values, ...] or [random] "
                         "samples", key="[grid]")
    for key in random:
        if key in grid:
            raise InputError("is also in [grid]; a key is either swept on the grid or "
                             "sampled", key=f"[random] {key}")
    for key in fixed:
        if key in grid or key in random:
            raise InputError(f"is also in [{'grid' if key in grid else 'random'}]; [set] "
                             "gives the keys that are not swept", key=f"[set] {key}")
    _check_nesting(fixed, grid, random)
    given = {**dict.fromkeys(fixed, "[set]"), **dict.fromkeys(grid, "[grid]"),
             **dict.fromkeys(random, "[random]")}
    unset = unset_keys(data.get("unset", []), "unset", given)
    unset += [k for k in unset_keys(extra_unset, UNSET_OPTION, given) if k not in unset]
    strategies = _table(data, "strategies")
    named: dict[str, str] = {}
    for key, table in strategies.items():
        info = registry.lookup(key, key=f"[strategies] {key}")
        if not isinstance(table, dict):
            raise InputError("expected a table of [controller] keys", key=f"[strategies] {key}")
        if info.name in named:
            raise InputError(f"names the strategy {info.name!r}, as [strategies] "
                             f"{named[info.name]} does; give its keys once",
                             key=f"[strategies] {key}")
        named[info.name] = key
    allow_large = boolean(data.get("allow_large", False), "allow_large")
    sweep = Sweep(name=name, source=source, scenario=resolved, scenario_data=scenario_data,
                  scenario_base=scenario_base, fixed=fixed, unset=unset, grid=grid,
                  random=random,
                  samples=samples, seed=seed, strategies=strategies, description=description,
                  allow_large=allow_large, warnings=warnings)
    sweep.base_data()          # a removed or set key through a value that is not a table
    if len(sweep) > MAX_CELLS and not allow_large:
        points = math.prod(len(v) for v in grid.values())
        shape = " x ".join([f"{points} grid points"] * bool(grid)
                           + [f"{samples} samples"] * bool(samples))
        raise InputError(f"the sweep expands to {len(sweep):.3g} cells ({shape}), over the "
                         f"size budget (cells <= "
                         f"{MAX_CELLS:g}), which keeps a sweep's store and run time bounded; "
                         "split it, or set allow_large = true at the top of the sweep file "
                         "to run it anyway", key="[grid]" if points > 1 else "[random] n")
    return sweep


def _check_nesting(fixed: dict[str, Any], grid: dict[str, Any], random: dict[str, Any]
                   ) -> None:
    """No key inside another one, except a swept key inside a ``[set]`` table (the cell's
    value goes over the table): one of the two would silently replace the other."""
    where = {**{k: f"[set] {k}" for k in fixed}, **{k: f"[grid] {k}" for k in grid},
             **{k: f"[random] {k}" for k in random}}
    for outer in where:
        for inner in where:
            if inner.startswith(outer + ".") and not (outer in fixed and inner not in fixed):
                raise InputError(f"is inside {where[outer]}, which sets it too; give each key "
                                 "once", key=where[inner])


def _short(value: Any, limit: int = 60) -> str:
    text = repr(value)
    return text if len(text) <= limit else text[:limit - 3] + "..."


def finite(value: Any) -> bool:
    """A real number (not a boolean) that is finite."""
    return (isinstance(value, int | float) and not isinstance(value, bool)
            and math.isfinite(value))


def _distribution(spec: Any, where: str) -> dict[str, Any]:
    expected = ("expected {box = [[lo, hi], ...]}, {uniform = [lo, hi]} or {choice = [v1, "
                "v2, ...]}")
    if not isinstance(spec, dict):
        raise InputError(f"expected a distribution, got {_short(spec)}; {expected}", key=where)
    unknown = [k for k in spec if k not in DISTRIBUTIONS]
    if unknown:
        raise InputError(f"unknown distribution {unknown[0]!r}; {expected}", key=where)
    if len(spec) != 1:
        raise InputError(f"gives {len(spec)} distributions; {expected}", key=where)
    (kind, arg), = spec.items()

    def interval(pair: Any, label: str) -> list[float]:
        if (not isinstance(pair, list) or len(pair) != 2 or not all(map(finite, pair))
                or pair[0] > pair[1]):
            raise InputError(f"expected [lo, hi] with finite numbers lo <= hi, got "
                             f"{_short(pair)}", key=label)
        return [float(pair[0]), float(pair[1])]

    if kind == "box":
        if not isinstance(arg, list) or not arg:
            raise InputError(f"expected a list of [lo, hi] pairs, got {_short(arg)}",
                             key=f"{where}.box")
        return {"box": [interval(p, f"{where}.box") for p in arg]}
    if kind == "uniform":
        return {"uniform": interval(arg, f"{where}.uniform")}
    if not isinstance(arg, list) or not arg:
        raise InputError(f"expected a non-empty list of values, got {_short(arg)}",
                         key=f"{where}.choice")
    return {"choice": arg}
