"""The loop over a real network (authenticated UDP): ``apmpc controller``, ``apmpc plant``
and ``apmpc loadgen`` (a capacity test of a controller); their logs are read by ``apmpc
summarize`` (:mod:`.summarize`).
"""

from __future__ import annotations

import math
import os
import time
from pathlib import Path
from typing import Annotated, Any

import typer

from ..errors import InputError
from . import output as ui
from .output import (
    check_writable,
    dump_json,
    fail_input,
    table_console,
)
from .progress import StatusLine
from .results import print_result, write_result
from .root import app
from .signals import exit_on_signal, on_sigterm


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

    from .._validation import not_below_a_file
    from ..net import ControllerProcess, EventLog, KeyRing, load_key, load_key_dir, parse_address
    from ..net.controller import ControllerWorkers
    from ..net.log import LOG_BATCH, LOG_INTERVAL
    from ..net.transport import reuseport_problem
    from ..scenario.loading import load_scenario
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
        check_writable(log, "--log")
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
        fail_input(exc)
        return
    if workers > 1:
        _controller_workers(ControllerWorkers(
            sc, address, keys, workers=workers, log=log, idle_timeout=idle_timeout,
            session_timeout=session_timeout, max_sessions=max_sessions,
            notice=StatusLine(enabled=False).notice), listen, key_dir, keys)
        return
    status = StatusLine(enabled=not quiet)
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
        ui.err.print(f"controller of {sc.name} ({sc.strategy.name}) listening on {host}:{port}",
                     markup=False, soft_wrap=True)
        if isinstance(keys, KeyRing):
            ui.err.print(f"keys of {len(keys.plants)} plants from {key_dir}"
                         + (", and the shared key" if keys.shared is not None else ""),
                         markup=False, soft_wrap=True)
        if log is not None:
            ui.err.print(f"log: {log}", markup=False, soft_wrap=True)
        on_sigterm(lambda reason: proc.stop(reason), seen, sigint=True)
        await proc.serve()

    try:
        asyncio.run(main())
    except _BindError as exc:
        events.close()
        fail_input(InputError(str(exc), key="--listen"))
    except asyncio.CancelledError:
        if not seen:
            raise
    finally:
        status.close()
        events.close()
    exit_on_signal(seen)


