"""``apmpc summarize``: the logs of a run over the network (``apmpc plant``, ``apmpc
controller``) turned into the metrics and figures of a simulated run, or the list of the plant
sessions a controller served.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.markup import escape
from rich.table import Table

from ..errors import InputError
from . import output as ui
from .output import (
    check_writable,
    dump_json,
    fail_input,
    fmt_value,
    output_failed,
    print_table,
    table_console,
)
from .results import print_result, write_result
from .root import app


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
    from .._validation import not_below_a_file
    from ..net import session_table
    from ..net import summarize as summarize_logs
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
        check_writable(json_out, "--json")
        check_writable(plot, "--plot")
        for clog in controller_log or []:
            not_below_a_file(clog, "--controller-log")
        if sessions:
            table = session_table(controller_log or [])
        else:
            result = summarize_logs(log, controller_log or None)  # type: ignore[arg-type]
    except InputError as exc:
        fail_input(exc)
        return
    if sessions:
        _print_sessions(table, json_out, quiet)
        return
    net = result.settings["network"]
    for note in net.get("notes") or []:   # no packet received, no end event: said first
        ui.err.print(note, markup=False, highlight=False, soft_wrap=True)
    write_result(result, json_out, plot)
    console = table_console(json_out)
    if not quiet:
        console.print(f"dropped datagrams: plant {fmt_value(net['plant_dropped'])}"
                      + (f", controller {fmt_value(net['controller_dropped'])}"
                         if "controller_dropped" in net else "")
                      + f", controller restarts {net['controller_restarts']}", markup=False)
    print_result(result, f"{result.scenario}: {result.strategy} (from {log})", quiet, console)


def _print_sessions(table: dict[str, Any], json_out: Path | None, quiet: bool) -> None:
    """``apmpc summarize --sessions``: the table of plant sessions (and --json)."""
    if json_out is not None:
        try:
            dump_json(json_out, table)
        except (OSError, TypeError, ValueError) as exc:
            output_failed("--json", f"cannot write {str(json_out)!r}: "
                          f"{getattr(exc, 'strerror', None) or exc}")
            raise typer.Exit(1) from None
    if quiet:
        return
    console = table_console(json_out)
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
            str(r["packets"]), str(r["ocp_solves"]), escape(fmt_value(r["dropped"])),
            time.strftime("%H:%M:%S", time.localtime(r["first_wall"])),
            time.strftime("%H:%M:%S", time.localtime(r["last_wall"])), escape(closed))
    print_table(console, view)
    console.print(f"drops not attributable to a session: {fmt_value(table['dropped'])}",
                  markup=False)
