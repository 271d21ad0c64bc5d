"""The results store of a sweep: one directory.

::

    DIR/sweep.toml        the sweep as resolved (loadable as a sweep file)
    DIR/cells.json        the expanded cells: {"keys", "total", "fingerprint", "cells": [...]}
    DIR/parts/CELL.json   one finished cell's row, written atomically as the cell finishes
    DIR/runs/CELL.json    with --keep-runs: the cell's full run result (Result.to_json)
    DIR/results.parquet   every finished cell, one row each, consolidated from the parts

A part is written whole or not at all (a temporary file, flushed to disk, renamed), so a sweep
that is interrupted or crashes loses no finished cell; ``results.parquet`` is rebuilt from the
parts at the end of every sweep (also an interrupted one), and :func:`load_sweep` reads the
parts when it is missing or stale.

**Failures.**  A write that fails (a full disk, a directory made read-only) raises
:class:`StoreError` naming the file and the OS error; the parts already written stay.  A part
is named after its cell; a file in ``parts/`` that is not ``CELL.json``, a part for a cell
outside the sweep, or a part holding another cell's row (a copy: two parts for one cell) is an
InputError naming the files, for :func:`load_sweep` and a resumed sweep alike.  A part that
cannot be read (truncated, not JSON) is an InputError naming it, except to a resumed sweep,
which runs its cell again (:func:`read_parts` with ``unreadable``).

**Columns** of ``results.parquet`` (:data:`FIRST`, the swept keys, :data:`MIDDLE`, the
metrics, :data:`LAST`): ``cell`` (int, the cell's position in the expansion), ``status``
("ok" | "failed"), ``error`` (the one-line reason of a failed cell, else null),
``wall_time_s`` (building and running the cell), one column per swept key named by its dotted
key (lists of numbers as list<double>, lists of strings as list<string>, scalars as their type,
tables and nested lists as JSON text; a key whose values mix types as text), ``scenario`` (the
scenario's name), ``strategy`` (the result's strategy; of a failed cell, the strategy it
asked for), every metric of the run result flattened with dots (``transmissions``,
``measurements``, ``ocp_solves``, ``convergence_time``, ``terminal_entry_time``, ``cost``,
``max_constraint_violation``, ``mean_interval``, ``decision_time.mean``,
``decision_time.median``, ``decision_time.max``, ``solve_time.*``, ``soft_constraints.*``
with soft rows; ``segments`` with a reference, as JSON text; null for a failed cell),
``intervals`` (list<double>: the times between consecutive transmission instants; null for a
failed cell), ``completed`` (the run finished; false for a failed cell) and ``failures`` (the
number of decisions at which the strategy failed and the loop fell back; null for a failed
cell).  The parquet schema's metadata ``apmpc.swept`` lists the swept keys and ``apmpc.total``
the number of cells of the sweep.
"""

from __future__ import annotations

import contextlib
import json
import os
import tempfile
from collections.abc import Iterable, Iterator, Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

from .._validation import file_path
from ..errors import ApmpcError, InputError

if TYPE_CHECKING:
    import pandas as pd
    import pyarrow as pa

RESULTS = "results.parquet"
PARTS = "parts"
RUNS = "runs"
SWEEP_FILE = "sweep.toml"
CELLS_FILE = "cells.json"

FIRST = ("cell", "status", "error", "wall_time_s")
MIDDLE = ("scenario", "strategy")
LAST = ("intervals", "completed", "failures")
#: The types of the columns every store has, and of the run's metrics that are not floats.
_TYPES = {"cell": "int64", "status": "string", "error": "string", "wall_time_s": "float64",
          "scenario": "string", "strategy": "string", "intervals": "list<double>",
          "completed": "bool", "failures": "int64", "transmissions": "int64",
          "measurements": "int64", "ocp_solves": "int64", "segments": "string"}


def _arrow_type(name: str) -> pa.DataType:
    import pyarrow as pa
    return {"int64": pa.int64(), "string": pa.string(), "float64": pa.float64(),
            "bool": pa.bool_(), "list<double>": pa.list_(pa.float64())}[name]


# ---------------------------------------------------------------------------------------------
# atomic files


