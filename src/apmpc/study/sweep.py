"""Parameter sweeps: the sweep file, its cells, and running them (serially, or on Dask).

A sweep file names a scenario and the dotted scenario keys to vary::

    name = "loss-study"                     # optional (default: the file's stem)
    scenario = "cart-pendulum.toml"         # relative to this file, example:NAME or thesis:NAME
    unset = ["estimator", "plant.process_noise"]   # optional: dotted keys (or sections) of
                                            # the scenario removed in every cell
    [set]                                   # optional: dotted keys set in every cell
    "simulation.duration" = 10.0
    [grid]                                  # full factorial over dotted scenario keys
    "controller.strategy" = ["periodic", "multiple-discretizations"]
    "channel.loss" = [0.0, 0.1, 0.2]
    [random]                                # optional: n samples, seeded
    n = 50
    seed = 0
    "simulation.x0" = { box = [[-1, 1], [-0.5, 0.5], [-0.2, 0.2], [-0.5, 0.5]] }
    "channel.seed" = { choice = [1, 2, 3] }
    "disturbance.bound" = { uniform = [0.0, 0.01] }
    [strategies]                            # optional: [controller] keys per strategy
    multiple-discretizations = { M = 10 }

**Cells.**  The cells are every point of the grid (the product of the ``[grid]`` lists, the
first key varying slowest) combined with every random sample: cell ``g * n + r`` is grid point
``g`` with sample ``r`` (``n`` samples, or 1 without ``[random]``), so every grid point sees
the same samples.  The samples are drawn once, from ``numpy.random.default_rng(seed)``: for
each sample in turn, each ``[random]`` key in the file's order; ``box`` draws one uniform
number per ``[lo, hi]`` pair (a list, e.g. an initial state), ``uniform`` one number,
``choice`` one of the values.  Keys may be quoted dotted keys (``"channel.loss"``) or TOML's
dotted keys and sub-tables (``channel.loss = [...]``, ``[grid.channel]``); in ``[set]`` a
sub-table sets its entries one by one.  A key given twice (quoted and dotted), or inside
another given key (``channel`` and ``channel.loss``; but a swept key may sit inside a
``[set]`` table), is an error naming both; so is a file with nothing to sweep (no ``[grid]``
list and no ``[random]`` key) or an empty ``[grid]``.  A value repeated in a ``[grid]`` list
is warned about (:attr:`Sweep.warnings`) and runs once.  A sweep expands to at most
:data:`MAX_CELLS` cells unless the file sets ``allow_large = true`` at its top level.

**A cell's scenario** is the scenario's table with, in order: the ``unset`` keys removed
(and those of ``apmpc sweep --unset``; :func:`~apmpc.scenario.overrides.unset_keys`: a
removed key that ``[set]``, ``[grid]`` or ``[random]`` also gives, or that lies inside one
of their keys, is an error, but a given key may sit inside a removed section, which it then
replaces); ``[set]``; the switch to the cell's ``controller.strategy`` if it sweeps one
(the scenario's ``[controller]`` keys that the new strategy does not take are dropped,
:func:`apmpc.scenario.overrides.controller_for`); the ``[strategies]`` keys of the cell's
strategy; the cell's own keys.  Each cell is a full run of that scenario
(:meth:`~apmpc.scenario.loading.Scenario.run`), recorded as one row of the store
(:mod:`apmpc.study.store`); a cell whose scenario is bad input, or whose run raises, is a
*failed* row with the one-line reason, and the sweep goes on.

**Running** (:func:`run_sweep`).  On Dask distributed by default: a ``LocalCluster`` of
``workers`` processes (default ``os.cpu_count()``), one thread each, BLAS limited to one
thread (``OMP_NUM_THREADS=1`` etc. in the workers' environment, and threadpoolctl in the
task), Dask's statistical profiler off (:data:`WORKER_CONFIG`) and SIGINT ignored in the
workers (the sweep's process stops them); or an existing cluster
(``scheduler="tcp://HOST:PORT"``, used as it is: every worker needs apmpc and the scenario's
files).  One task per cell (``client.submit``, ``pure=False``, ``retries=1``); at most a few
tasks per worker thread are in flight and the rest are submitted as cells finish
(``as_completed``).  Each task returns a plain row; every finished row is written to the store
at once.  A worker that dies (killed, out of memory) makes the scheduler run its cells again
elsewhere (a finished cell whose result died with it too); a cell that kills
``distributed.scheduler.allowed-failures`` + 1 workers (default 4) is recorded as failed
(``KilledWorker``), and a task cancelled from outside (a restarted scheduler) is submitted
again twice, then recorded as failed: no cell goes missing from a sweep that ran to its end.
``serial=True`` runs the cells one after the other in this process, without Dask.  A script
that runs a sweep on the LocalCluster needs the ``if __name__ == "__main__":`` guard (its
worker processes are spawned, and import the main module).

**Stopping.**  ``stop()`` (polled between cells, and every 50 ms on Dask) ends the sweep
early: nothing more is submitted, the tasks in flight are cancelled, the cluster is closed, and
every finished cell is kept (:attr:`SweepOutcome.interrupted`); ``resume=True`` later runs
only the cells without a row.
"""