def _controller_workers(pool: Any, listen: str, key_dir: Path | None, keys: Any) -> None:
    """``apmpc controller --workers N`` (N > 1): bind, say where, run the workers (exit 1
    when one dies, 130 or 143 on a signal)."""
    from ..net.controller import WorkerDied
    try:
        host, port = pool.bind()
    except OSError as exc:
        fail_input(InputError(f"cannot listen on {listen}: {exc.strerror or exc}",
                              key="--listen"))
        return
    sc = pool.scenario
    ui.err.print(f"controller of {sc.name} ({sc.strategy.name}) listening on {host}:{port}",
                 markup=False, soft_wrap=True)
    ui.err.print(f"{pool.workers} worker processes on that port (SO_REUSEPORT: each plant stays "
                 "on one)", markup=False, soft_wrap=True)
    if key_dir is not None:
        ui.err.print(f"keys of {len(keys.plants)} plants from {key_dir}"
                     + (", and the shared key" if keys.shared is not None else ""),
                     markup=False, soft_wrap=True)
    if pool.log is not None:
        ui.err.print(f"log: {pool.log} (worker 0; " + ", ".join(pool.share.logs) + " beside it)",
                     markup=False, soft_wrap=True)
    try:
        stopped = pool.run()
    except WorkerDied as exc:
        ui.err.print(f"error: {exc}", markup=False, soft_wrap=True)
        raise typer.Exit(1) from None
    exit_on_signal([stopped] if stopped else [])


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

    from .._validation import not_below_a_file
    from ..net import EventLog, PlantProcess, load_key, parse_address, parse_plant_id, summarize
    from ..scenario.loading import load_callable, load_scenario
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
        check_writable(log, "--log")
        check_writable(json_out, "--json")
        sc = load_scenario(scenario)
        log = _log_path(log, no_log, "plant", sc)
        hw = None
        if adapter is not None:
            hw = load_callable(adapter, Path.cwd(), key="--adapter")(sc)
    except InputError as exc:
        fail_input(exc)
        return
    status = StatusLine(enabled=not quiet)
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
            fail_input(InputError(str(exc), key="--adapter" if adapter else None))
            return
        if log is not None and not quiet:
            ui.err.print(f"log: {log_path}", markup=False, soft_wrap=True)
        async def main() -> None:
            on_sigterm(proc.stop, seen)
            await proc.run()

        try:
            asyncio.run(main())
        except OSError as exc:          # the controller's name does not resolve, and the like
            fail_input(InputError(f"cannot reach {controller_addr}: {exc}",
                                  key="--controller"))
            return
        result = summarize(log_path)
    finally:
        status.close()
        events.close()
        if log is None:
            log_path.unlink(missing_ok=True)
    exit_on_signal(seen)
    write_result(result, json_out, None)
    result.warnings = [w for w in result.warnings if w not in told]    # shown as they came
    closing = proc.closing_line()
    if result.metrics["convergence_time"] is None and result.completed:
        closing += "; the state did not converge within the run"
    print_result(result, f"{sc.name}: {result.strategy} over the network", quiet,
                 table_console(json_out), closing=closing)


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
            "--interval", help="Wall seconds between two reports of a plant at the base "
                               "cadence (default the strategy's base interval).")] = None,
        cadence: Annotated[str, typer.Option(
            "--cadence", help="base: every --interval (a worst case for an aperiodic "
                              "scheme); scheme: the intervals of the replayed run, as "
                              "plants running the scheme report.")] = "base",
        json_out: Annotated[Path | None, typer.Option("--json", help="Write the measurement "
                                                      "as JSON (- for stdout).")] = None,
        quiet: Annotated[bool, _QUIET] = False) -> None:
    """Emulate many plants against a controller process and time its answers (a capacity
    test: every plant replays the scenario's simulated run, reporting every base interval or
    at the scheme's own intervals)."""
    import asyncio

    from .._validation import not_below_a_file
    from ..net import load_key, load_key_dir, parse_address
    from ..net.loadgen import LoadGenerator, check_cadence, replay_of
    from ..scenario.loading import load_scenario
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
        check_cadence(cadence, interval, keys=("--cadence", "--interval"), source=None)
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
        check_writable(json_out, "--json")
        sc = load_scenario(scenario)
        replay = replay_of(sc)
        check_cadence(cadence, interval, replay, keys=("--cadence", "--interval"), source=None)
    except InputError as exc:
        fail_input(exc)
        return

    async def main() -> dict[str, Any]:
        gen = LoadGenerator(sc, address, keys, interval=interval, cadence=cadence,
                            replay=replay)
        try:
            new = await gen.add(plants)
            t0 = time.monotonic()
            missing = await gen.warm_up(new, max(60.0, 5.0 * plants))
            warm = time.monotonic() - t0
            window = (await gen.measure(duration))[0]
        finally:
            gen.close()
        return {"plants": plants, "cadence": gen.cadence, "interval": gen.interval,
                "mean_interval": gen.mean_interval, "warm_up_s": warm,
                "never_answered": missing, **window.as_dict()}

    try:
        res = asyncio.run(main())
    except OSError as exc:
        fail_input(InputError(f"cannot reach {controller_addr}: {exc}", key="--controller"))
        return
    if json_out is not None:
        dump_json(json_out, res)
    if not quiet:
        def ms_(v: Any) -> str:
            return "-" if v is None else f"{1e3 * v:.3g} ms"

        table_console(json_out).print(
            f"{plants} plants, "
            + (f"a report every {res['interval']:g} s each" if cadence == "base" else
               f"reports at the scheme's intervals (mean {res['mean_interval']:.3g} s)")
            + f": answered "
            f"{res['answered']}, unanswered {res['unanswered']}; latency median "
            f"{ms_(res['median'])}, p99 {ms_(res['p99'])}, max {ms_(res['max'])} (half the "
            f"interval: {ms_(res['interval'] / 2)}); warm-up {res['warm_up_s']:.3g} s"
            + (f", {missing} plants never answered" if (missing := res["never_answered"])
               else ""), markup=False, soft_wrap=True)
    if res["never_answered"] or not res["answered"]:
        raise typer.Exit(1)
