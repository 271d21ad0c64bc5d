"""What the commands share on their way out: the two consoles (tables on stdout, messages on
stderr; of :data:`PIPE_WIDTH` columns when not a terminal), tables in every ``--format``,
values in plain words, the checks of output paths made before any computation, ``--json``
and ``--plot`` written whole, and the one-line error of bad input (exit 2).

The consoles are read as attributes of this module (``output.err``) wherever they are used,
so that replacing them here (a test's terminal) reaches every command.
"""

from __future__ import annotations

import contextlib
import math
import numbers
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import typer
from rich.console import Console

from ..errors import InputError

#: The width of the output written to a pipe or a file: tables are plain text of at most this
#: many columns (:func:`apmpc.study.tables.plain`), other lines wrap at it.
PIPE_WIDTH = 120


def make_console(stderr: bool = False) -> Console:
    """A console of the terminal's width, or of :data:`PIPE_WIDTH` when not a terminal."""
    made = Console(stderr=stderr)
    return made if made.is_terminal else Console(stderr=stderr, width=PIPE_WIDTH)


out = make_console()
err = make_console(stderr=True)


def print_table(console: Console, table: Any, fmt: str = "table") -> None:
    """A table (a rich Table, or a :class:`~apmpc.study.tables.TextTable` with the reasons
    of its cells) in ``fmt``: "table" is rich's on a terminal and plain text of the console's
    width (:data:`PIPE_WIDTH`) on a pipe or in a file; "markdown" a Markdown table.  The
    reasons follow the table, each with its cell's marker."""
    from ..study import tables
    text = table if isinstance(table, tables.TextTable) else tables.from_rich(table)
    if fmt == "markdown":
        write_plain(console, tables.markdown(text) + "\n")
    elif console.is_terminal:
        console.print(tables.to_rich(text))
        for note in text.marked()[1]:
            console.print(note, markup=False, highlight=False)
    else:
        write_plain(console, tables.plain(text, console.width))


def write_plain(console: Console, text: str) -> None:
    """Text as it is (no markup, no wrapping) on the console's stream."""
    console.file.write(text + "\n")
    console.file.flush()


def format_option(value: str, option: str = "--format") -> str:
    """``--format`` of the tables: table, csv, json or markdown."""
    from ..study.tables import FORMATS
    if value not in FORMATS:
        raise InputError(f"expected one of {', '.join(FORMATS)}, got {value!r}", key=option)
    return value


def print_records(console: Console, fmt: str, records: list[dict[str, Any]],
                  document: Any) -> None:
    """``--format csv`` (the records, one line each) or ``json`` (the document)."""
    from .._json import dumps
    from ..study.tables import csv_text
    write_plain(console, csv_text(records) if fmt == "csv" else dumps(document, lenient=True))


STDOUT = "-"
"""The ``--json`` value that means standard output (the tables then go to stderr)."""


def fail_input(exc: InputError) -> None:
    err.print(f"error: {exc.one_line()}", markup=False, highlight=False, soft_wrap=True)
    raise typer.Exit(2)


def _figure_formats() -> dict[str, str]:
    """The file formats matplotlib can write here (extension -> description)."""
    from matplotlib.backend_bases import FigureCanvasBase
    return dict(FigureCanvasBase.get_supported_filetypes())


def figure_format_option(value: str) -> str:
    """``--format``: a figure format matplotlib writes here (png, pdf, svg, ...)."""
    formats = _figure_formats()
    fmt = value.lower().lstrip(".")
    if fmt not in formats:
        raise InputError(f"unknown figure format {value!r}: expected one of "
                         f"{', '.join(sorted(formats))}", key="--format")
    return fmt


def check_writable(path: Path | None, option: str, directory: bool = False,
                   figure: bool | None = None) -> None:
    """Refuse an output path before any computation: it must be creatable or writable (tried
    for real: a file is opened for appending, or created and removed again; a directory is
    created and takes a temporary file) and, for a figure (``--plot``), end in an extension
    matplotlib writes.  ``--json -`` is standard output."""
    if path is None:
        return
    text = str(path)
    if text in ("", "."):
        raise InputError("expected a file name, got an empty path", key=option)
    if text == STDOUT and option == "--json":
        return
    if directory:
        check_directory(path, option)
        return
    if figure if figure is not None else option == "--plot":
        formats = _figure_formats()
        ext = path.suffix.lower().lstrip(".")
        if ext not in formats:
            raise InputError(f"cannot tell the figure format of {text!r}: expected a file name "
                             f"ending in one of {', '.join('.' + f for f in sorted(formats))}",
                             key=option)
    if path.is_dir():
        raise InputError(f"{text!r} is a directory; expected a file name", key=option)
    parent = path.parent
    if not parent.is_dir():
        from .._validation import not_below_a_file
        not_below_a_file(path, option)
        raise InputError(f"directory {str(parent)!r} does not exist", key=option)
    existed = path.exists()
    try:
        if existed:
            with open(path, "a", encoding="utf-8"):
                pass
        else:
            with open(path, "x", encoding="utf-8"):
                pass
    except OSError as exc:
        raise InputError(f"cannot write {text!r}: {exc.strerror or exc}", key=option) from None
    finally:
        if not existed:
            with contextlib.suppress(OSError):
                path.unlink()


