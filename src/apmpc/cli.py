"""The ``apmpc`` command: run scenarios, list what exists, reproduce the thesis.

Exit status: 0 success; 2 bad input (one line naming the file, the key and what was expected;
no traceback); 1 a failure at run time (the results computed so far are still written).
"""

from __future__ import annotations

import contextlib
import math
import numbers
import os
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Console
from rich.markup import escape
from rich.progress import (
    BarColumn,
    Progress,
    SpinnerColumn,
    TextColumn,
    TimeElapsedColumn,
    TimeRemainingColumn,
)
from rich.table import Table
from rich.text import Text

from . import __version__
from .errors import InputError

app = typer.Typer(add_completion=False, no_args_is_help=True, pretty_exceptions_enable=False,
                  help="Aperiodic (event- and self-triggered) MPC for networked control "
                       "systems.")
#: The width of the output written to a pipe or a file: tables are plain text of at most this
#: many columns (:func:`apmpc.study.tables.plain`), other lines wrap at it.
PIPE_WIDTH = 120


def _console(stderr: bool = False) -> Console:
    """A console of the terminal's width, or of :data:`PIPE_WIDTH` when not a terminal."""
    console = Console(stderr=stderr)
    return console if console.is_terminal else Console(stderr=stderr, width=PIPE_WIDTH)


out = _console()
err = _console(stderr=True)


def _print_table(console: Console, table: Any, fmt: str = "table") -> None:
    """A table (a rich Table, or a :class:`~apmpc.study.tables.TextTable` with the reasons
    of its cells) in ``fmt``: "table" is rich's on a terminal and plain text of the console's
    width (:data:`PIPE_WIDTH`) on a pipe or in a file; "markdown" a Markdown table.  The
    reasons follow the table, each with its cell's marker."""
    from .study import tables
    text = table if isinstance(table, tables.TextTable) else tables.from_rich(table)
    if fmt == "markdown":
        _write(console, tables.markdown(text) + "\n")
    elif console.is_terminal:
        console.print(tables.to_rich(text))
        for note in text.marked()[1]:
            console.print(note, markup=False, highlight=False)
    else:
        _write(console, tables.plain(text, console.width))


def _write(console: Console, text: str) -> None:
    """Text as it is (no markup, no wrapping) on the console's stream."""
    console.file.write(text + "\n")
    console.file.flush()


def _format_option(value: str, option: str = "--format") -> str:
    """``--format`` of the tables: table, csv, json or markdown."""
    from .study.tables import FORMATS
    if value not in FORMATS:
        raise InputError(f"expected one of {', '.join(FORMATS)}, got {value!r}", key=option)
    return value


def _print_records(console: Console, fmt: str, records: list[dict[str, Any]],
                   document: Any) -> None:
    """``--format csv`` (the records, one line each) or ``json`` (the document)."""
    from ._json import dumps
    from .study.tables import csv_text
    _write(console, csv_text(records) if fmt == "csv" else dumps(document, lenient=True))
STDOUT = "-"
"""The ``--json`` value that means standard output (the tables then go to stderr)."""


def _version() -> str:
    """The package's version (``apmpc.__version__``, the version of its metadata: without
    importing importlib.metadata, a tenth of a second of the start-up)."""
    return __version__


def _print_version(value: bool) -> None:
    if value:
        out.print(_version(), markup=False, highlight=False)
        raise typer.Exit()


@app.callback()
def _main(show_version: Annotated[bool, typer.Option(
        "--version", callback=_print_version, is_eager=True,
        help="Print the version and exit.")] = False) -> None:
    """Aperiodic (event- and self-triggered) MPC for networked control systems."""


class _LazyProgress:
    """A progress bar that appears only when a run takes more than ``delay`` seconds."""

    def __init__(self, label: str, delay: float = 2.0, enabled: bool = True):
        self.label = label
        self.delay = delay
        self.enabled = enabled and err.is_terminal
        self.t0 = time.perf_counter()
        self.progress: Progress | None = None
        self.task: Any = None

    def __call__(self, t: float, total: float) -> None:
        if not self.enabled:
            return
        if self.progress is None:
            if time.perf_counter() - self.t0 < self.delay:
                return
            self.progress = Progress(TextColumn("{task.description}"), BarColumn(),
                                     TextColumn("t = {task.completed:.2f} / {task.total:g}"),
                                     _ElapsedColumn(), _EtaColumn(), console=err, transient=True)
            self.progress.start()
            self.task = self.progress.add_task(self.label, total=total)
        self.progress.update(self.task, completed=t)

    def close(self) -> None:
        if self.progress is not None:
            self.progress.stop()


class _Activity:
    """What a long command is doing, with the elapsed time, on stderr: a live line (spinner,
    text, elapsed time) on a terminal, plain lines "  [  12.3 s] label: text" otherwise."""

    def __init__(self, label: str):
        self.label = label
        self.t0 = time.perf_counter()
        self.progress: Progress | None = None
        if err.is_terminal:
            self.progress = Progress(SpinnerColumn(), TextColumn("{task.description}"),
                                     TimeElapsedColumn(), console=err, transient=True)
            self.task = self.progress.add_task(escape(label), total=None)
            self.progress.start()

    def __call__(self, text: str) -> None:
        if self.progress is not None:
            self.progress.update(self.task, description=escape(f"{self.label}: {text}"))
        else:
            self._line(text)

    def _line(self, text: str) -> None:
        err.print(f"  [{time.perf_counter() - self.t0:7.1f} s] {self.label}: {text}",
                  markup=False, highlight=False, soft_wrap=True)

    def elapsed(self) -> float:
        """Seconds since the activity started."""
        return time.perf_counter() - self.t0

    def close(self, summary: str | None = None) -> None:
        """Remove the live line; ``summary`` is printed as a last plain line."""
        if self.progress is not None:
            self.progress.stop()
            self.progress = None
        if summary is not None:
            self._line(summary)


class _EtaColumn(TimeRemainingColumn):
    """"ETA h:mm:ss": the task's own estimate (field ``eta``, seconds) or rich's from its
    speed; nothing for a task without a total."""

    def render(self, task: Any) -> Text:
        eta = task.fields.get("eta")
        if eta is not None:
            return Text(f"ETA {_clock(eta)}", style="progress.remaining")
        if task.total is None:
            return Text("")
        return Text("ETA ", style="progress.remaining") + super().render(task)


class _ElapsedColumn(TimeElapsedColumn):
    """"elapsed h:mm:ss"."""

    def render(self, task: Any) -> Text:
        return Text("elapsed ", style="progress.elapsed") + super().render(task)


def _clock(seconds: float) -> str:
    s = max(0, round(seconds))
    return f"{s // 3600}:{s // 60 % 60:02d}:{s % 60:02d}"


class _Reproduction:
    """``apmpc reproduce``'s progress on stderr.  On a terminal, two live bars: the target
    (for several targets the count done and the whole reproduction's ETA) with its elapsed
    time, and the current run (simulated time against its duration) with its elapsed time
    and ETA.  Otherwise plain lines "  [  12.3 s] target: running label", and "done in" each
    target (with the time left for several).

    The ETA is the targets' own estimates (:attr:`apmpc.thesis.Target.seconds`, measured on
    the reference machine) of what is left, scaled by how fast this machine has been so far
    against them (the time taken over the estimates of the targets done)."""

    def __init__(self, targets: list[Any]):
        self.names = [tg.name for tg in targets]
        known = [tg.seconds for tg in targets if tg.seconds is not None]
        fill = sum(known) / len(known) if known else 1.0
        self.estimates = [tg.seconds if tg.seconds is not None else fill for tg in targets]
        self.t0 = time.perf_counter()
        self.t_target = self.t0
        self.done = 0
        self.taken = 0.0                   # wall time of the targets done
        self.current = False               # a target is running
        self.name = ""
        self.progress: Progress | None = None

    def estimate(self) -> float:
        """The whole reproduction's estimate on the reference machine, seconds."""
        return sum(self.estimates)

    def _eta(self) -> float | None:
        if len(self.names) < 2:
            return None
        spent = sum(self.estimates[:self.done])
        speed = self.taken / spent if spent > 1.0 else 1.0
        left = sum(self.estimates[self.done + self.current:]) * speed
        if self.current:                   # what the current target has left
            left += max(0.0, self.estimates[self.done] * speed
                        - (time.perf_counter() - self.t_target))
        return left

    def start(self, name: str) -> None:
        """A target starts."""
        self.name, self.t_target, self.current = name, time.perf_counter(), True
        if self.done == 0 and len(self.names) > 1:
            from .thesis import ESTIMATES_MEASURED_ON
            self._line(f"{len(self.names)} targets, estimated {_clock(self.estimate())} on "
                       f"{ESTIMATES_MEASURED_ON}; the ETA follows this machine's pace")
        if not err.is_terminal:
            return
        self.progress = Progress(SpinnerColumn(), TextColumn("{task.description}"),
                                 BarColumn(), TextColumn("{task.fields[count]}"),
                                 _ElapsedColumn(), _EtaColumn(), console=err, transient=True)
        n = len(self.names)
        count = f"target {self.done + 1} of {n}" if n > 1 else ""
        self.head = self.progress.add_task(escape(name), total=n if n > 1 else None,
                                           completed=self.done, count=count, eta=self._eta())
        self.run = self.progress.add_task("", total=None, count="", visible=False)
        self.progress.start()

    def running(self, label: str) -> None:
        """A run of the target starts."""
        if self.progress is None:
            self._line(f"running {label}")
            return
        self.progress.update(self.head, eta=self._eta())
        self.progress.reset(self.run, total=None, description=escape(f"  {label}"), count="",
                            visible=True)

    def simulated(self, t: float, total: float) -> None:
        """The current run reached simulated time ``t`` of ``total``."""
        if self.progress is not None:
            self.progress.update(self.head, eta=self._eta())
            self.progress.update(self.run, total=total, completed=t,
                                 count=f"t = {t:.1f} / {total:g} s")

    def stop(self) -> None:
        if self.progress is not None:
            self.progress.stop()
            self.progress = None

    def finish(self) -> float:
        """The target ended: its wall time (printed with the time left)."""
        self.stop()
        wall = time.perf_counter() - self.t_target
        self.done += 1
        self.taken += wall
        self.current = False
        eta = self._eta()
        self._line(f"done in {wall:.1f} s" + (
            f" ({self.done} of {len(self.names)} targets; ETA {_clock(eta)})"
            if eta is not None and self.done < len(self.names) else ""))
        return wall

    def elapsed(self) -> float:
        return time.perf_counter() - self.t0

    def _line(self, text: str) -> None:
        err.print(f"  [{time.perf_counter() - self.t_target:7.1f} s] {self.name}: {text}",
                  markup=False, highlight=False, soft_wrap=True)


def _fail_input(exc: InputError) -> None:
    err.print(f"error: {exc.one_line()}", markup=False, highlight=False, soft_wrap=True)
    raise typer.Exit(2)


def _figure_formats() -> dict[str, str]:
    """The file formats matplotlib can write here (extension -> description)."""
    from matplotlib.backend_bases import FigureCanvasBase
    return dict(FigureCanvasBase.get_supported_filetypes())


def _figure_format_option(value: str) -> str:
    """``--format``: a figure format matplotlib writes here (png, pdf, svg, ...)."""
    formats = _figure_formats()
    fmt = value.lower().lstrip(".")
    if fmt not in formats:
        raise InputError(f"unknown figure format {value!r}: expected one of "
                         f"{', '.join(sorted(formats))}", key="--format")
    return fmt


