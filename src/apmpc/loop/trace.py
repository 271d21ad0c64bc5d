"""A delay-and-loss trace (a CSV file of ``time, delay, lost`` rows), read and validated, for
the ``"trace"`` loss and delay model (:mod:`apmpc.loop.channel_models`)."""

from __future__ import annotations

import csv
import hashlib
import io
import math
import os
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import InputError
from .protocol import TIME_TOLERANCE

TRACE_COLUMNS = ("time", "delay", "lost")
"""The columns of a trace file (its header row names them, in any order)."""
MAX_TRACE_BYTES = 64 * 2**20
"""Largest trace file read."""
_TRUE, _FALSE = ("1", "true"), ("0", "false")


class Trace:
    """A delay-and-loss trace: rows ``(time, delay, lost)``, times strictly increasing.

    A message sent at ``t`` takes the row with the largest ``time <= t`` (to within
    :data:`~apmpc.loop.protocol.TIME_TOLERANCE`); a message sent before the first row takes
    the first row, one sent after the last row the last row.

    Parameters
    ----------
    time, delay : array_like
        Send times and delays (seconds of scenario time); the delay of a lost row may be NaN.
    lost : array_like of bool
        Whether a message sent in that row's span is lost.
    path : str, optional
        The file the rows came from (for :meth:`describe`).
    sha256 : str, optional
        The file's SHA-256 (for :meth:`describe`).
    """

    def __init__(self, time: Any, delay: Any, lost: Any, *, path: str | None = None,
                 sha256: str | None = None):
        self.time = np.asarray(time, float)
        self.delay = np.asarray(delay, float)
        self.lost = np.asarray(lost, bool)
        self.path, self.sha256 = path, sha256
        kept = self.delay[~self.lost]
        self.delay_min = float(kept.min()) if kept.size else 0.0
        self.delay_max = float(kept.max()) if kept.size else 0.0

    def __len__(self) -> int:
        return int(self.time.size)

    def row(self, t: float) -> int:
        """The index of the row a message sent at ``t`` takes."""
        i = int(np.searchsorted(self.time, t + TIME_TOLERANCE, side="right")) - 1
        return max(i, 0)

    @property
    def can_lose(self) -> bool:
        return bool(self.lost.any())

    def describe(self) -> dict[str, Any]:
        return {"trace": self.path if self.path is not None else "<rows>",
                "trace_rows": len(self), "trace_sha256": self.sha256}

    @classmethod
    def from_rows(cls, rows: Any) -> Trace:
        """A trace from a sequence of ``(time, delay, lost)`` rows (validated like a file)."""
        try:
            table = [list(r) for r in rows]
        except TypeError:
            raise InputError("expected a file name or a sequence of (time, delay, lost) rows",
                             key="trace") from None
        cells: list[tuple[int | None, list[str]]] = [
            (None, ["time", "delay", "lost"]), *[(None, [_cell(v) for v in r]) for r in table]]
        return _parse(cells, "trace rows", None, None)

    @classmethod
    def read(cls, path: str | os.PathLike[str]) -> Trace:
        """Read and validate a trace file (CSV with the header ``time, delay, lost``).

        Raises
        ------
        InputError
            With ``key = "trace"`` and a one-line message naming the file, the row (and its
            line) and the column at fault.
        """
        p = Path(path)
        name = str(p)
        if not p.is_file():
            raise InputError(f"trace file {name!r} not found" if not p.exists() else
                             f"trace {name!r} is not a regular file", key="trace")
        try:
            raw = p.read_bytes()
        except OSError as exc:
            raise InputError(f"cannot read the trace file {name!r}: {exc.strerror}",
                             key="trace") from None
        if len(raw) > MAX_TRACE_BYTES:
            raise InputError(f"trace file {name!r} is {len(raw)} bytes; at most "
                             f"{MAX_TRACE_BYTES} are read", key="trace")
        try:
            text = raw.decode("utf-8-sig")
        except UnicodeDecodeError as exc:
            raise InputError(f"trace file {name!r} is not UTF-8 text (byte {exc.start})",
                             key="trace") from None
        if "\x00" in text:
            raise InputError(f"trace file {name!r} contains NUL bytes; a trace is CSV text",
                             key="trace")
        reader = csv.reader(io.StringIO(text, newline=""))
        cells: list[tuple[int | None, list[str]]] = []
        try:
            for r in reader:
                cells.append((reader.line_num, r))
        except csv.Error as exc:
            raise InputError(f"trace file {name!r}, line {reader.line_num}: not valid CSV "
                             f"({exc})", key="trace") from None
        return _parse(cells, f"trace file {name!r}", name, hashlib.sha256(raw).hexdigest())