class StoreError(ApmpcError):
    """A file of the store could not be written (``path``; ``error``: the OS error).  The
    command line prints it in one line and exits 1; the finished cells' parts stay."""

    def __init__(self, path: str | os.PathLike[str], error: OSError):
        self.path, self.error = Path(path), error
        reason = error.strerror or " ".join(str(error).split())[:200] or type(error).__name__
        super().__init__(f"cannot write {str(path)!r}: {reason}")


@contextlib.contextmanager
def _writing(path: Path) -> Iterator[None]:
    """An OSError of the block as a :class:`StoreError` naming ``path``."""
    try:
        yield
    except OSError as exc:
        raise StoreError(path, exc) from None


@contextlib.contextmanager
def _replacing(path: Path) -> Iterator[str]:
    """A temporary file next to ``path`` (``.NAME.*.tmp``) for the caller to write; once the
    block ends it is flushed to disk and renamed over ``path`` (removed on an error), so that
    ``path`` is whole or not there at all.  An OSError is a :class:`StoreError`."""
    with _writing(path):
        fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
        os.close(fd)
        try:
            yield tmp
            with open(tmp, "rb") as fh:
                os.fsync(fh.fileno())
            os.replace(tmp, path)
        except BaseException:
            with contextlib.suppress(OSError):
                os.unlink(tmp)
            raise


def write_atomic(path: Path, data: bytes) -> None:
    """Write ``data`` to ``path`` whole or not at all (:func:`_replacing`)."""
    with _replacing(path) as tmp, open(tmp, "wb") as fh:
        fh.write(data)


def part_path(directory: str | os.PathLike[str], cell: int) -> Path:
    return Path(directory) / PARTS / f"{int(cell)}.json"


def write_part(directory: str | os.PathLike[str], row: dict[str, Any]) -> Path:
    """Store a finished cell's row (durably: it survives a crash of the sweep)."""
    from .._json import dumps
    path = part_path(directory, row["cell"])
    with _writing(path.parent):
        path.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(path, dumps(row, indent=None).encode("utf-8"))
    return path


def write_run(directory: str | os.PathLike[str], cell: int, text: str) -> Path:
    """``DIR/runs/CELL.json``: a cell's full run result (JSON text)."""
    path = Path(directory) / RUNS / f"{int(cell)}.json"
    with _writing(path.parent):
        path.parent.mkdir(parents=True, exist_ok=True)
    write_atomic(path, text.encode("utf-8"))
    return path


def remove_part(path: Path) -> None:
    """Remove a part (one that cannot be read, whose cell runs again)."""
    with _writing(path):
        path.unlink(missing_ok=True)


def part_files(directory: str | os.PathLike[str], total: int | None = None) -> dict[int, Path]:
    """The part of each finished cell, by cell (hidden files, such as a write's temporary
    file, are not parts).

    Raises
    ------
    InputError
        A ``.json`` file of ``parts/`` not named ``CELL.json``, or (``total`` given) a part
        for a cell outside the sweep's ``total`` cells; the message names the file.
    """
    parts = Path(directory) / PARTS
    if not parts.is_dir():
        return {}
    out = {}
    for p in sorted(parts.glob("*.json")):
        if p.name.startswith("."):
            continue
        if not p.stem.isdigit() or str(int(p.stem)) != p.stem:
            raise InputError("is not a part of the sweep: parts are named CELL.json (CELL = 0, "
                             "1, ...); remove it or move it out of parts/", source=str(p))
        cell = int(p.stem)
        if total is not None and cell >= total:
            raise InputError(f"is a stray part: cell {cell} is outside the sweep's {total} "
                             f"cells (0 to {total - 1}); remove it", source=str(p))
        out[cell] = p
    return out


def finished_cells(directory: str | os.PathLike[str]) -> set[int]:
    """The cells that have a part (:func:`part_files`)."""
    return set(part_files(directory))


def _read_part(path: Path) -> tuple[dict[str, Any] | None, str]:
    """(the row of a part, "") or (None, why it cannot be read)."""
    try:
        row = json.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        return None, f"cannot read the file: {exc.strerror or exc}"
    except ValueError as exc:               # JSONDecodeError, UnicodeDecodeError
        return None, f"{type(exc).__name__}: {' '.join(str(exc).split())[:120]}"
    cell = row.get("cell") if isinstance(row, dict) else None
    if (not isinstance(cell, int) or isinstance(cell, bool)
            or row.get("status") not in ("ok", "failed")):
        return None, "not a sweep row (no integer 'cell' and 'status' ok or failed)"
    return row, ""