def _check_writable(path: Path | None, option: str, directory: bool = False,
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
        _check_directory(path, option)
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
        from ._validation import not_below_a_file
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


def _check_directory(path: Path, option: str) -> None:
    import tempfile

    from ._validation import not_below_a_file
    not_below_a_file(path, option, directory=True)
    try:
        path.mkdir(parents=True, exist_ok=True)
        with tempfile.TemporaryFile(dir=path):
            pass
    except OSError as exc:
        raise InputError(f"cannot write into directory {str(path)!r}: "
                         f"{exc.strerror or exc}", key=option) from None


class _Interrupts:
    """SIGINT and SIGTERM while a command computes: the first one raises ``exc`` in the main
    thread (KeyboardInterrupt: a run stops and keeps its partial result; StopRequested: a
    reproduction stops at once) and is remembered in ``signum``; the previous handlers are
    restored at the end."""

    def __init__(self, exc: type[KeyboardInterrupt] = KeyboardInterrupt):
        self.exc = exc
        self.signum: int | None = None
        self._old: dict[int, Any] = {}

    def _handler(self, signum: int, frame: Any) -> None:
        from .errors import StopRequested, request_stop
        self.signum = signum
        if issubclass(self.exc, StopRequested):
            request_stop()
        raise self.exc()

    def __enter__(self) -> _Interrupts:
        import signal
        import threading
        if threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                with contextlib.suppress(ValueError, OSError):
                    self._old[sig] = signal.signal(sig, self._handler)
        return self

    def __exit__(self, *exc: object) -> None:
        import signal

        from .errors import clear_stop
        for sig, old in self._old.items():
            signal.signal(sig, old)
        self._old = {}
        clear_stop()

    @property
    def interrupted(self) -> bool:
        return self.signum is not None


def _exit_interrupted(what: str, signals: _Interrupts) -> None:
    """One line, then exit 128 + the signal's number (130 for Ctrl-C, 143 for SIGTERM)."""
    import signal
    signum = signals.signum if signals.signum is not None else int(signal.SIGINT)
    err.print(f"interrupted: {what}", markup=False, highlight=False, soft_wrap=True)
    raise typer.Exit(128 + signum)


#: How a table prints a value that is missing: a time never reached (None), an entry the
#: thesis does not print.
NOT_REACHED, NOT_IN_THESIS = "not reached", "n/a"
#: What the plant's own summary says of the controller's counts, which only its log has.
_WITH_CONTROLLER_LOG = "apmpc summarize PLANT_LOG --controller-log CLOG"
_CONTROLLER_SIDE = "in the controller's log"


def _fmt(v: Any, none: str = "none") -> str:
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
        return ", ".join(f"{k} {_fmt(x, none)}" for k, x in v.items()) or "none"
    return str(v)


def _brief(v: Any, limit: int = 12) -> str:
    """A value for the terminal: long series are summarised (they are in --json in full)."""
    if isinstance(v, dict):
        return "{" + ", ".join(f"{k}: {_brief(x, limit)}" for k, x in v.items()) + "}"
    if isinstance(v, list | tuple):
        nums = [float(x) for x in v if isinstance(x, numbers.Real)
                and not isinstance(x, bool) and math.isfinite(x)]
        if len(v) > limit:
            span = f", from {_fmt(min(nums))} to {_fmt(max(nums))}" if nums else ""
            return f"<{len(v)} values{span}; see --json>"
        return "[" + ", ".join(_brief(x, limit) for x in v) + "]"
    return _fmt(v)


def _metrics_table(metrics: dict[str, Any], title: str) -> Table:
    # as wide as its title, which would otherwise wrap to the two columns' width
    table = Table(title=title, show_header=True, header_style="bold", min_width=len(title))
    table.add_column("metric")
    table.add_column("value", justify="right")
    for key, val in metrics.items():
        if key == "soft_constraints":
            since = val["satisfied_from"]
            text = (f"{', '.join(val['rows'])} (weight {_fmt(val['weight'])}): largest "
                    f"violation {_fmt(val['max_violation'])}, final "
                    f"{_fmt(val['final_violation'])}, satisfied from "
                    f"{NOT_REACHED if since is None else _fmt(since)}")
        elif key == "estimation":
            bound = val["error_bound"]
            text = (f"{val['kind']}: error rms {_fmt(val['rms_error'])}, largest "
                    f"{_fmt(val['max_error'])}, final {_fmt(val['final_error'])} over "
                    f"{val['samples']} samples" + ("" if bound is None else (
                        f"; bound {_fmt(bound['value'])} ({bound['kind']}"
                        + ("" if bound['confidence'] is None
                           else f" {_fmt(bound['confidence'])}")
                        + f"), held at {_fmt(100 * val['within_bound'])} % of the samples")))
        elif key == "assumptions":          # a run over the network: the plant's watch
            rt = val["round_trip"]
            text = ("kept" if val["kept"] else "broken") + (
                f": round trip median {_fmt(rt['median'])} s, max {_fmt(rt['max'])} s "
                f"(tau_d {_fmt(val['tau_d'])} s)" if rt["max"] is not None else "") + (
                f", {val['late_packets']} late packets, {val['retries']} retries of "
                f"{val['reports']} reports, {_fmt(val['fallback_time'])} s on the fallback")
            cp = val.get("compute") or {}
            if cp.get("max") is not None:
                text += (f"; compute median {_fmt(cp['median'])} s, p99 {_fmt(cp['p99'])} s, "
                         f"max {_fmt(cp['max'])} s ({cp['source']})")
            if val["fault"] is not None:
                text += f"; fault at t = {_fmt(val['fault']['t'])}: {val['fault']['reason']}"
        elif key == "theorem_checks":
            text = (f"{val['name']}: {val['held']} held, {val['violated_under_fault']} "
                    f"violated under a fault, {val['violated_no_fault']} with no fault, "
                    f"{val['not_checked']} not checked")
        elif key == "segments":            # one line per setpoint segment
            text = "\n".join(
                f"t {_fmt(seg['t_start'])} to {_fmt(seg['t_end'])}: x_s {_brief(seg['x_s'])}, "
                f"converged {_fmt(seg['convergence_time'], NOT_REACHED)}, in Phi "
                f"{_fmt(seg['terminal_entry_time'], NOT_REACHED)}" for seg in val)
        elif isinstance(val, dict):        # wall times: in ms, "none" when nothing was timed
            text = "none" if all(v is None for v in val.values()) else ", ".join(
                f"{k} {'-' if v is None else f'{1e3 * v:.3g} ms'}" for k, v in val.items())
        else:
            text = _fmt(val, NOT_REACHED if key.endswith("_time") else "none")
        table.add_row(key, escape(text))
    return table


def _tables(json_out: Path | None) -> Console:
    """Where the tables go: stdout, or stderr when ``--json -`` writes JSON to stdout."""
    return err if json_out is not None and str(json_out) == STDOUT else out


def _dump_json(path: Path, obj: Any, *, lenient: bool = False) -> None:
    """``--json``: written whole to the file, or to stdout for ``-``."""
    from ._json import dumps, write_json
    if str(path) == STDOUT:
        sys.stdout.write(dumps(obj, lenient=lenient) + "\n")
        sys.stdout.flush()
    else:
        write_json(path, obj, lenient=lenient)


@app.command()
def run(scenario: Annotated[Path, typer.Argument(help="Scenario file (TOML).")],
        json_out: Annotated[Path | None, typer.Option("--json", help="Write the result as "
                                                      "JSON (- for stdout).")] = None,
        plot: Annotated[Path | None, typer.Option("--plot", help="Write a figure of "
                                                  "states, inputs and transmissions (.png, "
                                                  ".pdf or .svg: the suffix decides).")] = None,
        quiet: Annotated[bool, typer.Option("--quiet", "-q", help="No table, no progress "
                                            "bar.")] = False,
        overrides: Annotated[list[str] | None, typer.Option(
            "--set", help="KEY=VALUE: set a dotted scenario key before validation (repeat "
            "it), e.g. --set controller.M=8 --set 'simulation.x0=[1,0]'; VALUE is a TOML "
            "value, else a string.")] = None,
        unsets: Annotated[list[str] | None, typer.Option(
            "--unset", help="KEY: remove a dotted scenario key, or a whole section, before "
            "any --set and validation (repeat it), e.g. --unset estimator --unset "
            "measurement; --unset estimator --set estimator.kind=ekf replaces the "
            "section.")] = None,
        fmt: Annotated[str, typer.Option(
            "--format", help="The metrics as a table (plain text when not a terminal), csv "
            "(metric,value lines), json or markdown.")] = "table"
        ) -> None:
    """Run one closed-loop simulation and print its metrics."""
    from .scenario.loading import load_scenario
    from .scenario.overrides import command_line_overrides
    with _Interrupts() as signals:
        try:
            try:
                fmt = _format_option(fmt)
                _check_writable(json_out, "--json")
                _check_writable(plot, "--plot")
                if json_out is not None and plot is not None and \
                        json_out.resolve() == plot.resolve():
                    raise InputError("--json and --plot name the same file", key="--plot")
                t_load = time.perf_counter()

                def offline(msg: str) -> None:   # progress of long set computations, for
                    # a person at a terminal (never mixed into a piped error message)
                    if not quiet and err.is_terminal and time.perf_counter() - t_load > 1.0:
                        err.print(f"  {msg}", markup=False)

                try:
                    given = command_line_overrides(overrides, unsets)
                except InputError as exc:      # named after the file, as load_scenario does
                    raise exc.located(source=str(scenario)) from None
                sc = load_scenario(scenario, progress=offline, overrides=given)
                progress = _LazyProgress(f"{sc.name} ({sc.strategy.name})", enabled=not quiet)
                try:
                    result = sc.run(progress=progress)
                finally:
                    progress.close()
            except InputError as exc:
                _fail_input(exc)
                return
        except KeyboardInterrupt:
            _exit_interrupted("stopped before the run started; nothing written", signals)
            return
        try:
            if signals.interrupted or result.interrupted:
                _write_result(result, json_out, None)
                _OUTPUT_FAILED.clear()
                t_end = float(result.t[-1]) if len(result.t) else 0.0
                _exit_interrupted(f"the run stopped at t = {t_end:.4g} of {sc.duration:g}"
                                  + ("; nothing written" if json_out is None else
                                     "; the partial result (completed = false) is "
                                     + ("on stdout" if str(json_out) == STDOUT
                                        else f"in {json_out}")), signals)
            _write_result(result, json_out, plot)
        except KeyboardInterrupt:      # a second signal while writing: files are whole or absent
            _OUTPUT_FAILED.clear()
            _exit_interrupted("while writing the results", signals)
    _print_result(result, f"{sc.name}: {result.strategy}", quiet, _tables(json_out), fmt=fmt)


_OUTPUT_FAILED: list[str] = []


def _write_result(result: Any, json_out: Path | None, plot: Path | None) -> None:
    """--json and --plot of a run result (:func:`_write_outputs`)."""
    from .plotting import plot_run
    _write_outputs(json_out, lambda: result.to_dict(), plot, lambda path: plot_run(result, path))


def _write_outputs(json_out: Path | None, doc: Callable[[], Any], plot: Path | None,
                   draw: Callable[[str], None]) -> None:
    """--json (the document ``doc()``) and --plot (``draw(path)``) of a command.  The JSON is
    written first and a failing figure does not lose it; a failing output is reported in one
    line and makes the command exit 1 (in :func:`_print_result`, or by the command)."""
    if json_out is not None:
        try:
            _dump_json(json_out, doc())
        except (OSError, TypeError, ValueError) as exc:
            _output_failed("--json", f"cannot write {str(json_out)!r}: "
                           f"{getattr(exc, 'strerror', None) or exc}")
    if plot is not None:
        try:
            draw(str(plot))
        except Exception as exc:       # matplotlib: unwritable path, an unplottable run, ...
            _output_failed("--plot", f"cannot write the figure {str(plot)!r}: "
                           f"{type(exc).__name__}: {' '.join(str(exc).split())[:200]}"
                           + ("; the JSON result was written" if json_out is not None
                              and not _OUTPUT_FAILED else ""))


def _output_failed(option: str, message: str) -> None:
    _OUTPUT_FAILED.append(option)
    err.print(f"error: {option}: {message}", markup=False, highlight=False, soft_wrap=True)


def _print_result(result: Any, title: str, quiet: bool, console: Console,
                  closing: str | None = None, fmt: str = "table") -> None:
    """The metrics table and the ledger of a run on ``console`` (``fmt`` csv or json: the
    metrics alone, as metric,value lines or a JSON table), the warnings, failures and the
    ``closing`` line (the plant's verdict on its assumptions) on stderr; exit 1 if it
    failed."""
    # a run over the network summarised from the plant's log alone: the controller's side
    # (its solves and wall times, the packets it sent) is in the controller's log
    plant_only = "network" in result.settings and not result.settings.get("controller_log")
    if not quiet and fmt in ("csv", "json"):
        from .study.tables import flatten
        _print_records(console, fmt, [{"metric": k, "value": v}
                                      for k, v in flatten(result.metrics).items()],
                       result.metrics)
    elif not quiet:
        metrics = result.metrics if not plant_only else {
            k: _CONTROLLER_SIDE if k in ("ocp_solves", "decision_time", "solve_time") else v
            for k, v in result.metrics.items()}
        _print_table(console, _metrics_table(metrics, title), fmt)
        if result.constants:
            flat = {k: v for k, v in result.constants.items()
                    if not isinstance(v, dict | list)}   # nested ones: see --json
            if flat:
                console.print("constants: " + _fmt(flat), markup=False)
        dist = result.settings.get("disturbance") or {}
        if dist.get("bound") and dist.get("kind") != "none":
            given = (result.settings.get("scenario") or {}).get("disturbance", {}).get("bound")
            console.print(f"disturbance: {dist['kind']}, ||w||_{dist.get('norm', '2')} <= "
                          f"{_fmt(dist['bound'])}"
                          + (" (bound = \"auto\": min(w^_max, w~_max))" if given == "auto"
                             else ""), markup=False)
        led = result.ledger
        if plant_only:
            console.print(f"ledger (the plant's side): {led.reports_sent} reports "
                          f"({led.report_retries} retries), {led.packets_received} packets "
                          f"received ({led.packets_stale} stale), "
                          f"{led.bytes_up + led.bytes_down} bytes; losses and solves: "
                          f"{_CONTROLLER_SIDE} ({_WITH_CONTROLLER_LOG})", markup=False,
                          soft_wrap=True)
        else:
            console.print(f"ledger: {led.reports_sent} reports ({led.reports_lost} lost, "
                          f"{led.report_retries} retries), {led.packets_sent} packets sent, "
                          f"{led.packets_received} received ({led.packets_lost} lost, "
                          f"{led.packets_stale} stale), {led.bytes_up + led.bytes_down} bytes"
                          + (f"; {led.sensor_samples} sensor samples (not transmitted)"
                             if led.sensor_samples else ""), markup=False)
    for w in result.warnings:
        err.print(f"warning: {w}", markup=False, highlight=False, soft_wrap=True)
    for f in result.failures:
        err.print(f"failure at t = {f['t']:.4g}: {f['reason']} -> {f['fallback']}",
                  markup=False)
    if closing is not None:
        err.print(closing, markup=False, highlight=False, soft_wrap=True)
    output_failed = bool(_OUTPUT_FAILED)
    _OUTPUT_FAILED.clear()
    if result.failures or not result.completed or output_failed:
        raise typer.Exit(1)


def _loops_arg(text: str) -> tuple[int, int]:
    """``--loops LO:HI`` (or one number N for 1:N)."""
    try:
        lo, _, hi = text.partition(":")
        a, b = (1, int(lo)) if not hi else (int(lo), int(hi))
    except ValueError:
        raise InputError(f"expected LO:HI (two whole numbers), got {text!r}",
                         key="--loops") from None
    if not 1 <= a <= b:
        raise InputError(f"expected 1 <= LO <= HI, got {text!r}", key="--loops")
    return a, b


@app.command()
def network(file: Annotated[Path, typer.Argument(help="Network file (TOML), or example:NAME.")],
            json_out: Annotated[Path | None, typer.Option(
                "--json", help="Write every loop's result and the channel's statistics as "
                "JSON (- for stdout).")] = None,
            plot: Annotated[Path | None, typer.Option(
                "--plot", help="Write a figure (.png, .pdf, .svg) of every loop's ||x - x_s|| "
                "with its transmissions, and the channel's utilisation.")] = None,
            quiet: Annotated[bool, typer.Option("--quiet", "-q", help="No table.")] = False
            ) -> None:
    """Run several loops on one shared channel (a network file) and print each loop's metrics
    and the channel's statistics."""
    from .scenario.network_file import load_network
    with _Interrupts():
        try:
            _check_writable(json_out, "--json")
            _check_writable(plot, "--plot")
            net = load_network(str(file))
            # on a terminal: the loops being built, then the run's progress bar
            activity = _Activity(f"{net.name}: building the loops") \
                if not quiet and err.is_terminal else None
            bar = _LazyProgress(net.name, enabled=not quiet)

            def running(t: float, total: float) -> None:
                if activity is not None:
                    activity.close()
                bar(t, total)

            try:
                run = net.run(progress=running, building=activity)
            finally:
                if activity is not None:
                    activity.close()
                bar.close()
        except InputError as exc:
            _fail_input(exc)
            return
    from .plotting import plot_network
    _write_outputs(json_out, lambda: {"name": net.name, "network": net.source,
                                      **run.to_dict()},
                   plot, lambda path: plot_network(run, path, title=(
                       f"{net.name}: {len(run.results)} loops, {net.mac}, "
                       f"{net.capacity:g} B/s")))
    console = _tables(json_out)
    ch = run.channel
    if not quiet:
        table = Table(title=f"{net.name}: {len(run.results)} loops on one channel "
                      f"({net.mac}, {net.capacity:g} B/s)", header_style="bold")
        for col in ("loop", "strategy", "transmissions", "convergence_time",
                    "max_constraint_violation", "late", "deadline misses", "fallbacks"):
            table.add_column(col, justify="left" if col in ("loop", "strategy") else "right")
        for res, row in zip(run.results, ch["per_loop"], strict=True):
            m = res.metrics
            table.add_row(escape(res.scenario), escape(res.strategy),
                          str(m["transmissions"]), _fmt(m["convergence_time"], NOT_REACHED),
                          _fmt(m["max_constraint_violation"]), str(row["late"]),
                          str(row["deadline_misses"]), str(row["fallbacks"]))
        _print_table(console, table)
        delay = ch["queueing_delay"] or {}
        console.print(
            f"channel: {ch['messages']} messages, {ch['bytes']} bytes; delivered "
            f"{ch['delivered']}, lost {ch['lost']}, collisions {ch['collisions']}, dropped "
            f"{ch['dropped']}; late {ch['late']}, deadline misses {ch['deadline_misses']}; "
            f"utilisation mean {ch['utilisation']['mean']:.3g}, max "
            f"{ch['utilisation']['max']:.3g}; queueing delay median "
            f"{_fmt(delay.get('median'))} s, max {_fmt(delay.get('max'))} s", markup=False)
    failed = [r.scenario for r in run.results if not r.completed]
    for res in run.results:
        for f in res.failures:
            err.print(f"failure: {res.scenario} at t = {f['t']:.4g}: {f['reason']}",
                      markup=False, highlight=False, soft_wrap=True)
    if failed or _OUTPUT_FAILED:
        raise typer.Exit(1)


@app.command("capacity")
def capacity_command(
        file: Annotated[Path, typer.Argument(help="Network file (TOML), or example:NAME.")],
        strategies: Annotated[str, typer.Option(
            "--strategies", help="Comma-separated strategies (their [controller] keys from "
            "the network file's [strategies] table).")] =
        "periodic,event-triggered-feedback,multiple-discretizations,contractive-set",
        loops: Annotated[str, typer.Option("--loops", help="LO:HI, the counts searched.")] =
        "1:50",
        seeds: Annotated[int, typer.Option(
            "--seeds", help="Seeds per count: a count fits when it fits on every one (the "
            "channel's losses and backoffs and the loops' jitter of x0 drawn afresh).")] = 3,
        workers: Annotated[int | None, typer.Option(
            "--workers", help="Processes of the local Dask cluster (default: the number of "
            "cores; 1: every run in this process).")] = None,
        scheduler: Annotated[str | None, typer.Option(
            "--scheduler", help="tcp://HOST:PORT of an existing Dask cluster (used as it "
            "is).")] = None,
        json_out: Annotated[Path | None, typer.Option(
            "--json", help="Write the answer and every run tried (every seed, every loop) as "
            "JSON (- for stdout).")] = None,
        plot: Annotated[Path | None, typer.Option(
            "--plot", help="Write a figure (.png, .pdf, .svg): loops that fit, one bar "
            "per strategy.")] = None,
        allow_large: Annotated[bool, typer.Option(
            "--allow-large", help="Search beyond the size budget (HI copies of every "
            "[[loop]] at most 1000 loops in all).")] = False,
        quiet: Annotated[bool, typer.Option("--quiet", "-q", help="No table.")] = False
        ) -> None:
    """Find, for each strategy, the largest number of loops that fit on the channel on every
    seed: every loop completes, keeps its constraints, misses no deadline, runs on its fallback
    law at most 10 % of the time and converges within 2x its own convergence time alone on an
    ideal channel (doubling, then bisection over the count; the runs of a step on Dask)."""
    from .scenario import network_file
    from .scenario.network_file import capacity, capacity_cell, load_network
    names = [s.strip() for s in strategies.split(",") if s.strip()]
    started: list[tuple[Any, Any]] = []           # (client, cluster), once the first is opened
    activity = _Activity("capacity") if not quiet and err.is_terminal else None

    def run_cells(specs: list[dict[str, Any]]) -> list[dict[str, Any]]:
        counts = sorted({(s["strategy"], s["count"]) for s in specs})
        step = ", ".join(f"{name} {n} loop{'s' if n > 1 else ''}" for name, n in counts)

        def done(k: int) -> None:               # on a terminal: the step's runs done so far
            if activity is not None:
                activity(f"{step}: {k} of {len(specs)} runs done")

        done(0)
        if scheduler is None and (workers == 1 or len(specs) == 1):
            cells = []
            for spec in specs:
                cells.append(capacity_cell(spec))
                done(len(cells))
            return cells
        if not started:
            from .study.sweep import open_cluster
            started.append(open_cluster(workers, scheduler))
        client = started[0][0]
        futures = client.map(capacity_cell, specs, pure=False, retries=1)
        if activity is not None:
            from distributed import as_completed
            for k, _ in enumerate(as_completed(futures, loop=client.loop), 1):
                done(k)
        return client.gather(futures)

    with _Interrupts():
        try:
            _check_writable(json_out, "--json")
            _check_writable(plot, "--plot")
            if not names:
                raise InputError("expected at least one strategy", key="--strategies")
            if workers is not None and scheduler is not None:
                raise InputError("give either --workers (a local cluster) or --scheduler (an "
                                 "existing one), not both", key="--scheduler")
            if workers is not None and workers < 1:
                raise InputError(f"expected a positive number of processes, got {workers}",
                                 key="--workers")
            lo, hi = _loops_arg(loops)
            net = load_network(str(file))

            def say(msg: str) -> None:
                if not quiet:
                    err.print(f"  {msg}", markup=False, highlight=False)

            answer = capacity(net, names, lo, hi, seeds=seeds, progress=say,
                              run_cells=run_cells, allow_large=allow_large)
        except InputError as exc:
            _fail_input(exc)
            return
        finally:
            if activity is not None:
                activity.close()
            for client, cluster in started:
                client.close()
                if cluster is not None:
                    cluster.close()
    doc = {"name": net.name, "network": net.source, "loops": [lo, hi], "seeds": seeds,
           "channel": {"capacity": net.capacity, "mac": net.mac, "slot": net.slot},
           "criterion": {"violation": network_file.VIOLATION_TOL,
                         "fallback_share": network_file.FALLBACK_SHARE,
                         "slowdown": network_file.SLOWDOWN},
           "strategies": answer}
    title = f"{net.name}: loops that fit ({net.mac}, {net.capacity:g} B/s, {seeds} seeds)"
    from .plotting import plot_capacity
    _write_outputs(json_out, lambda: doc, plot, lambda path: plot_capacity(
        {k: v["fits"] for k, v in answer.items()}, path, title=title))
    if not quiet:
        table = Table(title=f"{title}, searched {lo}:{hi}", header_style="bold",
                      caption="at the count that fits: the worst loop over every seed; the "
                      "theorem checks summed over loops and seeds")
        for col in ("strategy", "fits", "convergence / alone", "cost / alone", "on fallback",
                    "checks held, violated (fault, no fault)",
                    "what broke first (one more loop)"):
            table.add_column(col, justify="left" if col.startswith(("strategy", "what"))
                             else "right")
        for name, res in answer.items():
            first, fit = res["first_failure"], res["at_fit"] or {}
            broke = ("-" if first is None else f"{first['count']} loop"
                     f"{'s' if first['count'] > 1 else ''}: "
                     + "; ".join(first["broke"][:3])
                     + (f"; ... ({len(first['broke'])} in all)" if len(first["broke"]) > 3
                        else ""))
            checks = fit.get("theorem_checks")
            share = fit.get("fallback_share")
            table.add_row(escape(name), str(res["fits"]),
                          _fmt(fit.get("convergence_ratio"), "-"),
                          _fmt(fit.get("cost_ratio"), "-"),
                          "-" if share is None else f"{100 * share:.1f} %",
                          "-" if checks is None else (f"{checks['held']}, "
                                                      f"{checks['violated_under_fault']}, "
                                                      f"{checks['violated_no_fault']}"),
                          escape(broke))
        console = _tables(json_out)
        _print_table(console, table)
        for name, res in answer.items():
            checks = res["theorem_checks"]
            if checks is not None:
                console.print(f"{name}: theorem checks over every run tried: held "
                              f"{checks['held']}, violated under a fault "
                              f"{checks['violated_under_fault']}, violated with no fault "
                              f"{checks['violated_no_fault']}, not checked "
                              f"{checks['not_checked']}", markup=False, highlight=False,
                              soft_wrap=True)
    if _OUTPUT_FAILED:
        raise typer.Exit(1)


#: The rows of `apmpc compare`: (row label, metric; "a.b" for an entry of a table metric).
COMPARE_ROWS = (("transmissions", "transmissions"), ("cost", "cost"),
                ("convergence time", "convergence_time"),
                ("terminal entry time", "terminal_entry_time"),
                ("max constraint violation", "max_constraint_violation"),
                ("mean interval", "mean_interval"),
                ("decision time median", "decision_time.median"),
                ("ocp solves", "ocp_solves"))


def _metric_entry(metrics: dict[str, Any], key: str) -> tuple[Any, bool]:
    """The metric ``key`` ("a.b": entry b of table a) and whether the run has it."""
    val: Any = metrics
    for part in key.split("."):
        if not isinstance(val, dict) or part not in val:
            return None, False
        val = val[part]
    return val, True


@app.command()
def compare(runs: Annotated[list[Path], typer.Argument(
                help="Run results (JSON files written by apmpc run --json).")],
            plot: Annotated[Path | None, typer.Option(
                "--plot", help="Write a figure (.png, .pdf, .svg) of the runs overlaid: "
                "states, inputs and each run's transmissions.")] = None,
            json_out: Annotated[Path | None, typer.Option(
                "--json", help="Write the compared metrics as JSON (- for stdout).")] = None,
            quiet: Annotated[bool, typer.Option("--quiet", "-q", help="No table.")] = False,
            fmt: Annotated[str, typer.Option(
                "--format", help="The table (plain text when not a terminal), csv (one line "
                "per run), json or markdown.")] = "table"
            ) -> None:
    """Compare saved runs: their metrics side by side, one column per run (labelled by file
    name and strategy); --plot overlays their trajectories and transmissions."""
    from .plotting import label_runs
    try:
        fmt = _format_option(fmt)
        _check_writable(json_out, "--json")
        _check_writable(plot, "--plot")
        if json_out is not None and plot is not None and json_out.resolve() == plot.resolve():
            raise InputError("--json and --plot name the same file", key="--plot")
        labelled = label_runs(runs)
        labels, results = list(labelled), list(labelled.values())
        if plot is not None:
            n, m = results[0].x.shape[1], results[0].u.shape[1]
            for p, res in zip(runs, results, strict=True):
                if (res.x.shape[1], res.u.shape[1]) != (n, m):
                    raise InputError(f"cannot overlay runs of different dimensions: {str(p)!r} "
                                     f"has {res.x.shape[1]} states and {res.u.shape[1]} inputs, "
                                     f"{str(runs[0])!r} has {n} and {m}", key="--plot")
    except InputError as exc:
        _fail_input(exc)
        return
    doc = {"runs": [{"file": str(p), "label": label, "scenario": res.scenario,
                     "strategy": res.strategy, "completed": res.completed,
                     "metrics": {key: _metric_entry(res.metrics, key)[0]
                                 for _, key in COMPARE_ROWS}}
                    for p, label, res in zip(runs, labels, results, strict=True)]}
    from .plotting import plot_comparison
    _write_outputs(json_out, lambda: doc, plot, lambda path: plot_comparison(
        labelled, path, title=f"{len(results)} runs compared (the legend names them)"))
    if not quiet and fmt in ("csv", "json"):
        _print_records(_tables(json_out), fmt, [
            {"file": r["file"], "label": r["label"], "strategy": r["strategy"],
             "completed": r["completed"], **r["metrics"]} for r in doc["runs"]], doc)
    elif not quiet:
        table = Table(title=f"{len(results)} runs compared", header_style="bold")
        table.add_column("metric")
        for label, res in zip(labels, results, strict=True):
            table.add_column(escape(label.replace(f" ({res.strategy})", "\n" + res.strategy, 1)
                                    + ("" if res.completed else "\n(not completed)")),
                             justify="right")
        for name, key in COMPARE_ROWS:
            cells = []
            for res in results:
                val, present = _metric_entry(res.metrics, key)
                if not present:
                    cells.append("-")
                elif key == "decision_time.median":
                    cells.append("none" if val is None else f"{1e3 * val:.3g} ms")
                else:
                    cells.append(_fmt(val, NOT_REACHED if key.endswith("_time") else "none"))
            table.add_row(name, *map(escape, cells))
        _print_table(_tables(json_out), table, fmt)
    if _OUTPUT_FAILED:
        raise typer.Exit(1)


@app.command("report")
def report_command(
        directory: Annotated[Path, typer.Argument(help="A sweep's directory (with its "
                                                  "results.parquet).")],
        html: Annotated[Path | None, typer.Option(
            "--html", help="The HTML file to write (default DIR/report.html).")] = None
        ) -> None:
    """Write an HTML report of a sweep: one self-contained file (viewable offline) with
    transmissions against cost and each strategy's Pareto front, the metrics against every
    swept key, the intervals, the constraint violations and the failed cells."""
    from .study.report import write_report
    try:
        _check_writable(html, "--html")
        try:
            written = write_report(directory, html or directory / "report.html")
        except OSError as exc:
            _output_failed("--html", f"cannot write {str(html or directory / 'report.html')!r}"
                           f": {exc.strerror or exc}")
            _OUTPUT_FAILED.clear()
            raise typer.Exit(1) from None
    except InputError as exc:
        _fail_input(exc)
        return
    out.print(f"wrote {written}", markup=False, highlight=False, soft_wrap=True)


@app.command("list")
def list_cmd() -> None:
    """List the strategies, the thesis targets, the example scenarios, networks and studies
    (each with the command that runs it, from any directory)."""
    from . import thesis
    from .scenario import registry
    from .scenario.loading import example_scenarios, thesis_scenarios
    from .scenario.thesis_examples import EXAMPLES
    t = Table(title="strategies (\\[controller] strategy = ...)", header_style="bold")
    t.add_column("name")
    t.add_column("aliases")
    t.add_column("what it is")
    t.add_column("from")
    for r in registry.registered():
        t.add_row(r.entry.name, ", ".join(r.entry.aliases), escape(r.entry.summary),
                  escape(r.origin))
    out.print(t)
    from .models.plants import PLANTS
    t = Table(title="plant models (\\[plant] model = ...)", header_style="bold")
    t.add_column("name")
    t.add_column("local law")
    t.add_column("from")
    for p in PLANTS.registered():
        t.add_row(p.entry.name, "yes" if p.entry.local_law is not None else "", escape(p.origin))
    out.print(t)
    for line in (*registry.STRATEGIES.broken, *PLANTS.broken):   # one line each, the rest loads
        err.print(f"warning: {line}", markup=False, highlight=False, soft_wrap=True)
    t = Table(title="thesis targets", header_style="bold")
    t.add_column("command")
    t.add_column("what it reproduces")
    for target in thesis.targets():
        t.add_row(f"apmpc reproduce {target.name}", escape(target.title))
    t.add_row("apmpc reproduce all", "every target above")
    out.print(t)
    t = Table(title="example scenarios (also for apmpc controller, plant, contractive-set)",
              header_style="bold")
    t.add_column("command")
    t.add_column("description")
    for name in thesis_scenarios():
        t.add_row(f"apmpc run {name}",
                  escape(EXAMPLES[name.split(":", 1)[1]]["description"]))
    for name, path in example_scenarios().items():
        t.add_row(f"apmpc run {name}", escape(_first_comment(path)))
    out.print(t)
    from .scenario.network_file import example_networks
    t = Table(title="example networks (several loops on one channel)", header_style="bold")
    t.add_column("command")
    t.add_column("description")
    for name, path in example_networks().items():
        t.add_row(f"apmpc network {name}", escape(_first_comment(path)))
        t.add_row(f"apmpc capacity {name}", "loops that fit, per strategy")
    out.print(t)
    from .study.sweep import example_studies
    t = Table(title="example studies (parameter sweeps; apmpc report DIR writes their report)",
              header_style="bold")
    t.add_column("command", no_wrap=True)
    t.add_column("description")
    for name, path in example_studies().items():
        t.add_row(f"apmpc sweep {name} --out results/{path.stem}", escape(_first_comment(path)))
    out.print(t)


def _first_comment(path: Path) -> str:
    for line in path.read_text(encoding="utf-8").splitlines():
        if line.startswith("#"):
            return line.lstrip("# ").strip()
    return ""


def _target_table(res: Any) -> Any:
    """A reproduced table next to the thesis's values (a computed value of None is a time
    never reached, a value the thesis does not print is "n/a"), each computed cell with its
    footnote (:attr:`apmpc.thesis.TargetResult.footnotes`)."""
    from .study.tables import TextTable
    cols: list[str] = []
    for row in list(res.thesis.values()) + list(res.results.values()):
        for c in row:
            if c not in cols:
                cols.append(c)
    printed = {c for row in res.thesis.values() for c in row}
    headers = [""]
    for c in cols:
        headers.append(f"{c}\n(computed)")
        if c in printed:
            headers.append(f"{c}\n(thesis)")
    rows = list(res.results)
    rows += [r for r in res.thesis if r not in {q.split(" [")[0] for q in rows}]
    table = TextTable(res.title, headers, [])
    shown: set[str] = set()
    for row in rows:
        ours = res.results.get(row, {})
        # the thesis's values go next to the first computed row of that name
        name = row.split(" [")[0]
        theirs = res.thesis.get(name, {}) if name not in shown else {}
        shown.add(name)
        cells = [row]
        for c in cols:
            if c in res.footnotes.get(row, {}):
                table.notes[(len(table.rows), len(cells))] = res.footnotes[row][c]
            cells.append(_fmt(ours[c], NOT_REACHED) if c in ours else NOT_IN_THESIS)
            if c in printed:
                cells.append(_fmt(theirs[c], NOT_REACHED) if c in theirs else NOT_IN_THESIS)
        table.rows.append(cells)
    return table


def _target_records(res: Any) -> list[dict[str, Any]]:
    """``reproduce --table-format csv|json``: one record per computed value (a table's cell,
    a figure's scalar; a series is summarised), with the printed value and the footnote."""
    out = []
    if res.kind == "table":
        for row, cols in res.results.items():
            name = row.split(" [")[0]
            for col, v in cols.items():
                out.append({"target": res.target, "row": row, "column": col, "computed": v,
                            "thesis": res.thesis.get(name, {}).get(col),
                            "footnote": res.footnotes.get(row, {}).get(col)})
    else:
        for key, v in res.results.items():
            printed = res.thesis.get(key)
            out.append({"target": res.target, "row": key, "column": None,
                        "computed": v if not isinstance(v, list | dict) else _brief(v),
                        "thesis": printed if not isinstance(printed, list | dict)
                        else _brief(printed), "footnote": None})
    return out


def _print_target(res: Any, console: Console, fmt: str = "table") -> None:
    """A reproduced table (:func:`_target_table`), or a figure's series, with the notes and
    the figures written, in ``fmt`` (table or markdown)."""
    import textwrap

    from .thesis import describe
    width = console.width

    def say(text: str) -> None:
        _write(console, textwrap.fill(text, width, initial_indent="  ",
                                      subsequent_indent="    ", break_on_hyphens=False))

    if res.kind == "table":
        _print_table(console, _target_table(res), fmt)
    else:
        _write(console, res.title if fmt != "markdown" else f"**{res.title}**\n")
        for key, vals in res.results.items():
            say(f"computed {key}: {_brief(vals)}")
        for key, vals in res.thesis.items():
            say(f"thesis   {key}: {_brief(vals)}")
    for note in res.notes:
        say(f"note: {note}")
    for fig in res.figures:
        say(f"figure: {fig}")
    say(f"verdict: {describe(res.verdict)}")
    _write(console, "")


@app.command()
def reproduce(target: Annotated[str, typer.Argument(help="A thesis target (see apmpc list) "
                                                    "or all.")],
              json_out: Annotated[Path | None, typer.Option("--json", help="Write the "
                                                            "reproduced values as JSON (- for "
                                                            "stdout).")] = None,
              plots: Annotated[Path | None, typer.Option("--plots", help="Directory for "
                                                         "the figures.")] = None,
              runs: Annotated[Path | None, typer.Option("--runs", help="Directory for every "
                                                        "underlying run result.")] = None,
              fig_format: Annotated[str, typer.Option(
                  "--format", help="Format of the --plots figures: png, pdf or svg (or another "
                  "that matplotlib writes).")] = "png",
              table_format: Annotated[str, typer.Option(
                  "--table-format", help="The tables as tables (plain text when not a "
                  "terminal), markdown, csv or json (one record per computed value; the "
                  "closing verdict then goes to stderr).")] = "table") -> None:
    """Reproduce a table or figure of the thesis and print it next to the thesis's values;
    end with the verdict: the targets that match the thesis, those that differ (why, in one
    line each), where the outputs are and the time taken."""
    from . import thesis
    from ._json import write_json
    from .errors import StopRequested
    try:
        chosen = thesis.targets() if target == "all" else [thesis.lookup_target(target)]
        table_format = _format_option(table_format, "--table-format")
        _check_writable(json_out, "--json")
        _check_writable(plots, "--plots", directory=True)
        _check_writable(runs, "--runs", directory=True)
        fig_format = _figure_format_option(fig_format)
    except InputError as exc:
        _fail_input(exc)
        return
    console = _tables(json_out)
    opts = thesis.TargetOptions(plots=plots, format=fig_format)
    collected = []
    failed = False
    current = ""
    # Ctrl-C / SIGTERM stop the whole reproduction (StopRequested is not caught by simulate
    # as one run's failure): exit 130 and no --json of an unfinished reproduction
    with _Interrupts(StopRequested) as signals:
        try:
            bars = _Reproduction(chosen)
            opts.progress, opts.run_progress = bars.running, bars.simulated
            for tg in chosen:
                current = tg.name
                bars.start(tg.name)
                try:
                    res = thesis.run_target(tg, opts)
                except InputError as exc:
                    _fail_input(exc)
                    return
                finally:
                    bars.stop()
                wall = bars.finish()
                res.settings["wall_time_s"] = round(wall, 3)
                if plots is not None and not res.figures:
                    err.print(f"{tg.name}: no figure for this target", markup=False,
                              highlight=False)
                if table_format in ("table", "markdown"):
                    _print_target(res, console, table_format)
                collected.append(res)
                if runs is not None:
                    for label, r in res.runs.items():
                        safe = "".join(ch if ch.isalnum() or ch in "-._" else "_"
                                       for ch in label)
                        write_json(runs / f"{tg.name}-{safe}.json", r.to_dict())
                failed |= any(r.failures for r in res.runs.values())
            if json_out is not None:
                payload: Any = collected[0].to_dict() if len(collected) == 1 else \
                    {"targets": [r.to_dict() for r in collected]}
                _dump_json(json_out, payload, lenient=True)
            if table_format in ("csv", "json"):
                records = [rec for r in collected for rec in _target_records(r)]
                _print_records(console, table_format, records, records)
            _print_verdict(collected, bars, json_out, plots, runs,
                           err if table_format in ("csv", "json") else console)
        except KeyboardInterrupt:
            done = ", ".join(r.target for r in collected) or "none"
            _exit_interrupted(f"reproduction stopped during {current or 'start-up'} "
                              f"(finished targets: {done}); "
                              + ("--json not written" if json_out is not None
                                 else "no result written"), signals)
            return
        except OSError as exc:
            err.print(f"error: cannot write the results: {exc}", markup=False,
                      highlight=False, soft_wrap=True)
            raise typer.Exit(1) from None
    if failed:
        raise typer.Exit(1)


def _print_verdict(collected: list[Any], bars: _Reproduction, json_out: Path | None,
                   plots: Path | None, runs: Path | None, console: Console) -> None:
    """The closing summary of ``apmpc reproduce`` (:func:`apmpc.thesis.summary`), each line
    wrapped to the console's width."""
    import textwrap

    from . import thesis
    figures = sum(len(r.figures) for r in collected)
    written = [f"values: {'stdout' if str(json_out) == STDOUT else json_out}"
               if json_out is not None else None,
               f"figures: {figures} in {plots}" if plots is not None else None,
               f"run results: {sum(len(r.runs) for r in collected)} in {runs}"
               if runs is not None else None]
    outputs = [w for w in written if w is not None] or [
        "outputs: none written (--json FILE, --plots DIR and --runs DIR write them)"]
    took = _clock(bars.elapsed()) + (f" (estimated {_clock(bars.estimate())})"
                                     if len(collected) > 1 else "")
    lines = thesis.summary(collected, took=took, outputs=outputs)
    for line in lines:
        indent = " " * (len(line) - len(line.lstrip()) + 4)
        _write(console, textwrap.fill(line, console.width, subsequent_indent=indent,
                                      break_on_hyphens=False))


@app.command("contractive-set")
def contractive_set(
        scenario: Annotated[Path, typer.Argument(help="A linear scenario (X, U, delta).")],
        lam: Annotated[float | None, typer.Option("--lambda", help="Contraction factor "
                                                  "(default: \\[controller] lambda).")] = None,
        json_out: Annotated[Path | None, typer.Option("--json", help="Export H, h, vertices, "
                                                      "lambda, lambda_bar, delta (- for "
                                                      "stdout).")] = None,
        plot: Annotated[Path | None, typer.Option("--plot", help="Figure of the set "
                                                  "(.png, .pdf or .svg; 2-D projections for "
                                                  "n > 2).")] = None) -> None:
    """Compute (or load from the cache) the lambda-contractive set of a scenario and export it."""
    from .errors import StopRequested
    from .scenario.loading import contractive_set_of
    with _Interrupts(StopRequested) as signals:
        try:
            try:
                _check_writable(json_out, "--json")
                _check_writable(plot, "--plot")
                activity = _Activity("lambda-contractive set")

                def iteration(j: int, facets: int, budget: int) -> None:
                    # the iteration stops at the budget at the latest: an upper bound of the
                    # time left, from the mean time per iteration so far
                    eta = activity.elapsed() / j * (budget - j)
                    activity(f"iteration {j} of (3.31), at most {budget}: {facets} facets; "
                             f"ETA at most {_clock(eta)}")
                try:
                    cs = contractive_set_of(scenario, lam, progress=iteration)
                finally:
                    activity.close()
            except InputError as exc:
                _fail_input(exc)
                return
        except KeyboardInterrupt:
            _exit_interrupted("the set computation stopped; nothing written", signals)
            return
    if cs.from_cache:
        seconds = f"{cs.seconds:.2g} (from the cache; " + (
            "computing time not recorded)" if cs.computed_seconds is None
            else f"computed in {_fmt(cs.computed_seconds)} s)")
    else:
        seconds = _fmt(cs.seconds)
    table = Table(title=f"lambda-contractive set of {scenario}", header_style="bold")
    table.add_column("")
    table.add_column("value", justify="right")
    for key, val in (("lambda", cs.lam), ("lambda_bar (verified at the vertices)", cs.lam_bar),
                     ("delta", cs.delta), ("facets", cs.S.n_facets),
                     ("vertices", len(cs.S.vertices)), ("iterations of (3.31)", cs.iterations),
                     ("converged (a fixed point of (3.31))", "yes" if cs.converged else
                      "no: stopped early, S is lambda_bar-contractive (verified)"),
                     ("seconds", seconds)):
        table.add_row(escape(key), escape(_fmt(val)))
    _print_table(_tables(json_out), table)
    failed = False
    if json_out is not None:
        try:
            _dump_json(json_out, cs.to_dict())
        except (OSError, TypeError, ValueError) as exc:
            _output_failed("--json", f"cannot write {str(json_out)!r}: {exc}")
            failed = True
    if plot is not None:
        from .plotting import plot_sets
        try:
            plot_sets({f"S (lambda = {cs.lam:g})": cs.S}, str(plot), state_names=cs.state_names,
                      state_units=cs.state_units)
        except Exception as exc:
            _output_failed("--plot", f"cannot write the figure {str(plot)!r}: "
                           f"{type(exc).__name__}: {' '.join(str(exc).split())[:200]}")
            failed = True
    _OUTPUT_FAILED.clear()
    if failed:
        raise typer.Exit(1)


class _StatusLine:
    """A live status line on stderr: rewritten in place on a terminal (at most every 0.2 s),
    a line every ``every`` seconds otherwise; the last state is printed by :meth:`close`."""

    def __init__(self, enabled: bool = True, every: float = 5.0):
        self.enabled = enabled
        self.tty = err.is_terminal
        self.every = 0.2 if self.tty else every
        self._last = -math.inf
        self._text = ""
        self._status: Any = None

    def __call__(self, status: Any) -> None:
        if not self.enabled:
            return
        self._status = status
        now = time.monotonic()
        if now - self._last >= self.every:
            self._last = now
            self._show()

    def _show(self) -> None:
        self._text = self._status.line()
        if self.tty:
            sys.stderr.write("\r\x1b[2K" + self._text)
            sys.stderr.flush()
        else:
            err.print(self._text, markup=False, highlight=False)

    def close(self) -> None:
        if self.enabled and self._status is not None:
            self._show()
            if self.tty:
                sys.stderr.write("\n")

    def notice(self, text: str) -> None:
        """A message an operator must see (also with --quiet), on a line of its own."""
        if self.enabled and self.tty and self._text:
            sys.stderr.write("\r\x1b[2K")
            sys.stderr.flush()
        err.print(f"warning: {text}", markup=False, highlight=False, soft_wrap=True)
        if self.enabled and self.tty and self._text:
            sys.stderr.write(self._text)
            sys.stderr.flush()


_SIGNAL_EXIT = {"SIGTERM": 143, "SIGINT": 130}
_SIGNAL_TEXT = {"SIGTERM": "terminated (SIGTERM)", "SIGINT": "interrupted (SIGINT)"}


def _on_sigterm(stop: Any, seen: list[str], *, sigint: bool = False) -> None:
    """Handle SIGTERM (and, with ``sigint``, SIGINT) in the running event loop:
    ``stop("terminated (SIGTERM)")`` ends the run with its log's end event; ``seen`` records it
    for the exit status.  Taking SIGINT here too does not depend on asyncio's own Ctrl-C
    handling, which a process started with SIGINT ignored (a child of a shell or test runner
    that ignores it) never gets."""
    import asyncio
    import contextlib
    import signal

    def handler(name: str) -> None:
        seen.append(name)
        stop(_SIGNAL_TEXT[name])

    names = ("SIGTERM", "SIGINT") if sigint else ("SIGTERM",)
    # (no signal handlers on Windows or outside the main thread: the defaults stay)
    with contextlib.suppress(NotImplementedError, RuntimeError, ValueError):
        for name in names:
            asyncio.get_running_loop().add_signal_handler(getattr(signal, name), handler, name)


def _exit_on_signal(seen: list[str]) -> None:
    if seen:
        err.print(_SIGNAL_TEXT[seen[0]], markup=False)
        raise typer.Exit(_SIGNAL_EXIT[seen[0]])


def _one_blas_thread() -> None:
    """Keep BLAS to one thread in the network processes: their matrices are tiny, and idle
    OpenBLAS workers spin a whole core each (measured: the plant used 1.96 s of CPU per 2 s of
    wall time with two threads, 0.16 s with one), which delays datagrams on small machines."""
    from threadpoolctl import threadpool_limits
    threadpool_limits(limits=1, user_api="blas")


_KEY_FILE = typer.Option("--key-file", help="File holding the shared key (default: the "
                         "file named by $APMPC_KEY_FILE).")
_KEY_DIR = typer.Option("--key-dir", help="Directory of per-plant keys, one file PLANT_ID.key "
                        "(mode 0600) per plant: their datagrams carry the plant id and are "
                        "sealed with that plant's key.  With it, --key-file (optional; "
                        "$APMPC_KEY_FILE is not read) is the shared key of plants without "
                        "an id.")
_LOG = typer.Option("--log", help="The JSON-lines event log (default: apmpc-ROLE-SCENARIO-"
                    "TIME.jsonl in the current directory).")
_NO_LOG = typer.Option("--no-log", help="Write no event log.")


def _log_path(log: Path | None, no_log: bool, role: str, scenario: Any) -> Path | None:
    """--log, or the default log file of this process (None with --no-log)."""
    if no_log:
        return None
    if log is not None:
        return log
    stamp = time.strftime("%Y%m%d-%H%M%S")
    name = "".join(ch if ch.isalnum() or ch in "-._" else "_" for ch in scenario.name)
    return Path.cwd() / f"apmpc-{role}-{name}-{stamp}-{os.getpid()}.jsonl"

_QUIET = typer.Option("--quiet", "-q", help="No status line.")


class _BindError(Exception):
    """The controller's socket cannot be bound (exit 2)."""


@app.command()
def controller(
        scenario: Annotated[Path, typer.Argument(help="Scenario file (TOML).")],
        listen: Annotated[str, typer.Option("--listen", help="HOST:PORT to bind (port 0: any "
                                            "free port, printed).")] = "127.0.0.1:47800",
        key_file: Annotated[Path | None, _KEY_FILE] = None,
        key_dir: Annotated[Path | None, _KEY_DIR] = None,
        log: Annotated[Path | None, _LOG] = None,
        no_log: Annotated[bool, _NO_LOG] = False,
        idle_timeout: Annotated[float | None, typer.Option(
            "--idle-timeout", help="Stop the process after this many seconds without any "
                                   "report (plant sessions expire by --session-timeout).")
        ] = None,
        session_timeout: Annotated[float, typer.Option(
            "--session-timeout", help="A plant session that sends nothing for this many "
                                      "seconds expires.")] = 60.0,
        max_sessions: Annotated[int, typer.Option(
            "--max-sessions", help="Plant sessions served at once, by all the workers "
                                   "together (reports of further new sessions are dropped).")
        ] = 100,
        workers: Annotated[int, typer.Option(
            "--workers", help="Worker processes behind the one UDP port (SO_REUSEPORT, Linux: "
                              "a plant stays on one worker; each writes its own log, "
                              "LOG.wI.jsonl beside --log, which apmpc summarize reads with "
                              "it); 0: one per core (1 without SO_REUSEPORT).")] = 1,
        quiet: Annotated[bool, _QUIET] = False) -> None:
    """Serve the scenario's controller over authenticated UDP, to many plants at once (see
    also apmpc plant)."""
    import asyncio

    from ._validation import not_below_a_file
    from .net import ControllerProcess, EventLog, KeyRing, load_key, load_key_dir, parse_address
    from .net.controller import ControllerWorkers
    from .net.log import LOG_BATCH, LOG_INTERVAL
    from .net.transport import reuseport_problem
    from .scenario.loading import load_scenario
    _one_blas_thread()
    try:
        not_below_a_file(key_file, "--key-file")
        not_below_a_file(key_dir, "--key-dir")
        keys: bytes | KeyRing
        if key_dir is not None:
            keys = KeyRing(shared=None if key_file is None else load_key(key_file),
                           plants=load_key_dir(key_dir))
        else:
            keys = load_key(key_file)
        address = parse_address(listen, "--listen")
        _check_writable(log, "--log")
        if idle_timeout is not None and not idle_timeout > 0:
            raise InputError(f"expected a positive number of seconds, got {idle_timeout}",
                             key="--idle-timeout")
        if not (math.isfinite(session_timeout) and session_timeout > 0):
            raise InputError(f"expected a positive number of seconds, got {session_timeout}",
                             key="--session-timeout")
        if max_sessions < 1:
            raise InputError(f"expected at least 1, got {max_sessions}", key="--max-sessions")
        if workers < 0:
            raise InputError(f"expected 0 (one per core) or more, got {workers}",
                             key="--workers")
        why = reuseport_problem()
        if workers == 0:                  # one per core, where they can share the port
            workers = 1 if why is not None else (
                len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity")
                else os.cpu_count() or 1)
        if workers > 1 and why is not None:
            raise InputError(f"{why}: {workers} worker processes cannot share one UDP port "
                             "here; use --workers 1", key="--workers")
        sc = load_scenario(scenario)      # (and its strategy: before the workers' fork)
        log = _log_path(log, no_log, "controller", sc)
    except InputError as exc:
        _fail_input(exc)
        return
    if workers > 1:
        _controller_workers(ControllerWorkers(
            sc, address, keys, workers=workers, log=log, idle_timeout=idle_timeout,
            session_timeout=session_timeout, max_sessions=max_sessions,
            notice=_StatusLine(enabled=False).notice), listen, key_dir, keys)
        return
    status = _StatusLine(enabled=not quiet)
    events = EventLog(log, batch=LOG_BATCH, interval=LOG_INTERVAL)
    proc = ControllerProcess(sc, address, keys, log=events, idle_timeout=idle_timeout,
                             session_timeout=session_timeout, max_sessions=max_sessions,
                             status=status, notice=status.notice)
    seen: list[str] = []

    async def main() -> None:
        try:
            host, port = await proc.bind()
        except OSError as exc:
            # (errno texts of names that do not resolve come in exc.strerror too)
            raise _BindError(f"cannot listen on {listen}: "
                             f"{exc.strerror or exc}") from None
        err.print(f"controller of {sc.name} ({sc.strategy.name}) listening on {host}:{port}",
                  markup=False, soft_wrap=True)
        if isinstance(keys, KeyRing):
            err.print(f"keys of {len(keys.plants)} plants from {key_dir}"
                      + (", and the shared key" if keys.shared is not None else ""),
                      markup=False, soft_wrap=True)
        if log is not None:
            err.print(f"log: {log}", markup=False, soft_wrap=True)
        _on_sigterm(lambda reason: proc.stop(reason), seen, sigint=True)
        await proc.serve()

    try:
        asyncio.run(main())
    except _BindError as exc:
        events.close()
        _fail_input(InputError(str(exc), key="--listen"))
    except asyncio.CancelledError:
        if not seen:
            raise
    finally:
        status.close()
        events.close()
    _exit_on_signal(seen)


def _controller_workers(pool: Any, listen: str, key_dir: Path | None, keys: Any) -> None:
    """``apmpc controller --workers N`` (N > 1): bind, say where, run the workers (exit 1
    when one dies, 130 or 143 on a signal)."""
    from .net.controller import WorkerDied
    try:
        host, port = pool.bind()
    except OSError as exc:
        _fail_input(InputError(f"cannot listen on {listen}: {exc.strerror or exc}",
                               key="--listen"))
        return
    sc = pool.scenario
    err.print(f"controller of {sc.name} ({sc.strategy.name}) listening on {host}:{port}",
              markup=False, soft_wrap=True)
    err.print(f"{pool.workers} worker processes on that port (SO_REUSEPORT: each plant stays "
              "on one)", markup=False, soft_wrap=True)
    if key_dir is not None:
        err.print(f"keys of {len(keys.plants)} plants from {key_dir}"
                  + (", and the shared key" if keys.shared is not None else ""),
                  markup=False, soft_wrap=True)
    if pool.log is not None:
        err.print(f"log: {pool.log} (worker 0; " + ", ".join(pool.share.logs) + " beside it)",
                  markup=False, soft_wrap=True)
    try:
        stopped = pool.run()
    except WorkerDied as exc:
        err.print(f"error: {exc}", markup=False, soft_wrap=True)
        raise typer.Exit(1) from None
    _exit_on_signal([stopped] if stopped else [])


@app.command()
def plant(
        scenario: Annotated[Path, typer.Argument(help="Scenario file (TOML).")],
        controller_addr: Annotated[str, typer.Option("--controller", help="HOST:PORT of the "
                                                     "controller process.")],
        time_scale: Annotated[float, typer.Option(
            "--time-scale", help="Scenario seconds per wall-clock second.")] = 1.0,
        key_file: Annotated[Path | None, _KEY_FILE] = None,
        plant_id: Annotated[str | None, typer.Option(
            "--plant-id", help="This plant's id (a decimal integer): its datagrams carry it "
                               "and --key-file is this plant's own key (PLANT_ID.key of the "
                               "controller's --key-dir).")] = None,
        log: Annotated[Path | None, _LOG] = None,
        no_log: Annotated[bool, typer.Option("--no-log", help="Keep no event log (a temporary "
                                             "one gives the summary).")] = False,
        adapter: Annotated[str | None, typer.Option(
            "--adapter", help="module:factory or file.py:factory returning a PlantAdapter "
                              "(real hardware in place of the model).")] = None,
        json_out: Annotated[Path | None, typer.Option("--json", help="Write the result (from "
                                                      "the plant's side) as JSON (- for "
                                                      "stdout).")] = None,
        on_fault: Annotated[str | None, typer.Option(
            "--on-fault", help="stop | continue: what a fault does (the state leaves the "
                               "region the guarantee covers, or the controller falls silent); "
                               "default stop for the simulated plant, continue with "
                               "--adapter.")] = None,
        silence: Annotated[float | None, typer.Option(
            "--silence", help="Scenario seconds without an answer that make the "
                              "controller-silence fault (default 10 retry timeouts, at least "
                              "5 s of wall time).")] = None,
        quiet: Annotated[bool, _QUIET] = False) -> None:
    """Run the scenario's plant in real time against a controller process over UDP.

    The plant watches the loop's assumptions (round trip against tau_d, late packets, retries,
    time on the fallback, divergence, the controller's silence), warns when one breaks, and
    ends with one line saying whether the run kept them."""
    import asyncio

    from ._validation import not_below_a_file
    from .net import EventLog, PlantProcess, load_key, parse_address, parse_plant_id, summarize
    from .scenario.loading import load_callable, load_scenario
    _one_blas_thread()
    try:
        pid = None if plant_id is None else parse_plant_id(plant_id, "--plant-id")
        not_below_a_file(key_file, "--key-file")
        key = load_key(key_file)
        address = parse_address(controller_addr, "--controller")
        if not (math.isfinite(time_scale) and time_scale > 0):
            raise InputError(f"expected a positive number, got {time_scale}",
                             key="--time-scale")
        if on_fault is not None and on_fault not in ("stop", "continue"):
            raise InputError(f"expected stop or continue, got {on_fault!r}", key="--on-fault")
        if silence is not None and not (math.isfinite(silence) and silence > 0):
            raise InputError(f"expected a positive number of seconds, got {silence}",
                             key="--silence")
        _check_writable(log, "--log")
        _check_writable(json_out, "--json")
        sc = load_scenario(scenario)
        log = _log_path(log, no_log, "plant", sc)
        hw = None
        if adapter is not None:
            hw = load_callable(adapter, Path.cwd(), key="--adapter")(sc)
    except InputError as exc:
        _fail_input(exc)
        return
    status = _StatusLine(enabled=not quiet)
    log_path = log
    if log_path is None:
        import tempfile
        log_path = Path(tempfile.mkstemp(prefix="apmpc-plant-", suffix=".jsonl")[1])
    events = EventLog(log_path)
    seen: list[str] = []
    told: list[str] = []

    def notice(text: str) -> None:
        told.append(text)
        status.notice(text)

    try:
        try:
            proc = PlantProcess(sc, address, key, plant_id=pid, time_scale=time_scale,
                                log=events, adapter=hw, status=status, notice=notice,
                                on_fault=on_fault, silence=silence)  # type: ignore[arg-type]
        except ValueError as exc:       # e.g. an adapter whose read_state() has a wrong shape
            _fail_input(InputError(str(exc), key="--adapter" if adapter else None))
            return
        if log is not None and not quiet:
            err.print(f"log: {log_path}", markup=False, soft_wrap=True)
        async def main() -> None:
            _on_sigterm(proc.stop, seen)
            await proc.run()

        try:
            asyncio.run(main())
        except OSError as exc:          # the controller's name does not resolve, and the like
            _fail_input(InputError(f"cannot reach {controller_addr}: {exc}",
                                   key="--controller"))
            return
        result = summarize(log_path)
    finally:
        status.close()
        events.close()
        if log is None:
            log_path.unlink(missing_ok=True)
    _exit_on_signal(seen)
    _write_result(result, json_out, None)
    result.warnings = [w for w in result.warnings if w not in told]    # shown as they came
    closing = proc.closing_line()
    if result.metrics["convergence_time"] is None and result.completed:
        closing += "; the state did not converge within the run"
    _print_result(result, f"{sc.name}: {result.strategy} over the network", quiet,
                  _tables(json_out), closing=closing)


@app.command()
def summarize(
        log: Annotated[Path | None, typer.Argument(
            help="The plant's log (apmpc plant --log); not with --sessions.")] = None,
        controller_log: Annotated[list[Path] | None, typer.Option(
            "--controller-log", help="The controller's log: adds decisions, solves and "
                                     "losses of this plant's session (repeat it for a "
                                     "restarted controller).")] = None,
        sessions: Annotated[bool, typer.Option(
            "--sessions", help="List every plant session of the --controller-log(s) with its "
                               "counts, instead of one plant's run.")] = False,
        json_out: Annotated[Path | None, typer.Option("--json", help="Write the result as "
                                                      "JSON (- for stdout).")] = None,
        plot: Annotated[Path | None, typer.Option("--plot", help="Write a figure of "
                                                  "states, inputs and transmissions (.png, "
                                                  ".pdf or .svg: the suffix decides).")] = None,
        quiet: Annotated[bool, typer.Option("--quiet", "-q", help="No table.")] = False
) -> None:
    """Turn the logs of a run over the network into the metrics and plots of a simulated run,
    or list the plant sessions a controller served (--sessions)."""
    from ._validation import not_below_a_file
    from .net import session_table
    from .net import summarize as summarize_logs
    try:
        if sessions:
            if log is not None:
                raise InputError("give either a plant's log or --sessions (which lists the "
                                 "sessions of the --controller-log)", key="--sessions")
            if not controller_log:
                raise InputError("expected --controller-log CLOG: the sessions of which "
                                 "controller log?", key="--sessions")
            if plot is not None:
                raise InputError("a session list has no plot", key="--plot")
        elif log is None:
            raise InputError("expected the plant's log (apmpc plant --log), or --sessions "
                             "with --controller-log")
        _check_writable(json_out, "--json")
        _check_writable(plot, "--plot")
        for clog in controller_log or []:
            not_below_a_file(clog, "--controller-log")
        if sessions:
            table = session_table(controller_log or [])
        else:
            result = summarize_logs(log, controller_log or None)  # type: ignore[arg-type]
    except InputError as exc:
        _fail_input(exc)
        return
    if sessions:
        _print_sessions(table, json_out, quiet)
        return
    net = result.settings["network"]
    for note in net.get("notes") or []:   # no packet received, no end event: said first
        err.print(note, markup=False, highlight=False, soft_wrap=True)
    _write_result(result, json_out, plot)
    console = _tables(json_out)
    if not quiet:
        console.print(f"dropped datagrams: plant {_fmt(net['plant_dropped'])}"
                      + (f", controller {_fmt(net['controller_dropped'])}"
                         if "controller_dropped" in net else "")
                      + f", controller restarts {net['controller_restarts']}", markup=False)
    _print_result(result, f"{result.scenario}: {result.strategy} (from {log})", quiet, console)


def _print_sessions(table: dict[str, Any], json_out: Path | None, quiet: bool) -> None:
    """``apmpc summarize --sessions``: the table of plant sessions (and --json)."""
    if json_out is not None:
        try:
            _dump_json(json_out, table)
        except (OSError, TypeError, ValueError) as exc:
            _output_failed("--json", f"cannot write {str(json_out)!r}: "
                           f"{getattr(exc, 'strerror', None) or exc}")
            raise typer.Exit(1) from None
    if quiet:
        return
    console = _tables(json_out)
    rows = table["sessions"]
    view = Table(title=f"{len(rows)} plant sessions", show_header=True, header_style="bold")
    for name in ("plant", "session", "peer", "reports (stale)", "decisions (failures)",
                 "packets", "OCP solves", "dropped", "first", "last", "closed"):
        view.add_column(name, justify="left" if name in ("peer", "dropped", "closed")
                        else "right")
    for r in rows:
        peer = r["peer"]
        where = "-" if not peer else (f"[{peer[0]}]:{peer[1]}" if ":" in str(peer[0])
                                      else f"{peer[0]}:{peer[1]}")
        closed = r["closed"] or "open at the log's end"
        if r["restarted"] and closed != "replaced":
            closed += " (replaced)"
        view.add_row(
            "-" if r["plant"] is None else str(r["plant"]), f"{r['session']:016x}", where,
            f"{r['reports']} ({r['stale']})", f"{r['decisions']} ({r['failures']})",
            str(r["packets"]), str(r["ocp_solves"]), escape(_fmt(r["dropped"])),
            time.strftime("%H:%M:%S", time.localtime(r["first_wall"])),
            time.strftime("%H:%M:%S", time.localtime(r["last_wall"])), escape(closed))
    _print_table(console, view)
    console.print(f"drops not attributable to a session: {_fmt(table['dropped'])}",
                  markup=False)


@app.command()
def loadgen(
        scenario: Annotated[Path, typer.Argument(help="The controller's scenario file (TOML).")],
        controller_addr: Annotated[str, typer.Option("--controller", help="HOST:PORT of the "
                                                     "controller process.")],
        plants: Annotated[int, typer.Option("--plants", help="Emulated plants.")] = 10,
        key_dir: Annotated[Path | None, typer.Option(
            "--key-dir", help="The plants' keys (PLANT_ID.key): plant i uses the i-th plant "
                              "id of the directory.")] = None,
        key_file: Annotated[Path | None, _KEY_FILE] = None,
        duration: Annotated[float, typer.Option(
            "--duration", help="Wall seconds measured, after every plant had its first "
                               "answer.")] = 10.0,
        interval: Annotated[float | None, typer.Option(
            "--interval", help="Wall seconds between two reports of a plant (default the "
                               "strategy's base interval).")] = None,
        json_out: Annotated[Path | None, typer.Option("--json", help="Write the measurement "
                                                      "as JSON (- for stdout).")] = None,
        quiet: Annotated[bool, _QUIET] = False) -> None:
    """Emulate many plants against a controller process and time its answers (a capacity
    test: every plant reports every base interval, replaying the scenario's simulated run)."""
    import asyncio

    from ._validation import not_below_a_file
    from .net import load_key, load_key_dir, parse_address
    from .net.loadgen import LoadGenerator
    from .scenario.loading import load_scenario
    _one_blas_thread()
    try:
        address = parse_address(controller_addr, "--controller")
        if plants < 1:
            raise InputError(f"expected at least 1, got {plants}", key="--plants")
        if not (math.isfinite(duration) and duration > 0):
            raise InputError(f"expected a positive number of seconds, got {duration}",
                             key="--duration")
        if interval is not None and not (math.isfinite(interval) and interval > 0):
            raise InputError(f"expected a positive number of seconds, got {interval}",
                             key="--interval")
        not_below_a_file(key_file, "--key-file")
        not_below_a_file(key_dir, "--key-dir")
        keys: list[tuple[int | None, bytes]]
        if key_dir is not None:
            ring = load_key_dir(key_dir)
            if len(ring) < plants:
                raise InputError(f"holds {len(ring)} key files; --plants {plants} needs as "
                                 "many", key="--key-dir", source=str(key_dir))
            keys = [(pid, ring[pid]) for pid in sorted(ring)[:plants]]
        else:
            shared = load_key(key_file)
            keys = [(None, shared)] * plants
        _check_writable(json_out, "--json")
        sc = load_scenario(scenario)
    except InputError as exc:
        _fail_input(exc)
        return

    async def main() -> dict[str, Any]:
        gen = LoadGenerator(sc, address, keys, interval=interval)
        try:
            new = await gen.add(plants)
            t0 = time.monotonic()
            missing = await gen.warm_up(new, max(60.0, 5.0 * plants))
            warm = time.monotonic() - t0
            window = (await gen.measure(duration))[0]
        finally:
            gen.close()
        return {"plants": plants, "interval": gen.interval, "warm_up_s": warm,
                "never_answered": missing, **window.as_dict()}

    try:
        res = asyncio.run(main())
    except OSError as exc:
        _fail_input(InputError(f"cannot reach {controller_addr}: {exc}", key="--controller"))
        return
    if json_out is not None:
        _dump_json(json_out, res)
    if not quiet:
        def ms_(v: Any) -> str:
            return "-" if v is None else f"{1e3 * v:.3g} ms"

        _tables(json_out).print(
            f"{plants} plants, a report every {res['interval']:g} s each: answered "
            f"{res['answered']}, unanswered {res['unanswered']}; latency median "
            f"{ms_(res['median'])}, p99 {ms_(res['p99'])}, max {ms_(res['max'])} (half the "
            f"interval: {ms_(res['interval'] / 2)}); warm-up {res['warm_up_s']:.3g} s"
            + (f", {missing} plants never answered" if (missing := res["never_answered"])
               else ""), markup=False, soft_wrap=True)
    if res["never_answered"] or not res["answered"]:
        raise typer.Exit(1)


class _SweepStop(_Interrupts):
    """SIGINT / SIGTERM during a sweep: the first asks it to stop (nothing more is submitted,
    the running cells are cancelled, the finished ones are kept); a second stops at once."""

    def _handler(self, signum: int, frame: Any) -> None:
        from .errors import request_stop
        if self.signum is not None:
            raise KeyboardInterrupt()
        self.signum = signum
        request_stop()

    def __call__(self) -> bool:
        return self.signum is not None


class _SweepProgress:
    """Cells done / failed / remaining on stderr: a bar on a terminal, else a line at every
    tenth of the sweep."""

    def __init__(self, label: str, enabled: bool = True):
        self.label, self.enabled = label, enabled
        self.progress: Progress | None = None
        self.task: Any = None
        self.step = -1

    def __call__(self, ok: int, failed: int, total: int) -> None:
        if not self.enabled:
            return
        fields = {"ok": ok, "failed": failed, "remaining": total - ok - failed}
        if err.is_terminal:
            if self.progress is None:
                from rich.progress import TimeRemainingColumn
                self.progress = Progress(
                    TextColumn("{task.description}"), BarColumn(),
                    TextColumn("{task.fields[ok]} done, {task.fields[failed]} failed, "
                               "{task.fields[remaining]} remaining"),
                    TimeElapsedColumn(), TimeRemainingColumn(), console=err, transient=True)
                self.progress.start()
                self.task = self.progress.add_task(escape(self.label), total=total, **fields)
            self.progress.update(self.task, completed=ok + failed, **fields)
        elif (step := 10 * (ok + failed) // max(total, 1)) != self.step:
            self.step = step
            err.print(f"  {self.label}: {ok} done, {failed} failed, {fields['remaining']} "
                      "remaining", markup=False, highlight=False, soft_wrap=True)

    def close(self) -> None:
        if self.progress is not None:
            self.progress.stop()
            self.progress = None


@app.command("sweep")
def sweep_command(
        file: Annotated[Path, typer.Argument(help="Sweep file (TOML), or example:NAME "
                                                  "(apmpc list).")],
        out_dir: Annotated[str, typer.Option(
            "--out", help="Results directory: results.parquet (one row per cell), parts/, "
            "sweep.toml, cells.json, and runs/ with --keep-runs.")],
        workers: Annotated[int | None, typer.Option(
            "--workers", help="Processes of the local Dask cluster (default: the number of "
            "cores).")] = None,
        scheduler: Annotated[str | None, typer.Option(
            "--scheduler", help="tcp://HOST:PORT of an existing Dask cluster (used as it "
            "is).")] = None,
        resume: Annotated[bool, typer.Option(
            "--resume", help="Complete the sweep in --out: run only its cells without a "
            "row.")] = False,
        keep_runs: Annotated[bool, typer.Option(
            "--keep-runs", help="Also write each cell's run result to --out/runs/CELL.json.")]
        = False,
        serial: Annotated[bool, typer.Option(
            "--serial", help="Run the cells one after the other in this process, without "
            "Dask.")] = False,
        unsets: Annotated[list[str] | None, typer.Option(
            "--unset", help="KEY: remove a dotted scenario key, or a whole section, in every "
            "cell (repeat it), as the sweep file's unset list does; e.g. --unset "
            "estimator.")] = None,
        quiet: Annotated[bool, typer.Option("--quiet", "-q", help="No progress, no "
                                            "summary.")] = False) -> None:
    """Run a parameter sweep (a grid and random samples of dotted scenario keys), one run per
    cell on Dask, into --out/results.parquet (read it with apmpc.load_sweep).  Exit 1 when a
    cell failed (its reason is in the table), or when a file of --out could not be written
    (the finished cells are kept)."""
    from .study import read_sweep, run_sweep
    from .study.store import StoreError
    bar = _SweepProgress(str(file), enabled=not quiet)

    def notice(line: str) -> None:
        err.print(f"warning: {line}", markup=False, highlight=False, soft_wrap=True)

    with _SweepStop() as signals:
        try:
            try:
                sweep = read_sweep(file, unset=unsets or ())
                bar.label = sweep.name
                outcome = run_sweep(sweep, out_dir, workers=workers, scheduler=scheduler,
                                    serial=serial, resume=resume, keep_runs=keep_runs,
                                    progress=bar, stop=signals, notice=notice)
            finally:
                bar.close()
        except InputError as exc:
            _fail_input(exc)
            return
        except StoreError as exc:
            err.print(f"error: {exc}; the sweep stopped, its finished cells are kept in "
                      f"{out_dir} ('apmpc sweep {file} --out {out_dir} --resume' runs the "
                      "rest)", markup=False, highlight=False, soft_wrap=True)
            raise typer.Exit(1) from None
        except KeyboardInterrupt:
            _exit_interrupted(f"the sweep stopped at once; the finished cells are kept in "
                              f"{out_dir}", signals)
            return
    if outcome.interrupted:
        _exit_interrupted(f"{outcome.ok + outcome.failed} of {outcome.total} cells finished, "
                          f"kept in {out_dir}; 'apmpc sweep {file} --out {out_dir} --resume' "
                          "runs the rest", signals)
    if not quiet:
        out.print(f"{sweep.name}: {outcome.total} cells, {outcome.ok} ok, {outcome.failed} "
                  f"failed ({outcome.ran} run now, {outcome.elapsed_s:.1f} s); "
                  f"{outcome.out / 'results.parquet'}", markup=False, highlight=False,
                  soft_wrap=True)
    for cell, reason in outcome.failures[:5]:
        err.print(f"failed: cell {cell}: {reason}", markup=False, highlight=False,
                  soft_wrap=True)
    if len(outcome.failures) > 5:
        err.print(f"failed: ... {len(outcome.failures) - 5} more cells (the error column)",
                  markup=False, highlight=False)
    if outcome.failed:
        raise typer.Exit(1)


@app.command("codegen-node")
def codegen_node(
        scenario: Annotated[Path, typer.Argument(help="Scenario file (TOML).")],
        out_dir: Annotated[Path, typer.Option("--out", help="Directory of the C sources "
                                              "(created; its files are overwritten).")],
        max_payload: Annotated[int | None, typer.Option(
            "--max-payload", help="Bytes of the largest packet the node holds (default: 4 "
            "times the first packet, at least 1024).")] = None,
        quiet: Annotated[bool, typer.Option("--quiet", "-q", help="No summary.")] = False
        ) -> None:
    """Write the plant node of the scenario's strategy as portable C99 (docs/guide/
    microcontroller.md): the core apmpc_node.c (no heap, no OS calls), its generated
    apmpc_config.h, SHA-256/HMAC, the CasADi-generated model, and node_posix.c with a Makefile
    (make -C DIR builds DIR/apmpc-node, the C twin of apmpc plant)."""
    from .nodegen import generate_node
    from .scenario.loading import load_scenario
    try:
        _check_directory(out_dir, "--out")
        spec = generate_node(load_scenario(scenario), out_dir, max_payload=max_payload)
    except InputError as exc:
        _fail_input(exc)
    if not quiet:
        out.print(f"plant node of {scenario} in {out_dir}: n = {spec.n}, m = {spec.m}, plans "
                  f"{', '.join(spec.plans)}; rules {', '.join(spec.rules)}; packets up to "
                  f"{spec.max_payload} bytes (make -C {out_dir})", markup=False,
                  highlight=False, soft_wrap=True)


@app.command()
def version() -> None:
    """Print the version (as apmpc --version)."""
    out.print(_version(), markup=False, highlight=False)


def main() -> None:
    """Entry point of the console script."""
    try:
        app()
    except KeyboardInterrupt:
        err.print("interrupted", markup=False)
        sys.exit(130)