def _cell(v: Any) -> str:
    if isinstance(v, bool | np.bool_):
        return "true" if v else "false"
    return str(v)


def _parse(cells: list[tuple[int | None, list[str]]], where: str, path: str | None,
           sha256: str | None) -> Trace:
    """The rows of a trace, validated: ``cells`` are ``(line, [cell, ...])``, the header first
    (``line`` is the line of the file, None for rows given in Python); blank rows are
    skipped."""
    numbered = [(line, row) for line, row in cells if any(s.strip() for s in row)]
    if not numbered:
        raise InputError(f"{where} is empty; expected a header row time, delay, lost and at "
                         "least one row", key="trace")
    line, header = numbered[0]
    head = where if line is None else f"{where}, line {line}"
    names = [s.strip().lower() for s in header]
    for name in names:
        if name not in TRACE_COLUMNS:
            hint = (" (the first row must be the header time, delay, lost)"
                    if _is_number(name) else "")
            raise InputError(f"{head}: unknown column {name!r} in the header; "
                             f"expected the columns {', '.join(TRACE_COLUMNS)}{hint}",
                             key="trace")
    for name in TRACE_COLUMNS:
        if names.count(name) != 1:
            what = "is missing from" if name not in names else "appears twice in"
            raise InputError(f"{head}: column {name!r} {what} the header; "
                             f"expected the columns {', '.join(TRACE_COLUMNS)}", key="trace")
    col = {name: names.index(name) for name in TRACE_COLUMNS}
    rows = numbered[1:]
    if not rows:
        raise InputError(f"{where} has a header but no rows", key="trace")
    n = len(rows)
    time, delay, lost = np.empty(n), np.empty(n), np.zeros(n, bool)
    for i, (line, row) in enumerate(rows):
        at = f"{where}, row {i + 1}" + ("" if line is None else f" (line {line})")
        if len(row) != len(names):
            raise InputError(f"{at}: expected {len(names)} columns, got {len(row)}",
                             key="trace")
        flag = row[col["lost"]].strip().lower()
        if flag not in _TRUE + _FALSE:
            raise InputError(f"{at}, column 'lost': expected 0, 1, true or false, got "
                             f"{row[col['lost']]!r}", key="trace")
        lost[i] = flag in _TRUE
        t = _number(row[col["time"]], f"{at}, column 'time'")
        if t < 0:
            raise InputError(f"{at}, column 'time': expected a time >= 0 (a run starts at "
                             f"t = 0), got {t:g}", key="trace")
        if i > 0 and not t > time[i - 1]:
            raise InputError(f"{at}, column 'time': times must increase strictly, but {t:g} "
                             f"follows {time[i - 1]:g}", key="trace")
        time[i] = t
        text = row[col["delay"]].strip()
        if not text and lost[i]:
            delay[i] = math.nan              # the delay of a lost message does not matter
            continue
        d = _number(text, f"{at}, column 'delay'")
        if d < 0:
            raise InputError(f"{at}, column 'delay': expected a number >= 0, got {d:g}",
                             key="trace")
        delay[i] = d
    if lost.all():
        raise InputError(f"{where}: every row is lost; a trace must deliver some messages",
                         key="trace")
    return Trace(time, delay, lost, path=path, sha256=sha256)


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def _number(text: str, at: str) -> float:
    try:
        v = float(text.strip())
    except ValueError:
        raise InputError(f"{at}: expected a number, got {text!r}", key="trace") from None
    if not math.isfinite(v):
        raise InputError(f"{at}: expected a finite number, got {text!r}", key="trace")
    return v