def read_parts(directory: str | os.PathLike[str], *, total: int | None = None,
               unreadable: list[tuple[Path, str]] | None = None) -> list[dict[str, Any]]:
    """Every stored row, by cell (the parts of :func:`part_files`).

    Parameters
    ----------
    total : int, optional
        The sweep's number of cells: a part for a cell outside it is refused.
    unreadable : list, optional
        Collects (path, reason) of the parts that cannot be read (truncated, not JSON, not a
        row), which are then left out; without it, such a part is an InputError.

    Raises
    ------
    InputError
        Naming the file: not a part's name, a stray part, a part holding another cell's row
        (two parts for one cell), an unreadable part (without ``unreadable``).
    """
    files = part_files(directory, total)
    rows = []
    for cell, path in files.items():
        row, reason = _read_part(path)
        if row is None:
            if unreadable is None:
                raise InputError(f"cannot read this part ({reason}); 'apmpc sweep ... "
                                 "--resume' runs its cell again", source=str(path))
            unreadable.append((path, reason))
            continue
        if row["cell"] != cell:
            other = files.get(row["cell"])
            raise InputError(f"holds the row of cell {row['cell']}"
                             + (f", as {str(other)!r} does: two parts for one cell; remove "
                                "the copy" if other is not None else
                                f", not of cell {cell} (a part is named after its cell); "
                                "remove it"), source=str(path))
        rows.append(row)
    return rows


def read_manifest(directory: str | os.PathLike[str]) -> dict[str, Any] | None:
    """``DIR/cells.json`` (None when absent); one that cannot be read is an InputError naming
    it."""
    path = Path(directory) / CELLS_FILE
    if not path.is_file():
        return None
    try:
        manifest = json.loads(path.read_text(encoding="utf-8"))
    except OSError as exc:
        raise InputError(f"cannot read the file: {exc.strerror or exc}",
                         source=str(path)) from None
    except ValueError as exc:
        raise InputError(f"cannot read the sweep's cells ({type(exc).__name__}: "
                         f"{' '.join(str(exc).split())[:120]})", source=str(path)) from None
    if not isinstance(manifest, dict):
        raise InputError("is not a sweep's cells.json (expected a JSON object)",
                         source=str(path))
    return manifest


# ---------------------------------------------------------------------------------------------
# the table


def _column_order(rows: Sequence[dict[str, Any]], keys: Sequence[str]) -> list[str]:
    fixed = {*FIRST, *keys, *MIDDLE, *LAST}
    metrics: dict[str, None] = {}
    for row in rows:
        for name in row:
            if name not in fixed and not name.startswith("_"):
                metrics.setdefault(name, None)
    return [*FIRST, *keys, *MIDDLE, *metrics, *LAST]


def _as_text(values: list[Any]) -> list[str | None]:
    return [None if v is None else v if isinstance(v, str) else json.dumps(v)
            for v in values]


def _column(name: str, values: list[Any], swept: bool) -> pa.Array:
    import pyarrow as pa
    if name in _TYPES and not swept:
        return pa.array(values, type=_arrow_type(_TYPES[name]))
    try:
        arr = pa.array(values)
    except (pa.ArrowInvalid, pa.ArrowTypeError, OverflowError):
        return pa.array(_as_text(values), type=pa.string())
    if pa.types.is_null(arr.type):          # every value null: a metric never reached
        return pa.array(values, type=pa.string() if swept else pa.float64())
    if pa.types.is_list(arr.type) and pa.types.is_integer(arr.type.value_type):
        return pa.array(values, type=pa.list_(pa.float64()))
    return arr


def rows_table(rows: Sequence[dict[str, Any]], keys: Sequence[str] = (),
               total: int | None = None) -> pa.Table:
    """The results table of ``rows`` (the parts), ordered by cell (module docstring)."""
    import pyarrow as pa
    rows = sorted(rows, key=lambda r: r["cell"])
    names = _column_order(rows, keys)
    swept = set(keys)
    columns = [_column(n, [r.get(n) for r in rows], n in swept) for n in names]
    meta = {"apmpc.swept": json.dumps(list(keys)),
            "apmpc.total": json.dumps(total if total is not None else len(rows))}
    return pa.Table.from_arrays(columns, names=names).replace_schema_metadata(meta)