from __future__ import annotations

import contextlib
import hashlib
import itertools
import json
import logging
import math
import os
import re
import time
import uuid
from collections import deque
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .._validation import boolean, file_path, instance, not_below_a_file, positive_int
from .._validation import seed as seed_value
from ..errors import InputError
from ..scenario import registry
from ..scenario.loading import (
    EXAMPLE_PREFIX,
    THESIS_PREFIX,
    _check_keys,
    _first_line,
    _read,
)
from ..scenario.overrides import UNSET_OPTION, apply_overrides, check_key, unset_keys
from . import store

SWEEP_KEYS = ("name", "description", "scenario", "unset", "set", "grid", "random",
              "strategies", "allow_large")
DISTRIBUTIONS = ("box", "uniform", "choice")
#: The size budget of a sweep: the largest number of cells it may expand to, unless the file
#: sets ``allow_large = true`` (as ``[simulation] allow_large`` lifts a scenario's budget).
MAX_CELLS = 10**5
#: The environment of the workers of the LocalCluster: one BLAS thread each (the matrices are
#: small, and idle BLAS threads spin whole cores).
BLAS_ENV = {"OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1", "MKL_NUM_THREADS": "1",
            "BLIS_NUM_THREADS": "1", "VECLIB_MAXIMUM_THREADS": "1", "NUMEXPR_NUM_THREADS": "1"}
#: The Dask configuration of the LocalCluster's workers: no statistical profiler (sampling the
#: worker's stack every 10 ms holds the GIL: measured, 25 % more time per cell of Fig. 4.13).
WORKER_CONFIG = {"distributed.worker.profile.enabled": False}
#: How often a task cancelled from outside is submitted again before its cell is failed.
RESUBMISSIONS = 2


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
        data, _, base = _read(shipped[name])
        return sweep_from_dict(data, source=name, base=base, unset=unset)
    data, source, base = _read(Path(name))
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
    _check_keys(data, SWEEP_KEYS, "(top level)")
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
        scenario_data, _, scenario_base = _read(resolved)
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


