"""``apmpc contractive-set``: the lambda-contractive set of a linear scenario (Chapter 3)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from rich.markup import escape
from rich.table import Table

from ..errors import InputError
from .output import (
    OUTPUT_FAILED,
    check_writable,
    dump_json,
    fail_input,
    fmt_value,
    output_failed,
    print_table,
    table_console,
)
from .progress import Activity, clock
from .root import app
from .signals import Interrupts, exit_interrupted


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
    from ..errors import StopRequested
    from ..scenario.loading import contractive_set_of
    with Interrupts(StopRequested) as signals:
        try:
            try:
                check_writable(json_out, "--json")
                check_writable(plot, "--plot")
                activity = Activity("lambda-contractive set")

                def iteration(j: int, facets: int, budget: int) -> None:
                    # the iteration stops at the budget at the latest: an upper bound of the
                    # time left, from the mean time per iteration so far
                    eta = activity.elapsed() / j * (budget - j)
                    activity(f"iteration {j} of (3.31), at most {budget}: {facets} facets; "
                             f"ETA at most {clock(eta)}")
                try:
                    cs = contractive_set_of(scenario, lam, progress=iteration)
                finally:
                    activity.close()
            except InputError as exc:
                fail_input(exc)
                return
        except KeyboardInterrupt:
            exit_interrupted("the set computation stopped; nothing written", signals)
            return
    if cs.from_cache:
        seconds = f"{cs.seconds:.2g} (from the cache; " + (
            "computing time not recorded)" if cs.computed_seconds is None
            else f"computed in {fmt_value(cs.computed_seconds)} s)")
    else:
        seconds = fmt_value(cs.seconds)
    table = Table(title=f"lambda-contractive set of {scenario}", header_style="bold")
    table.add_column("")
    table.add_column("value", justify="right")
    for key, val in (("lambda", cs.lam), ("lambda_bar (verified at the vertices)", cs.lam_bar),
                     ("delta", cs.delta), ("facets", cs.S.n_facets),
                     ("vertices", len(cs.S.vertices)), ("iterations of (3.31)", cs.iterations),
                     ("converged (a fixed point of (3.31))", "yes" if cs.converged else
                      "no: stopped early, S is lambda_bar-contractive (verified)"),
                     ("seconds", seconds)):
        table.add_row(escape(key), escape(fmt_value(val)))
    print_table(table_console(json_out), table)
    failed = False
    if json_out is not None:
        try:
            dump_json(json_out, cs.to_dict())
        except (OSError, TypeError, ValueError) as exc:
            output_failed("--json", f"cannot write {str(json_out)!r}: {exc}")
            failed = True
    if plot is not None:
        from ..plotting import plot_sets
        try:
            plot_sets({f"S (lambda = {cs.lam:g})": cs.S}, str(plot), state_names=cs.state_names,
                      state_units=cs.state_units)
        except Exception as exc:
            output_failed("--plot", f"cannot write the figure {str(plot)!r}: "
                          f"{type(exc).__name__}: {' '.join(str(exc).split())[:200]}")
            failed = True
    OUTPUT_FAILED.clear()
    if failed:
        raise typer.Exit(1)