def _keys_and_total(directory: Path) -> tuple[list[str], int | None]:
    manifest = read_manifest(directory)
    if manifest is None:
        return [], None
    total = manifest.get("total")
    return list(manifest.get("keys", [])), total if isinstance(total, int) else None


def consolidate(directory: str | os.PathLike[str]) -> Path:
    """Rebuild ``DIR/results.parquet`` from the parts (atomically)."""
    import pyarrow.parquet as pq
    directory = Path(directory)
    keys, total = _keys_and_total(directory)
    table = rows_table(read_parts(directory, total=total), keys, total)
    path = directory / RESULTS
    with _replacing(path) as tmp:
        pq.write_table(table, tmp)
    return path


def _to_pandas(table: pa.Table) -> pd.DataFrame:
    import pandas as pd
    import pyarrow as pa
    frame = table.to_pandas(types_mapper={pa.int64(): pd.Int64Dtype()}.get)
    meta = table.schema.metadata or {}
    frame.attrs["swept"] = json.loads(meta.get(b"apmpc.swept", b"[]"))
    total = meta.get(b"apmpc.total")
    frame.attrs["total"] = json.loads(total) if total is not None else len(frame)
    return frame


def _parquet(path: Path, read: Any) -> Any:
    """``read(path)`` (pyarrow); a file it cannot read is an InputError naming it."""
    try:
        return read(path)
    except Exception as exc:        # OSError, ArrowInvalid: not parquet, truncated
        raise InputError(f"cannot read the sweep's table ({type(exc).__name__}: "
                         f"{' '.join(str(exc).split())[:160]})", source=str(path)) from None


def load_sweep(directory: str | os.PathLike[str]) -> pd.DataFrame:
    """The results of a sweep as a pandas DataFrame, one row per finished cell (the columns
    of the module docstring; integer columns are pandas' nullable ``Int64``, lists are arrays).

    ``directory`` is the sweep's ``--out`` directory (or its ``results.parquet``).  When the
    consolidated table is missing or stale (another number of rows than of parts, or older
    than a part: a sweep still running, or killed), the rows are read from the parts.
    ``frame.attrs["swept"]`` lists the swept keys and ``frame.attrs["total"]`` the number of
    cells of the sweep (more than ``len(frame)`` while cells are missing).

    Raises
    ------
    InputError
        Naming the file: no sweep there, a table or ``cells.json`` that cannot be read, a part
        that cannot be read, a stray part or two parts for one cell (:func:`read_parts`).
    """
    import pyarrow.parquet as pq
    path = Path(file_path(directory, "directory"))
    if path.is_file() and path.suffix == ".parquet":
        return _to_pandas(_parquet(path, pq.read_table))
    results = path / RESULTS
    keys, total = _keys_and_total(path)
    done = part_files(path, total)
    if results.is_file():
        meta = _parquet(results, pq.read_metadata)
        written = results.stat().st_mtime_ns
        if not done or (meta.num_rows == len(done)
                        and all(p.stat().st_mtime_ns <= written for p in done.values())):
            return _to_pandas(_parquet(results, pq.read_table))
    if not done:
        if not path.is_dir():
            raise InputError("is a file; expected the --out directory of a sweep (or its "
                             "results.parquet)" if path.exists() else "no such directory; "
                             "expected the --out directory of a sweep", source=str(path))
        raise InputError("holds no sweep results (results.parquet or parts/)",
                         source=str(path))
    return _to_pandas(rows_table(read_parts(path, total=total), keys, total))


def flatten(value: Any, prefix: str = "") -> Iterable[tuple[str, Any]]:
    """(dotted name, store value) of a metric: tables flatten with dots, lists of numbers
    become lists of floats, lists of strings stay, anything else nested becomes JSON text."""
    if isinstance(value, dict):
        for k, v in value.items():
            yield from flatten(v, f"{prefix}.{k}" if prefix else str(k))
        return
    yield prefix, store_value(value)


def store_value(value: Any) -> Any:
    """A value as the store holds it (:func:`flatten`; a table as JSON text)."""
    if isinstance(value, list | tuple):
        if all(isinstance(v, int | float) and not isinstance(v, bool) for v in value):
            return [float(v) for v in value]
        if all(isinstance(v, str) for v in value):
            return list(value)
        return json.dumps(value)
    if isinstance(value, dict):
        return json.dumps(value)
    return value