def _finite(value: Any) -> bool:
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
        if (not isinstance(pair, list) or len(pair) != 2 or not all(map(_finite, pair))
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


# ---------------------------------------------------------------------------------------------
# one cell (runs in a Dask worker, or here with serial=True)

_BLAS_LIMITED = False


def _limit_blas() -> None:
    """One BLAS thread in this process (once)."""
    global _BLAS_LIMITED
    if not _BLAS_LIMITED:
        from threadpoolctl import threadpool_limits
        threadpool_limits(limits=1, user_api="blas")
        _BLAS_LIMITED = True


def _requested_strategy(data: dict[str, Any]) -> str | None:
    ctl = data.get("controller")
    name = ctl.get("strategy") if isinstance(ctl, dict) else None
    if name is None:
        return None
    try:
        return registry.lookup(name).name
    except InputError:
        return str(name)


def _scenario_name(data: dict[str, Any], source: str) -> str:
    name = data.get("name")
    return name if isinstance(name, str) else Path(source).stem


def cell_spec(sweep: Sweep, cell: Cell, *, keep_run: bool = False,
              base_data: dict[str, Any] | None = None) -> dict[str, Any]:
    """What :func:`run_cell` needs (plain values, sent to a worker)."""
    return {"cell": cell.index, "values": cell.values,
            "data": sweep.base_data() if base_data is None else base_data,
            "strategies": sweep.strategies, "source": sweep.scenario,
            "base": None if sweep.scenario_base is None else str(sweep.scenario_base),
            "keep_run": keep_run}


#: The entries of a cell's spec (:func:`cell_spec`): the types each holds, and how to say it.
_SPEC_ENTRIES: dict[str, tuple[type | tuple[type, ...], str]] = {
    "values": (dict, "a table of the cell's dotted keys"),
    "data": (dict, "a scenario table"),
    "strategies": (dict, "a table of [controller] keys per strategy"),
    "source": (str, "the scenario's name (a string)"),
    "base": ((str, type(None)), "a directory (a string) or None"),
}


def _check_spec(spec: Any) -> None:
    """InputError naming the entry unless ``spec`` is a cell's spec as :func:`cell_spec`
    makes it."""
    instance(spec, "spec", dict, "a cell's spec (a dict made by cell_spec)")
    positive_int(spec.get("cell"), "spec['cell']", minimum=0)
    for name, (kinds, what) in _SPEC_ENTRIES.items():
        if name not in spec:
            raise InputError(f"is missing; expected {what} (a spec made by cell_spec)",
                             key=f"spec[{name!r}]", source="argument")
        instance(spec[name], f"spec[{name!r}]", kinds, what)
    boolean(spec.get("keep_run", False), "spec['keep_run']")


def run_cell(spec: dict[str, Any]) -> dict[str, Any]:
    """Build and run one cell's scenario; its row for the store (a plain dict).  Every
    exception of the cell (bad input with its one-line message, or anything else) makes a
    failed row; only a stop request (KeyboardInterrupt) propagates, and a ``spec`` that is not
    one :func:`cell_spec` makes (a missing entry, a wrong type) is an InputError."""
    from ..loop.metrics import transmission_instants
    from ..scenario.loading import scenario_from_dict
    _check_spec(spec)
    _limit_blas()
    t0 = time.perf_counter()
    data = spec["data"]
    row: dict[str, Any] = {"cell": spec["cell"], "status": "ok", "error": None,
                           "wall_time_s": None,
                           **{k: store.store_value(v) for k, v in spec["values"].items()},
                           "scenario": _scenario_name(data, spec["source"]),
                           "strategy": _requested_strategy(data)}
    try:
        data = apply_overrides(data, spec["values"], strategy_keys=spec["strategies"],
                               key=f"cell {spec['cell']}")
        row["scenario"] = _scenario_name(data, spec["source"])
        row["strategy"] = _requested_strategy(data)
        base = None if spec["base"] is None else Path(spec["base"])
        sc = scenario_from_dict(data, source=spec["source"], base=base)
        result = sc.run()
        if result.interrupted:
            raise KeyboardInterrupt()
        row["scenario"], row["strategy"] = result.scenario, result.strategy
        row.update(store.flatten(result.metrics))
        instants = transmission_instants(result.report_times, sc.duration)
        row["intervals"] = np.diff(instants).tolist()
        row["completed"] = bool(result.completed)
        row["failures"] = len(result.failures)
        if spec.get("keep_run"):
            row["_run"] = result.to_json()
    except InputError as exc:
        row = _fail(row, exc.one_line(), spec["values"])
    except Exception as exc:
        row = _fail(row, f"{type(exc).__name__}: {_first_line(exc)}", spec["values"])
    row["wall_time_s"] = time.perf_counter() - t0
    return row


def _fail(row: dict[str, Any], reason: str, swept: Iterable[str]) -> dict[str, Any]:
    """``row`` as a failed cell's: its first columns, swept values, scenario and strategy,
    the reason, and no metrics."""
    keep = {*store.FIRST, *swept, *store.MIDDLE}
    failed = {k: v for k, v in row.items() if k in keep}
    failed.update(status="failed", error=reason, intervals=None, completed=False,
                  failures=None)
    return failed


def failed_row(spec: dict[str, Any], reason: str) -> dict[str, Any]:
    """The row of a cell that did not return one (its worker died, ...)."""
    data = spec["data"]
    row = {"cell": spec["cell"], "status": "ok", "error": None, "wall_time_s": None,
           **{k: store.store_value(v) for k, v in spec["values"].items()},
           "scenario": _scenario_name(data, spec["source"]),
           "strategy": _requested_strategy(data)}
    return _fail(row, reason, spec["values"])


# ---------------------------------------------------------------------------------------------
# running a sweep


@dataclass
class SweepOutcome:
    """What :func:`run_sweep` did.

    Attributes
    ----------
    out : Path
        The store's directory.
    total : int
        Cells of the sweep.
    ok, failed : int
        Cells with a row, by status (those of earlier runs included, with ``resume``).
    ran : int
        Cells run by this call.
    interrupted : bool
        ``stop()`` ended the sweep early (``total - ok - failed`` cells have no row).
    elapsed_s, startup_s : float
        Wall time of the call, and of starting (or connecting to) the cluster.
    failures : list of (int, str)
        The failed cells and their reasons.
    warnings : list of str
        One line each: the sweep file's (:attr:`Sweep.warnings`), and the unreadable parts a
        resumed sweep removed to run their cells again.
    """

    out: Path
    total: int
    ok: int = 0
    failed: int = 0
    ran: int = 0
    interrupted: bool = False
    elapsed_s: float = 0.0
    startup_s: float = 0.0
    failures: list[tuple[int, str]] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)

    @property
    def missing(self) -> int:
        """Cells without a row."""
        return self.total - self.ok - self.failed


