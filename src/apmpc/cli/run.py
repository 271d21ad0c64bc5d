"""``apmpc run``: one closed-loop simulation of a scenario file."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Annotated

import typer

from ..errors import InputError
from . import output as ui
from .output import OUTPUT_FAILED, STDOUT, check_writable, fail_input, format_option, table_console
from .progress import RunProgress
from .results import print_result, write_result
from .root import app
from .signals import Interrupts, exit_interrupted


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
    from ..scenario.loading import load_scenario
    from ..scenario.overrides import command_line_overrides
    with Interrupts() as signals:
        try:
            try:
                fmt = format_option(fmt)
                check_writable(json_out, "--json")
                check_writable(plot, "--plot")
                if json_out is not None and plot is not None and \
                        json_out.resolve() == plot.resolve():
                    raise InputError("--json and --plot name the same file", key="--plot")
                t_load = time.perf_counter()

                def offline(msg: str) -> None:   # progress of long set computations, for
                    # a person at a terminal (never mixed into a piped error message)
                    if not quiet and ui.err.is_terminal and time.perf_counter() - t_load > 1.0:
                        ui.err.print(f"  {msg}", markup=False)

                try:
                    given = command_line_overrides(overrides, unsets)
                except InputError as exc:      # named after the file, as load_scenario does
                    raise exc.located(source=str(scenario)) from None
                sc = load_scenario(scenario, progress=offline, overrides=given)
                progress = RunProgress(f"{sc.name} ({sc.strategy.name})", enabled=not quiet)
                try:
                    result = sc.run(progress=progress)
                finally:
                    progress.close()
            except InputError as exc:
                fail_input(exc)
                return
        except KeyboardInterrupt:
            exit_interrupted("stopped before the run started; nothing written", signals)
            return
        try:
            if signals.interrupted or result.interrupted:
                write_result(result, json_out, None)
                OUTPUT_FAILED.clear()
                t_end = float(result.t[-1]) if len(result.t) else 0.0
                exit_interrupted(f"the run stopped at t = {t_end:.4g} of {sc.duration:g}"
                                 + ("; nothing written" if json_out is None else
                                    "; the partial result (completed = false) is "
                                    + ("on stdout" if str(json_out) == STDOUT
                                       else f"in {json_out}")), signals)
            write_result(result, json_out, plot)
        except KeyboardInterrupt:      # a second signal while writing: files are whole or absent
            OUTPUT_FAILED.clear()
            exit_interrupted("while writing the results", signals)
    print_result(result, f"{sc.name}: {result.strategy}", quiet, table_console(json_out), fmt=fmt)
