"""A run's result as the commands print it (``apmpc run``, ``plant``, ``summarize``): the
metrics table, the constants, the disturbance and the ledger, the warnings and failures, and
the exit status 1 of a failed run.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import typer
from rich.console import Console
from rich.markup import escape
from rich.table import Table

from . import output as ui
from .output import (
    NOT_REACHED,
    OUTPUT_FAILED,
    brief,
    fmt_value,
    print_records,
    print_table,
    write_outputs,
)

#: What the plant's own summary says of the controller's counts, which only its log has.
_WITH_CONTROLLER_LOG = "apmpc summarize PLANT_LOG --controller-log CLOG"
_CONTROLLER_SIDE = "in the controller's log"


def metrics_table(metrics: dict[str, Any], title: str) -> Table:
    # as wide as its title, which would otherwise wrap to the two columns' width
    table = Table(title=title, show_header=True, header_style="bold", min_width=len(title))
    table.add_column("metric")
    table.add_column("value", justify="right")
    for key, val in metrics.items():
        if key == "soft_constraints":
            since = val["satisfied_from"]
            text = (f"{', '.join(val['rows'])} (weight {fmt_value(val['weight'])}): largest "
                    f"violation {fmt_value(val['max_violation'])}, final "
                    f"{fmt_value(val['final_violation'])}, satisfied from "
                    f"{NOT_REACHED if since is None else fmt_value(since)}")
        elif key == "estimation":
            bound = val["error_bound"]
            text = (f"{val['kind']}: error rms {fmt_value(val['rms_error'])}, largest "
                    f"{fmt_value(val['max_error'])}, final {fmt_value(val['final_error'])} over "
                    f"{val['samples']} samples" + ("" if bound is None else (
                        f"; bound {fmt_value(bound['value'])} ({bound['kind']}"
                        + ("" if bound['confidence'] is None
                           else f" {fmt_value(bound['confidence'])}")
                        + f"), held at {fmt_value(100 * val['within_bound'])} % of the samples")))
        elif key == "assumptions":          # a run over the network: the plant's watch
            rt = val["round_trip"]
            text = ("kept" if val["kept"] else "broken") + (
                f": round trip median {fmt_value(rt['median'])} s, max {fmt_value(rt['max'])} s "
                f"(tau_d {fmt_value(val['tau_d'])} s)" if rt["max"] is not None else "") + (
                f", {val['late_packets']} late packets, {val['retries']} retries of "
                f"{val['reports']} reports, {fmt_value(val['fallback_time'])} s on the fallback")
            cp = val.get("compute") or {}
            if cp.get("max") is not None:
                text += (f"; compute median {fmt_value(cp['median'])} s, p99 "
                         f"{fmt_value(cp['p99'])} s, max {fmt_value(cp['max'])} s ({cp['source']})")
            if val["fault"] is not None:
                text += f"; fault at t = {fmt_value(val['fault']['t'])}: {val['fault']['reason']}"
        elif key == "theorem_checks":
            text = (f"{val['name']}: {val['held']} held, {val['violated_under_fault']} "
                    f"violated under a fault, {val['violated_no_fault']} with no fault, "
                    f"{val['not_checked']} not checked")
        elif key == "segments":            # one line per setpoint segment
            text = "\n".join(
                f"t {fmt_value(seg['t_start'])} to {fmt_value(seg['t_end'])}: x_s "
                f"{brief(seg['x_s'])}, "
                f"converged {fmt_value(seg['convergence_time'], NOT_REACHED)}, in Phi "
                f"{fmt_value(seg['terminal_entry_time'], NOT_REACHED)}" for seg in val)
        elif isinstance(val, dict):        # wall times: in ms, "none" when nothing was timed
            text = "none" if all(v is None for v in val.values()) else ", ".join(
                f"{k} {'-' if v is None else f'{1e3 * v:.3g} ms'}" for k, v in val.items())
        else:
            text = fmt_value(val, NOT_REACHED if key.endswith("_time") else "none")
        table.add_row(key, escape(text))
    return table


def write_result(result: Any, json_out: Path | None, plot: Path | None) -> None:
    """--json and --plot of a run result (:func:`write_outputs`)."""
    from ..plotting import plot_run
    write_outputs(json_out, lambda: result.to_dict(), plot, lambda path: plot_run(result, path))


def print_result(result: Any, title: str, quiet: bool, console: Console,
                 closing: str | None = None, fmt: str = "table") -> None:
    """The metrics table and the ledger of a run on ``console`` (``fmt`` csv or json: the
    metrics alone, as metric,value lines or a JSON table), the warnings, failures and the
    ``closing`` line (the plant's verdict on its assumptions) on stderr; exit 1 if it
    failed."""
    # a run over the network summarised from the plant's log alone: the controller's side
    # (its solves and wall times, the packets it sent) is in the controller's log
    plant_only = "network" in result.settings and not result.settings.get("controller_log")
    if not quiet and fmt in ("csv", "json"):
        from ..study.tables import flatten
        print_records(console, fmt, [{"metric": k, "value": v}
                                     for k, v in flatten(result.metrics).items()],
                      result.metrics)
    elif not quiet:
        metrics = result.metrics if not plant_only else {
            k: _CONTROLLER_SIDE if k in ("ocp_solves", "decision_time", "solve_time") else v
            for k, v in result.metrics.items()}
        print_table(console, metrics_table(metrics, title), fmt)
        if result.constants:
            flat = {k: v for k, v in result.constants.items()
                    if not isinstance(v, dict | list)}   # nested ones: see --json
            if flat:
                console.print("constants: " + fmt_value(flat), markup=False)
        dist = result.settings.get("disturbance") or {}
        if dist.get("bound") and dist.get("kind") != "none":
            given = (result.settings.get("scenario") or {}).get("disturbance", {}).get("bound")
            console.print(f"disturbance: {dist['kind']}, ||w||_{dist.get('norm', '2')} <= "
                          f"{fmt_value(dist['bound'])}"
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
        ui.err.print(f"warning: {w}", markup=False, highlight=False, soft_wrap=True)
    for f in result.failures:
        ui.err.print(f"failure at t = {f['t']:.4g}: {f['reason']} -> {f['fallback']}",
                     markup=False)
    if closing is not None:
        ui.err.print(closing, markup=False, highlight=False, soft_wrap=True)
    output_failed = bool(OUTPUT_FAILED)
    OUTPUT_FAILED.clear()
    if result.failures or not result.completed or output_failed:
        raise typer.Exit(1)
