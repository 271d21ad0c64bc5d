"""``apmpc reproduce``: a table or figure of the thesis (or all of them) next to the thesis's
values, ending with the verdict.
"""

from __future__ import annotations

import contextlib
from collections.abc import Iterator
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Console

from ..errors import InputError
from . import output as ui
from .output import (
    NOT_IN_THESIS,
    NOT_REACHED,
    STDOUT,
    brief,
    check_writable,
    dump_json,
    fail_input,
    figure_format_option,
    fmt_value,
    format_option,
    print_records,
    print_table,
    table_console,
    write_plain,
)
from .progress import Reproduction, clock
from .root import app
from .signals import Interrupts, exit_interrupted


def _target_table(res: Any) -> Any:
    """A reproduced table next to the thesis's values (a computed value of None is a time
    never reached, a value the thesis does not print is "n/a"), each computed cell with its
    footnote (:attr:`apmpc.thesis.TargetResult.footnotes`)."""
    from ..study.tables import TextTable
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
            cells.append(fmt_value(ours[c], NOT_REACHED) if c in ours else NOT_IN_THESIS)
            if c in printed:
                cells.append(fmt_value(theirs[c], NOT_REACHED) if c in theirs else NOT_IN_THESIS)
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
                        "computed": v if not isinstance(v, list | dict) else brief(v),
                        "thesis": printed if not isinstance(printed, list | dict)
                        else brief(printed), "footnote": None})
    return out


