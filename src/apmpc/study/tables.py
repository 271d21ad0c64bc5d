"""The command line's tables as text: plain columns that fit a width (a pipe or a file),
Markdown, CSV, and, on a terminal, rich's tables.

A :class:`TextTable` holds the cells as the reader sees them (strings; the first column names
the rows) and the reasons attached to cells (``notes``: a cell "not reached" and why).  Every
rendering marks such a cell "[1]" and lists the reasons under the table, so the reason is
never lost with the format.  :func:`plain` never writes a line longer than its width: it
splits a table too wide for the width into blocks of columns (each block repeating the row
names, as pandas prints wide frames) and wraps a header or a cell only when its column alone
is wider than the width (a row name: than half the width), so that every header and cell
can be found with grep.
"""

from __future__ import annotations

import csv
import io
import textwrap
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

#: The formats of ``--format`` (``table``: rich on a terminal, :func:`plain` otherwise).
FORMATS = ("table", "csv", "json", "markdown")

#: The width of the plain tables on a pipe or in a file.
PLAIN_WIDTH = 120

#: The gap between two columns of a plain table.
GAP = "  "


@dataclass
class TextTable:
    """A table of strings.

    Attributes
    ----------
    title : str
        Printed above the table.
    columns : list of str
        The headers (a header may hold line breaks); column 0 names the rows.
    rows : list of list of str
        The cells, one list per row, as wide as ``columns`` (a cell may hold line breaks).
    right : list of bool, optional
        Right-align the column (default: every column but the first).
    notes : dict of (int, int) to str
        ``(row, column) -> reason``: why a cell reads as it does ("not reached", "0 of 3").
    """

    title: str
    columns: list[str]
    rows: list[list[str]]
    right: list[bool] | None = None
    notes: dict[tuple[int, int], str] = field(default_factory=dict)

    def alignment(self) -> list[bool]:
        return self.right if self.right is not None else \
            [j > 0 for j in range(len(self.columns))]

    def marked(self) -> tuple[list[list[str]], list[str]]:
        """The rows with a marker "[k]" after every cell that has a note, and the notes
        "[k] reason" in reading order (one number per distinct reason)."""
        numbers: dict[str, int] = {}
        rows = [list(r) for r in self.rows]
        for (i, j) in sorted(self.notes):
            reason = self.notes[(i, j)]
            k = numbers.setdefault(reason, len(numbers) + 1)
            rows[i][j] = f"{rows[i][j]} [{k}]"
        return rows, [f"[{k}] {reason}" for reason, k in numbers.items()]


def from_rich(table: Any) -> TextTable:
    """The cells of a ``rich.table.Table`` whose cells are markup strings (as ``rich.markup
    .escape`` wrote them) or Text."""
    from rich.text import Text

    def text(cell: Any) -> str:
        return cell.plain if isinstance(cell, Text) else Text.from_markup(str(cell)).plain

    columns = [text(c.header) for c in table.columns]
    cells = [[text(c) for c in col.cells] for col in table.columns]
    rows = [list(r) for r in zip(*cells, strict=True)] if cells else []
    title = text(table.title) if table.title is not None else ""
    return TextTable(title, columns, rows,
                     right=[c.justify == "right" for c in table.columns])


def to_rich(table: TextTable) -> Any:
    """A ``rich.table.Table`` of the table (cells escaped), with the notes' markers; the notes
    themselves are in ``table.marked()[1]`` (printed under it by the caller)."""
    from rich.markup import escape
    from rich.table import Table
    out = Table(title=escape(table.title), header_style="bold")
    for name, right in zip(table.columns, table.alignment(), strict=True):
        out.add_column(escape(name), justify="right" if right else "left")
    for row in table.marked()[0]:
        out.add_row(*map(escape, row))
    return out