def _prepare(sweep: Sweep, out: Path, resume: bool, outcome: SweepOutcome,
             notice: Callable[[str], None]) -> list[Cell]:
    """Check and set up the store's directory; the cells still to run.  With ``resume``, a
    part that cannot be read is removed and its cell runs again (``notice`` says so)."""
    not_below_a_file(out, "--out", directory=True)
    try:
        out.mkdir(parents=True, exist_ok=True)
        (out / store.PARTS).mkdir(exist_ok=True)
        store.write_atomic(out / ".write-test", b"")
        (out / ".write-test").unlink()
    except (OSError, store.StoreError) as exc:
        error = exc.error if isinstance(exc, store.StoreError) else exc
        raise InputError(f"cannot write into directory {str(out)!r}: "
                         f"{error.strerror or error}", key="--out") from None
    manifest = sweep.manifest()
    old = store.read_manifest(out)
    done = store.finished_cells(out)
    if (old is not None or done) and not resume:
        raise InputError(f"{str(out)!r} already holds a sweep ({len(done)} cells done); give "
                         "--resume to complete it, or another --out", key="--out")
    if old is not None and old.get("fingerprint") != manifest["fingerprint"]:
        raise InputError(f"{str(out)!r} holds another sweep ({old.get('sweep')}, "
                         f"{old.get('total')} cells): its scenario, unset, [set], "
                         "[strategies] or cells differ from this one's; give another --out",
                         key="--resume")
    unreadable: list[tuple[Path, str]] = []
    rows = store.read_parts(out, total=outcome.total, unreadable=unreadable)
    store.write_atomic(out / store.SWEEP_FILE, sweep.to_toml().encode("utf-8"))
    store.write_atomic(out / store.CELLS_FILE, json.dumps(manifest, indent=1).encode("utf-8"))
    for path, reason in unreadable:
        store.remove_part(path)
        notice(f"{path}: cannot read this part ({reason}); removed, its cell runs again")
    for row in rows:
        _count(outcome, row)
    finished = {row["cell"] for row in rows}
    return [c for c in sweep.cells() if c.index not in finished]


def _count(outcome: SweepOutcome, row: dict[str, Any]) -> None:
    if row["status"] == "ok":
        outcome.ok += 1
    else:
        outcome.failed += 1
        outcome.failures.append((row["cell"], row["error"]))


