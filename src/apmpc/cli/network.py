"""Several loops on one simulated shared channel: ``apmpc network`` (run a network file) and
``apmpc capacity`` (the largest number of loops that fit, per strategy).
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
    print_table,
    table_console,
    write_outputs,
)
from .progress import Activity, RunProgress
from .root import app
from .signals import Interrupts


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
    from ..scenario.network_file import load_network
    with Interrupts():
        try:
            check_writable(json_out, "--json")
            check_writable(plot, "--plot")
            net = load_network(str(file))
            # on a terminal: the loops being built, then the run's progress bar
            activity = Activity(f"{net.name}: building the loops") \
                if not quiet and ui.err.is_terminal else None
            bar = RunProgress(net.name, enabled=not quiet)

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
            fail_input(exc)
            return
    from ..plotting import plot_network
    write_outputs(json_out, lambda: {"name": net.name, "network": net.source,
                                     **run.to_dict()},
                  plot, lambda path: plot_network(run, path, title=(
                       f"{net.name}: {len(run.results)} loops, {net.mac}, "
                       f"{net.capacity:g} B/s")))
    console = table_console(json_out)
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
                          str(m["transmissions"]), fmt_value(m["convergence_time"], NOT_REACHED),
                          fmt_value(m["max_constraint_violation"]), str(row["late"]),
                          str(row["deadline_misses"]), str(row["fallbacks"]))
        print_table(console, table)
        delay = ch["queueing_delay"] or {}
        console.print(
            f"channel: {ch['messages']} messages, {ch['bytes']} bytes; delivered "
            f"{ch['delivered']}, lost {ch['lost']}, collisions {ch['collisions']}, dropped "
            f"{ch['dropped']}; late {ch['late']}, deadline misses {ch['deadline_misses']}; "
            f"utilisation mean {ch['utilisation']['mean']:.3g}, max "
            f"{ch['utilisation']['max']:.3g}; queueing delay median "
            f"{fmt_value(delay.get('median'))} s, max {fmt_value(delay.get('max'))} s",
            markup=False)
    failed = [r.scenario for r in run.results if not r.completed]
    for res in run.results:
        for f in res.failures:
            ui.err.print(f"failure: {res.scenario} at t = {f['t']:.4g}: {f['reason']}",
                         markup=False, highlight=False, soft_wrap=True)
    if failed or OUTPUT_FAILED:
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
    from ..scenario import capacity as fitting
    from ..scenario.capacity import capacity, capacity_cell
    from ..scenario.network_file import load_network
    names = [s.strip() for s in strategies.split(",") if s.strip()]
    started: list[tuple[Any, Any]] = []           # (client, cluster), once the first is opened
    activity = Activity("capacity") if not quiet and ui.err.is_terminal else None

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
            from ..study.engine import open_cluster
            started.append(open_cluster(workers, scheduler))
        client = started[0][0]
        futures = client.map(capacity_cell, specs, pure=False, retries=1)
        if activity is not None:
            from distributed import as_completed
            for k, _ in enumerate(as_completed(futures, loop=client.loop), 1):
                done(k)
        return client.gather(futures)

    with Interrupts():
        try:
            check_writable(json_out, "--json")
            check_writable(plot, "--plot")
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
                    ui.err.print(f"  {msg}", markup=False, highlight=False)

            answer = capacity(net, names, lo, hi, seeds=seeds, progress=say,
                              run_cells=run_cells, allow_large=allow_large)
        except InputError as exc:
            fail_input(exc)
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
           "criterion": {"violation": fitting.VIOLATION_TOL,
                         "fallback_share": fitting.FALLBACK_SHARE,
                         "slowdown": fitting.SLOWDOWN},
           "strategies": answer}
    title = f"{net.name}: loops that fit ({net.mac}, {net.capacity:g} B/s, {seeds} seeds)"
    from ..plotting import plot_capacity
    write_outputs(json_out, lambda: doc, plot, lambda path: plot_capacity(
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
                          fmt_value(fit.get("convergence_ratio"), "-"),
                          fmt_value(fit.get("cost_ratio"), "-"),
                          "-" if share is None else f"{100 * share:.1f} %",
                          "-" if checks is None else (f"{checks['held']}, "
                                                      f"{checks['violated_under_fault']}, "
                                                      f"{checks['violated_no_fault']}"),
                          escape(broke))
        console = table_console(json_out)
        print_table(console, table)
        for name, res in answer.items():
            checks = res["theorem_checks"]
            if checks is not None:
                console.print(f"{name}: theorem checks over every run tried: held "
                              f"{checks['held']}, violated under a fault "
                              f"{checks['violated_under_fault']}, violated with no fault "
                              f"{checks['violated_no_fault']}, not checked "
                              f"{checks['not_checked']}", markup=False, highlight=False,
                              soft_wrap=True)
    if OUTPUT_FAILED:
        raise typer.Exit(1)
