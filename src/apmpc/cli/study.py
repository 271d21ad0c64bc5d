"""The commands of studies: ``apmpc sweep`` (a parameter sweep on Dask), ``apmpc report``
(its HTML report) and ``apmpc compare`` (saved runs side by side).
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import typer
from rich.markup import escape
from rich.table import Table

from ..errors import InputError
from . import output as ui
from .output import (
    NOT_REACHED,
    OUTPUT_FAILED,
    check_writable,
    fail_input,
    fmt_value,
    format_option,
    output_failed,
    print_records,
    print_table,
    table_console,
    write_outputs,
)
from .progress import SweepProgress
from .root import app
from .signals import SweepStop, exit_interrupted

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
    from ..plotting import label_runs
    try:
        fmt = format_option(fmt)
        check_writable(json_out, "--json")
        check_writable(plot, "--plot")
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
        fail_input(exc)
        return
    doc: dict[str, Any] = {"runs": [
        {"file": str(p), "label": label, "scenario": res.scenario, "strategy": res.strategy,
         "completed": res.completed,
         "metrics": {key: _metric_entry(res.metrics, key)[0] for _, key in COMPARE_ROWS}}
        for p, label, res in zip(runs, labels, results, strict=True)]}
    from ..plotting import plot_comparison
    write_outputs(json_out, lambda: doc, plot, lambda path: plot_comparison(
        labelled, path, title=f"{len(results)} runs compared (the legend names them)"))
    if not quiet and fmt in ("csv", "json"):
        print_records(table_console(json_out), fmt, [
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
                    cells.append(fmt_value(val, NOT_REACHED if key.endswith("_time") else "none"))
            table.add_row(name, *map(escape, cells))
        print_table(table_console(json_out), table, fmt)
    if OUTPUT_FAILED:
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
    from ..study.report import write_report
    try:
        check_writable(html, "--html")
        try:
            written = write_report(directory, html or directory / "report.html")
        except OSError as exc:
            output_failed("--html", f"cannot write {str(html or directory / 'report.html')!r}"
                          f": {exc.strerror or exc}")
            OUTPUT_FAILED.clear()
            raise typer.Exit(1) from None
    except InputError as exc:
        fail_input(exc)
        return
    ui.out.print(f"wrote {written}", markup=False, highlight=False, soft_wrap=True)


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
    from ..study import read_sweep, run_sweep
    from ..study.store import StoreError
    bar = SweepProgress(str(file), enabled=not quiet)

    def notice(line: str) -> None:
        ui.err.print(f"warning: {line}", markup=False, highlight=False, soft_wrap=True)

    with SweepStop() as signals:
        try:
            try:
                sweep = read_sweep(file, unset=unsets or ())
                bar.label = sweep.name
                outcome = run_sweep(sweep, out_dir, workers=workers, scheduler=scheduler,
                                    serial=serial, resume=resume, keep_runs=keep_runs,
                                    progress=bar, stop=signals.cancel, notice=notice)
            finally:
                bar.close()
        except InputError as exc:
            fail_input(exc)
            return
        except StoreError as exc:
            ui.err.print(f"error: {exc}; the sweep stopped, its finished cells are kept in "
                         f"{out_dir} ('apmpc sweep {file} --out {out_dir} --resume' runs the "
                         "rest)", markup=False, highlight=False, soft_wrap=True)
            raise typer.Exit(1) from None
        except KeyboardInterrupt:
            exit_interrupted(f"the sweep stopped at once; the finished cells are kept in "
                             f"{out_dir}", signals)
            return
    if outcome.interrupted:
        exit_interrupted(f"{outcome.ok + outcome.failed} of {outcome.total} cells finished, "
                         f"kept in {out_dir}; 'apmpc sweep {file} --out {out_dir} --resume' "
                         "runs the rest", signals)
    if not quiet:
        ui.out.print(f"{sweep.name}: {outcome.total} cells, {outcome.ok} ok, {outcome.failed} "
                     f"failed ({outcome.ran} run now, {outcome.elapsed_s:.1f} s); "
                     f"{outcome.out / 'results.parquet'}", markup=False, highlight=False,
                     soft_wrap=True)
    for cell, reason in outcome.failures[:5]:
        ui.err.print(f"failed: cell {cell}: {reason}", markup=False, highlight=False,
                     soft_wrap=True)
    if len(outcome.failures) > 5:
        ui.err.print(f"failed: ... {len(outcome.failures) - 5} more cells (the error column)",
                     markup=False, highlight=False)
    if outcome.failed:
        raise typer.Exit(1)