def _print_target(res: Any, console: Console, fmt: str = "table") -> None:
    """A reproduced table (:func:`_target_table`), or a figure's series, with the notes and
    the figures written, in ``fmt`` (table or markdown)."""
    import textwrap

    from ..thesis import describe
    width = console.width

    def say(text: str) -> None:
        write_plain(console, textwrap.fill(text, width, initial_indent="  ",
                                           subsequent_indent="    ", break_on_hyphens=False))

    if res.kind == "table":
        print_table(console, _target_table(res), fmt)
    else:
        write_plain(console, res.title if fmt != "markdown" else f"**{res.title}**\n")
        for key, vals in res.results.items():
            say(f"computed {key}: {brief(vals)}")
        for key, vals in res.thesis.items():
            say(f"thesis   {key}: {brief(vals)}")
    for note in res.notes:
        say(f"note: {note}")
    for fig in res.figures:
        say(f"figure: {fig}")
    say(f"verdict: {describe(res.verdict)}")
    write_plain(console, "")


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
              workers: Annotated[int | None, typer.Option(
                  "--workers", show_default=False,
                  help="Processes that run the targets' runs: 1 runs everything in this "
                  "process; N > 1 a local Dask cluster of N, 0 one per core, each shared run "
                  "computed once, when the engine's rule says the workers pay "
                  "(apmpc.study.engine); the outputs are the serial path's.  Default: 0 for "
                  "all (one per core), 1 for a single target.")] = None,
              table_format: Annotated[str, typer.Option(
                  "--table-format", help="The tables as tables (plain text when not a "
                  "terminal), markdown, csv or json (one record per computed value; the "
                  "closing verdict then goes to stderr).")] = "table") -> None:
    """Reproduce a table or figure of the thesis and print it next to the thesis's values;
    end with the verdict: the targets that match the thesis, those that differ (why, in one
    line each), where the outputs are and the time taken."""
    from .. import thesis
    from .._json import write_json
    from ..errors import StopRequested
    try:
        chosen = thesis.targets() if target == "all" else [thesis.lookup_target(target)]
        table_format = format_option(table_format, "--table-format")
        check_writable(json_out, "--json")
        check_writable(plots, "--plots", directory=True)
        check_writable(runs, "--runs", directory=True)
        fig_format = figure_format_option(fig_format)
        if workers is None:          # the whole thesis pays for the workers; one target rarely
            workers = 0 if target == "all" else 1
        if workers < 0:
            raise InputError(f"expected 1 (this process), N > 1 processes or 0 (one per "
                             f"core), got {workers}", key="--workers")
    except InputError as exc:
        fail_input(exc)
        return
    console = table_console(json_out)
    opts = thesis.TargetOptions(plots=plots, format=fig_format)
    collected = []
    failed = False
    current = ""
    # Ctrl-C / SIGTERM stop the whole reproduction (StopRequested is not caught by simulate
    # as one run's failure): exit 130 and no --json of an unfinished reproduction
    with Interrupts(StopRequested) as signals, _results(chosen, opts, workers) as results:
        try:
            bars = Reproduction(chosen)
            opts.progress, opts.run_progress = bars.running, bars.simulated
            opts.cancel = signals.cancel
            for tg in chosen:
                current = tg.name
                bars.start(tg.name)
                try:
                    res = next(results)
                except InputError as exc:
                    fail_input(exc)
                    return
                finally:
                    bars.stop()
                wall = bars.finish()
                res.settings["wall_time_s"] = round(wall, 3)
                if plots is not None and not res.figures:
                    ui.err.print(f"{tg.name}: no figure for this target", markup=False,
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
                dump_json(json_out, payload, lenient=True)
            if table_format in ("csv", "json"):
                records = [rec for r in collected for rec in _target_records(r)]
                print_records(console, table_format, records, records)
            _print_verdict(collected, bars, json_out, plots, runs,
                           ui.err if table_format in ("csv", "json") else console)
        except KeyboardInterrupt:
            done = ", ".join(r.target for r in collected) or "none"
            exit_interrupted(f"reproduction stopped during {current or 'start-up'} "
                             f"(finished targets: {done}); "
                             + ("--json not written" if json_out is not None
                                else "no result written"), signals)
            return
        except OSError as exc:
            ui.err.print(f"error: cannot write the results: {exc}", markup=False,
                         highlight=False, soft_wrap=True)
            raise typer.Exit(1) from None
    if failed:
        raise typer.Exit(1)


@contextlib.contextmanager
def _results(chosen: list[Any], opts: Any, workers: int) -> Iterator[Iterator[Any]]:
    """Each target's result in order: in this process (``workers`` 1), else on the sweep
    engine's workers (:func:`apmpc.study.reproduce`), closed at the end."""
    if workers == 1:
        from .. import thesis
        yield (thesis.run_target(tg, opts) for tg in chosen)
        return
    from ..study.engine import Engine
    from ..study.reproduce import reproduce as on_engine
    engine = Engine(workers=workers or None)
    with contextlib.closing(on_engine(chosen, opts, engine=engine)) as results:
        try:
            yield results
        finally:
            engine.close()


def _print_verdict(collected: list[Any], bars: Reproduction, json_out: Path | None,
                   plots: Path | None, runs: Path | None, console: Console) -> None:
    """The closing summary of ``apmpc reproduce`` (:func:`apmpc.thesis.summary`), each line
    wrapped to the console's width."""
    import textwrap

    from .. import thesis
    figures = sum(len(r.figures) for r in collected)
    written = [f"values: {'stdout' if str(json_out) == STDOUT else json_out}"
               if json_out is not None else None,
               f"figures: {figures} in {plots}" if plots is not None else None,
               f"run results: {sum(len(r.runs) for r in collected)} in {runs}"
               if runs is not None else None]
    outputs = [w for w in written if w is not None] or [
        "outputs: none written (--json FILE, --plots DIR and --runs DIR write them)"]
    took = clock(bars.elapsed()) + (f" (estimated {clock(bars.estimate())})"
                                    if len(collected) > 1 else "")
    lines = thesis.summary(collected, took=took, outputs=outputs)
    for line in lines:
        indent = " " * (len(line) - len(line.lstrip()) + 4)
        write_plain(console, textwrap.fill(line, console.width, subsequent_indent=indent,
                                           break_on_hyphens=False))