def run_sweep(sweep: Sweep | str | os.PathLike[str], out: str | os.PathLike[str], *,
              workers: int | None = None, scheduler: str | None = None, serial: bool = False,
              resume: bool = False, keep_runs: bool = False,
              progress: Callable[[int, int, int], None] | None = None,
              stop: Callable[[], bool] | None = None,
              notice: Callable[[str], None] | None = None) -> SweepOutcome:
    """Run a sweep into the store ``out`` (module docstring; :mod:`apmpc.study.store`).

    Parameters
    ----------
    sweep : Sweep or path
        The sweep (:func:`read_sweep`).
    out : path
        The store's directory (created).  One that already holds a sweep needs ``resume``.
    workers : int, optional
        Processes of the LocalCluster (default ``os.cpu_count()``).
    scheduler : str, optional
        ``tcp://HOST:PORT`` of an existing Dask cluster, used as it is.
    serial : bool
        Run the cells in this process, one after the other, without Dask.
    resume : bool
        Run only the cells without a row (the store must hold the same sweep).
    keep_runs : bool
        Also write each cell's full run result to ``out/runs/CELL.json``.
    progress : callable, optional
        ``progress(ok, failed, total)``, at the start and whenever a cell finishes.
    stop : callable, optional
        Polled while the sweep runs: True ends it early, keeping the finished cells.
    notice : callable, optional
        ``notice(line)`` for each warning as it arises (they are also in
        :attr:`SweepOutcome.warnings`).

    Raises
    ------
    InputError
        Conflicting options, an empty ``out``, one that is a file or holds another sweep (or
        stray parts, :func:`apmpc.study.store.read_parts`), an unreachable scheduler.
    apmpc.study.store.StoreError
        A file of the store could not be written (a full disk, ...): the sweep stops, and
        every cell finished until then keeps its part (``resume`` runs the rest).
    """
    t_start = time.perf_counter()
    instance(sweep, "sweep", (Sweep, str, os.PathLike), "a Sweep (read_sweep) or the path "
             "of a sweep file")
    out = file_path(out, "--out")
    for name, flag in (("serial", serial), ("resume", resume), ("keep_runs", keep_runs)):
        boolean(flag, name)
    for name, hook in (("progress", progress), ("stop", stop), ("notice", notice)):
        if hook is not None:
            instance(hook, name, Callable, "a function (or None)")
    if not isinstance(sweep, Sweep):
        sweep = read_sweep(sweep)
    if workers is not None and scheduler is not None:
        raise InputError("give either --workers (a local cluster) or --scheduler (an "
                         "existing one), not both", key="--scheduler")
    if serial and (workers is not None or scheduler is not None):
        raise InputError("--serial runs in this process; it takes no --workers or "
                         "--scheduler", key="--serial")
    if workers is not None:
        workers = positive_int(workers, "--workers")
    if scheduler is not None and (not isinstance(scheduler, str)
                                  or not re.fullmatch(r"[a-z]+://\S+", scheduler)):
        raise InputError(f"expected the address of a Dask scheduler, tcp://HOST:PORT, got "
                         f"{scheduler!r}", key="--scheduler")
    if not out.strip():
        raise InputError("expected a directory, got an empty path (the current directory is "
                         "written as '.')", key="--out")
    out = Path(out)
    outcome = SweepOutcome(out=out, total=len(sweep))

    def warn(line: str) -> None:
        outcome.warnings.append(line)
        if notice is not None:
            notice(line)

    for line in sweep.warnings:
        warn(line)
    pending = _prepare(sweep, out, resume, outcome, warn)
    stop = stop or (lambda: False)
    base = sweep.base_data() if pending else {}
    specs = [cell_spec(sweep, c, keep_run=keep_runs, base_data=base) for c in pending]

    def record(row: dict[str, Any]) -> None:
        run = row.pop("_run", None)
        if run is not None:
            store.write_run(out, row["cell"], run)
        store.write_part(out, row)
        outcome.ran += 1
        _count(outcome, row)
        if progress is not None:
            progress(outcome.ok, outcome.failed, outcome.total)

    if progress is not None:
        progress(outcome.ok, outcome.failed, outcome.total)
    try:
        if specs and serial:
            outcome.interrupted = _run_serial(specs, record, stop)
        elif specs:
            outcome.interrupted = _run_dask(specs, record, stop, workers, scheduler, outcome)
    except BaseException:
        with contextlib.suppress(store.StoreError):     # the first failure is the one told
            store.consolidate(out)
        raise
    store.consolidate(out)
    outcome.elapsed_s = time.perf_counter() - t_start
    return outcome


def _run_serial(specs: list[dict[str, Any]], record: Callable[[dict[str, Any]], None],
                stop: Callable[[], bool]) -> bool:
    for spec in specs:
        if stop():
            return True
        try:
            row = run_cell(spec)
        except KeyboardInterrupt:
            return True
        record(row)
    return False