def check_directory(path: Path, option: str) -> None:
    import tempfile

    from .._validation import not_below_a_file
    not_below_a_file(path, option, directory=True)
    try:
        path.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=path):
            pass
    except OSError as exc:
        raise InputError(f"cannot write into directory {str(path)!r}: "
                         f"{exc.strerror or exc}", key=option) from None


#: How a table prints a value that is missing: a time never reached (None), an entry the
#: thesis does not print.
NOT_REACHED, NOT_IN_THESIS = "not reached", "n/a"


def fmt_value(v: Any, none: str = "none") -> str:
    """A value in plain words: numbers (numpy's too) to 4 significant digits, None as
    ``none``, an empty table as "none", a table as "key value, ..."."""
    if v is None:
        return none
    if isinstance(v, bool):
        return str(v)
    if isinstance(v, numbers.Integral):
        return str(int(v))
    if isinstance(v, numbers.Real):
        v = float(v)
        if not math.isfinite(v):
            return str(v)
        return f"{v:.4g}" if abs(v) < 1e4 else f"{v:.3e}"
    if isinstance(v, dict):
        return ", ".join(f"{k} {fmt_value(x, none)}" for k, x in v.items()) or "none"
    return str(v)


def brief(v: Any, limit: int = 12) -> str:
    """A value for the terminal: long series are summarised (they are in --json in full)."""
    if isinstance(v, dict):
        return "{" + ", ".join(f"{k}: {brief(x, limit)}" for k, x in v.items()) + "}"
    if isinstance(v, list | tuple):
        nums = [float(x) for x in v if isinstance(x, numbers.Real)
                and not isinstance(x, bool) and math.isfinite(x)]
        if len(v) > limit:
            span = f", from {fmt_value(min(nums))} to {fmt_value(max(nums))}" if nums else ""
            return f"<{len(v)} values{span}; see --json>"
        return "[" + ", ".join(brief(x, limit) for x in v) + "]"
    return fmt_value(v)


def table_console(json_out: Path | None) -> Console:
    """Where the tables go: stdout, or stderr when ``--json -`` writes JSON to stdout."""
    return err if json_out is not None and str(json_out) == STDOUT else out


def dump_json(path: Path, obj: Any, *, lenient: bool = False) -> None:
    """``--json``: written whole to the file, or to stdout for ``-``."""
    from .._json import dumps, write_json
    if str(path) == STDOUT:
        sys.stdout.write(dumps(obj, lenient=lenient) + "\n")
        sys.stdout.flush()
    else:
        write_json(path, obj, lenient=lenient)


#: The outputs of the command (--json, --plot, ...) that could not be written: each was
#: reported in one line (:func:`output_failed`), and the command exits 1.
OUTPUT_FAILED: list[str] = []


def write_outputs(json_out: Path | None, doc: Callable[[], Any], plot: Path | None,
                  draw: Callable[[str], object]) -> None:
    """--json (the document ``doc()``) and --plot (``draw(path)``) of a command.  The JSON is
    written first and a failing figure does not lose it; a failing output is reported in one
    line and makes the command exit 1 (in :func:`print_result`, or by the command)."""
    if json_out is not None:
        try:
            dump_json(json_out, doc())
        except (OSError, TypeError, ValueError) as exc:
            output_failed("--json", f"cannot write {str(json_out)!r}: "
                          f"{getattr(exc, 'strerror', None) or exc}")
    if plot is not None:
        try:
            draw(str(plot))
        except Exception as exc:       # matplotlib: unwritable path, an unplottable run, ...
            output_failed("--plot", f"cannot write the figure {str(plot)!r}: "
                          f"{type(exc).__name__}: {' '.join(str(exc).split())[:200]}"
                          + ("; the JSON result was written" if json_out is not None
                             and not OUTPUT_FAILED else ""))


def output_failed(option: str, message: str) -> None:
    OUTPUT_FAILED.append(option)
    err.print(f"error: {option}: {message}", markup=False, highlight=False, soft_wrap=True)