def plain(table: TextTable, width: int = PLAIN_WIDTH) -> str:
    """The table as plain text no line of which is longer than ``width``: the title, the
    headers over a rule of dashes, the rows, and under them the notes (wrapped, each with its
    marker)."""
    rows, notes = table.marked()
    right = table.alignment()
    ncols = len(table.columns)
    heads = [h.split("\n") for h in table.columns]
    body = [[cell.split("\n") for cell in row] for row in rows]

    def widest(j: int, header: bool = True) -> int:
        lines = [ln for row in body for ln in row[j]] + (heads[j] if header else [])
        return max((len(ln) for ln in lines), default=0)

    # every header line and cell whole (a reader greps a pipe for them), the columns split
    # into blocks; a column is wrapped only where it alone is wider than the width
    widths = [widest(j) for j in range(ncols)]
    widths[0] = min(widths[0], max(width // 2, 12))    # row names whole where they can be
    for j in range(1, ncols):
        widths[j] = min(widths[j], width - widths[0] - len(GAP))
    heads = [_wrap(h, w) for h, w in zip(table.columns, widths, strict=True)]
    body = [[_wrap(cell, w) for cell, w in zip(row, widths, strict=True)] for row in rows]

    out: list[str] = textwrap.wrap(table.title, width) if table.title else []
    for block in _blocks(widths, width):
        cols = [0, *block]
        if out:
            out.append("")
        depth = max(len(heads[j]) for j in cols)
        for k in range(depth):          # headers bottom-aligned over their columns
            out.append(_line([(heads[j][k - depth + len(heads[j])]
                               if k >= depth - len(heads[j]) else "") for j in cols],
                             [widths[j] for j in cols], [right[j] for j in cols]))
        out.append(GAP.join("-" * widths[j] for j in cols))
        for row in body:
            for k in range(max(len(row[j]) for j in cols)):
                out.append(_line([row[j][k] if k < len(row[j]) else "" for j in cols],
                                 [widths[j] for j in cols], [right[j] for j in cols]))
    if notes:
        out.append("")
    for note in notes:
        out += textwrap.wrap(note, width, subsequent_indent="    ")
    return "\n".join(out)


def markdown(table: TextTable) -> str:
    """The table as a Markdown (GitHub) table under its title in bold, the notes under it."""
    rows, notes = table.marked()

    def cell(text: str) -> str:
        return text.replace("|", "\\|").replace("\n", " ")

    out = [f"**{cell(table.title)}**", ""] if table.title else []
    out.append("| " + " | ".join(cell(c) for c in table.columns) + " |")
    out.append("| " + " | ".join("---:" if r else "---" for r in table.alignment()) + " |")
    out += ["| " + " | ".join(cell(c) for c in row) + " |" for row in rows]
    if notes:
        out += ["", *notes]
    return "\n".join(out)


def csv_text(records: Iterable[Mapping[str, Any]], columns: Sequence[str] | None = None) -> str:
    """Records (one dict per line) as CSV with a header line: the columns ``columns``, or
    every key in the order first seen; a missing value and None are empty, a number is
    written as Python writes it (all its digits)."""
    records = list(records)
    if columns is None:
        columns = list(dict.fromkeys(k for r in records for k in r))
    buf = io.StringIO()
    writer = csv.writer(buf, lineterminator="\n")
    writer.writerow(columns)
    for r in records:
        writer.writerow(["" if r.get(c) is None else r[c] for c in columns])
    return buf.getvalue().rstrip("\n")


def flatten(value: Mapping[str, Any], prefix: str = "") -> dict[str, Any]:
    """A nested table's leaves under dotted keys ("decision_time.median"); lists are kept as
    they are (a leaf)."""
    out: dict[str, Any] = {}
    for key, v in value.items():
        name = f"{prefix}{key}"
        if isinstance(v, Mapping) and v:
            out |= flatten(v, f"{name}.")
        else:
            out[name] = v
    return out


def _total(widths: Sequence[int]) -> int:
    return sum(widths) + len(GAP) * (len(widths) - 1)


def _wrap(text: str, width: int) -> list[str]:
    """``text``'s lines, each wrapped to ``width`` (at spaces; a longer word is cut)."""
    out: list[str] = []
    for line in text.split("\n"):
        out += textwrap.wrap(line, width, break_on_hyphens=False) or [""]
    return out


def _blocks(widths: Sequence[int], width: int) -> list[list[int]]:
    """The columns 1.. in groups that fit ``width`` next to column 0."""
    blocks: list[list[int]] = []
    used = width + 1
    for j in range(1, len(widths)):
        if used + len(GAP) + widths[j] > width:
            blocks.append([])
            used = widths[0]
        blocks[-1].append(j)
        used += len(GAP) + widths[j]
    return blocks or [[]]


def _line(cells: Sequence[str], widths: Sequence[int], right: Sequence[bool]) -> str:
    return GAP.join(c.rjust(w) if r else c.ljust(w)
                    for c, w, r in zip(cells, widths, right, strict=True)).rstrip()
