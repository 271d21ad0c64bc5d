"""Issue 28, the stop request: an explicit :class:`apmpc.Cancellation` passed down (no
process-wide flag).  A requested cancellation stops the run at its next step, even when the
solver swallowed the KeyboardInterrupt that came with the signal; two jobs in one process
do not stop each other; a serial sweep stops its running cell."""

from __future__ import annotations

import os
import signal
import threading
import time
import tomllib
from pathlib import Path

import pytest
from _probe import probe_scenario
from typer.testing import CliRunner

from apmpc import Cancellation, InputError, StopRequested, scenario_from_dict, simulate, thesis
from apmpc.cli import app
from apmpc.errors import SolverFailure
from apmpc.strategies.periodic import PeriodicLinearMPC

SCENARIO = tomllib.loads(probe_scenario(4.0))


def _scenario(name: str, duration: float = 4.0):
    table = {**SCENARIO, "name": name,
             "simulation": {**SCENARIO["simulation"], "duration": duration}}
    return scenario_from_dict(table, source=f"<{name}>")


def test_a_requested_cancellation_stops_the_run_at_its_next_step() -> None:
    sc = _scenario("cancel-next-step")
    cancel = Cancellation()
    seen: list[float] = []

    def progress(t: float, total: float) -> None:
        seen.append(t)
        if t >= 1.0 and not cancel.requested:
            cancel.request()

    with pytest.raises(StopRequested):
        simulate(sc.model, sc.strategy, sc.x0, sc.duration, progress=progress, cancel=cancel)
    # one more step was looked at after the request, no more: the run did not go on to 4 s
    stop_at = next(t for t in seen if t >= 1.0)
    assert seen[-1] == stop_at
    assert stop_at < 2.0


def test_the_run_without_the_cancellation_of_another_job_runs_to_its_end() -> None:
    """The flaw of a process-wide flag: one job's stop request stopped every other run in
    the process.  A requested Cancellation belongs to its job only."""
    other = Cancellation()
    other.request()
    sc = _scenario("cancel-other-job", duration=1.0)
    result = sc.run()                                     # no cancel: not this job's
    assert result.completed and not result.interrupted
    mine = Cancellation()
    assert sc.run(cancel=mine).completed
    with pytest.raises(StopRequested):
        sc.run(cancel=other)


def test_a_cancellation_from_another_thread_stops_a_long_run() -> None:
    """No timing luck: the thread requests the stop once the run has started (an event the
    run's progress sets), and the run must end before its duration."""
    sc = _scenario("cancel-thread", duration=4000.0)
    cancel, started = Cancellation(), threading.Event()
    last: list[float] = [0.0]

    def progress(t: float, total: float) -> None:
        last[0] = t
        started.set()

    def stopper() -> None:
        started.wait(timeout=120)
        cancel.request()

    thread = threading.Thread(target=stopper)
    thread.start()
    try:
        with pytest.raises(StopRequested):
            sc.run(progress=progress, cancel=cancel)
    finally:
        thread.join()
    assert last[0] < 4000.0


def test_a_cancellation_of_the_wrong_kind_is_one_input_error() -> None:
    sc = _scenario("cancel-kind", duration=1.0)
    with pytest.raises(InputError, match="cancel: expected an apmpc Cancellation, got "
                                         "Event"):
        simulate(sc.model, sc.strategy, sc.x0, 1.0, cancel=threading.Event())


def test_reproduce_stops_even_when_the_solver_swallowed_the_interrupt(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """SIGINT arrives inside the optimiser, which catches the KeyboardInterrupt and reports
    a failed solve (as C extensions can): the decision is recorded as failed, and the run
    still stops at its next step because the command's Cancellation was requested."""
    original = PeriodicLinearMPC.decide
    calls: list[float] = []

    def decide(self, t, x):
        calls.append(t)
        if len(calls) == 3:
            try:
                os.kill(os.getpid(), signal.SIGINT)
                time.sleep(5.0)                 # the handler raises in here
            except KeyboardInterrupt:
                raise SolverFailure("interrupted inside the solver") from None
        return original(self, t, x)

    monkeypatch.setattr(PeriodicLinearMPC, "decide", decide)
    runs_started: list[str] = []

    def run(opts: thesis.TargetOptions) -> thesis.TargetResult:
        from apmpc.thesis.common import run_table
        runs = {}
        for label in ("first", "second"):
            runs_started.append(label)
            table = {**SCENARIO, "name": f"swallow-{label}-{time.monotonic_ns()}"}
            runs[label] = run_table(table, opts, label)
        return thesis.TargetResult(target="fake", title="fake", kind="table",
                                   results={k: {"n": 1} for k in runs}, thesis={}, runs=runs)

    monkeypatch.setattr(thesis, "lookup_target", lambda name: thesis.Target("fake", "f", run))
    out = tmp_path / "r.json"
    res = CliRunner().invoke(app, ["reproduce", "fake", "--json", str(out)])
    assert res.exit_code == 130, (res.output, res.exception)
    assert runs_started == ["first"]
    assert len(calls) == 3                      # no decision after the swallowed interrupt
    assert not out.exists()


def test_a_serial_sweep_stops_its_running_cell_on_a_cancellation(
        tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """The request comes during the first cell (at its fifth decision, as a signal handler
    would make it): the cell stops at its next step, no row is written for it, and no other
    cell starts."""
    from apmpc.study import read_sweep, run_sweep
    from apmpc.study.store import finished_cells
    cancel = Cancellation()
    original = PeriodicLinearMPC.decide
    calls: list[float] = []

    def decide(self, t, x):
        calls.append(t)
        if len(calls) == 5:
            cancel.request()
        return original(self, t, x)

    monkeypatch.setattr(PeriodicLinearMPC, "decide", decide)
    scenario = tmp_path / "probe.toml"
    scenario.write_text(probe_scenario(200.0), encoding="utf-8")
    sweep_file = tmp_path / "sweep.toml"
    sweep_file.write_text(f'scenario = "{scenario.name}"\n[grid]\n'
                          '"controller.delta" = [0.2, 0.25, 0.3]\n', encoding="utf-8")
    out = tmp_path / "out"
    outcome = run_sweep(read_sweep(sweep_file), out, serial=True, stop=cancel)
    assert outcome.interrupted
    assert finished_cells(out) == set()
    assert len(calls) == 5                  # 200 s at delta = 0.2 would be 1000 decisions