def open_cluster(workers: int | None, scheduler: str | None) -> tuple[Any, Any]:
    """(client, cluster we started or None)."""
    from distributed import Client, LocalCluster
    if scheduler is not None:
        try:
            return Client(scheduler, timeout="20s", set_as_default=False), None
        except (OSError, TimeoutError, ValueError) as exc:
            raise InputError(f"cannot connect to the Dask scheduler at {scheduler!r}: "
                             f"{_first_line(exc)}", key="--scheduler") from None
    import dask
    with dask.config.set(WORKER_CONFIG):    # the nannies pass it on to their workers
        cluster = LocalCluster(n_workers=workers or os.cpu_count() or 1,
                               threads_per_worker=1, processes=True, dashboard_address=None,
                               silence_logs=logging.ERROR, env=dict(BLAS_ENV))
    client = None
    try:
        from ._worker import WorkerSetup
        client = Client(cluster, set_as_default=False)
        client.register_plugin(WorkerSetup())
        return client, cluster
    except BaseException:
        if client is not None:
            client.close()
        cluster.close()
        raise


def _reason(exc: BaseException | None) -> str:
    from distributed import KilledWorker
    if isinstance(exc, KilledWorker):
        return (f"KilledWorker: every worker that ran this cell died ({exc}); a cell that "
                "crashes its process (out of memory, a crash in a solver)")
    if exc is None:
        return "the task ended without a result"
    return f"{type(exc).__name__}: {_first_line(exc)}"


def _run_dask(specs: list[dict[str, Any]], record: Callable[[dict[str, Any]], None],
              stop: Callable[[], bool], workers: int | None, scheduler: str | None,
              outcome: SweepOutcome) -> bool:
    from distributed import as_completed
    if stop():
        return True
    t0 = time.perf_counter()
    client, cluster = open_cluster(workers, scheduler)
    outcome.startup_s = time.perf_counter() - t0
    token = uuid.uuid4().hex[:8]
    pending = deque(specs)
    running: dict[Any, tuple[dict[str, Any], int]] = {}
    done = as_completed(loop=client.loop)
    interrupted = False
    try:
        threads = sum(w.get("nthreads", 1)
                      for w in client.scheduler_info().get("workers", {}).values())
        window = max(8, 2 * threads)

        def submit(spec: dict[str, Any], attempt: int = 0) -> None:
            fut = client.submit(run_cell, spec, pure=False, retries=1,
                                key=f"apmpc-sweep-{token}-cell-{spec['cell']}-{attempt}")
            running[fut] = (spec, attempt)
            done.add(fut)

        def collect(fut: Any) -> None:
            spec, attempt = running.pop(fut)
            if fut.status == "finished":
                try:
                    row = fut.result()
                except Exception as exc:           # the result could not be fetched
                    row = failed_row(spec, _reason(exc))
            elif fut.status == "cancelled":
                if attempt < RESUBMISSIONS and not stop():
                    submit(spec, attempt + 1)
                    return
                row = failed_row(spec, "the task was cancelled by the cluster (a restarted "
                                       "scheduler or a lost connection), "
                                       f"{attempt + 1} times")
            elif fut.status == "error":
                try:
                    exc = fut.exception()
                except Exception as err:
                    exc = err
                row = failed_row(spec, _reason(exc))
            else:       # finished, then lost with its worker before we took it: recomputed
                running[fut] = (spec, attempt)
                done.add(fut)
                return
            record(row)

        while pending and len(running) < window:
            submit(pending.popleft())
        while running:
            if stop():
                interrupted = True
                break
            batch = done.next_batch(block=False)
            if not batch:
                time.sleep(0.05)
                continue
            for fut in batch:
                if fut in running:
                    collect(fut)
            while pending and len(running) < window and not stop():
                submit(pending.popleft())
        if pending and not running:
            interrupted = True
    except KeyboardInterrupt:
        interrupted = True
    finally:
        with contextlib.suppress(Exception, KeyboardInterrupt):    # a store not writable
            for fut in [f for f in running if f.status == "finished"]:
                collect(fut)                       # finished while we stopped: kept
        with contextlib.suppress(Exception, KeyboardInterrupt):
            client.cancel(list(running), force=True)
        try:
            client.close()
            if cluster is not None:
                cluster.close()
        except (Exception, KeyboardInterrupt):
            pass
    return interrupted
