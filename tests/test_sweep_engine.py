"""The sweep engine picks its own executor (issue 29, item 5): the rule that runs short cells
serially (asserted on the decision, never on a wall time), batched cells on Dask giving the
serial rows, and two thesis targets whose runs go to the workers giving the serial path's
outputs, the runs they share computed once.  One LocalCluster of 2 workers serves the
module (every wait is bounded generously: 2 busy cores)."""

from __future__ import annotations

import json
import logging
import textwrap
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import pytest

from apmpc import thesis
from apmpc.study import Engine, load_sweep, read_sweep, run_sweep
from apmpc.study.engine import SERIAL, START_COST_S, TASK_S, WORKERS, choose
from apmpc.study.reproduce import comparable, plan_targets
from apmpc.thesis import runs

# dc-motor cut to 1 s: a few hundredths of a second per cell
SHORT = """
scenario = "example:dc-motor"
[set]
"simulation.duration" = 1.0
[grid]
"controller.strategy" = ["periodic", "multiple-discretizations"]
"channel.loss" = [0.0, 0.2]
[random]
n = 2
seed = 5
"simulation.x0" = { box = [[-1.0, 1.0], [-0.5, 0.5]] }
"""
WALL = ("wall_time_s", "decision_time.", "solve_time.")


@pytest.fixture(scope="module")
def scheduler() -> Iterator[str]:
    from distributed import LocalCluster
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                      dashboard_address=None, silence_logs=logging.CRITICAL) as cluster:
        yield cluster.scheduler_address


def test_the_rule_keeps_short_cells_in_this_process() -> None:
    """Serial when the workers would save no more than their start: issue 29's 8 cells of
    0.23 s, 1000 cells of 10 ms; one worker or one task never share.  On the workers when the
    saving exceeds the start (or the workers already run), cells shorter than TASK_S batched,
    at most ceil(n / 2w) per task."""
    assert choose(8, 0.23, 2, START_COST_S).executor == SERIAL
    assert choose(1000, 0.01, 2, START_COST_S).executor == SERIAL
    assert choose(50, 100.0, 1, 0.0).executor == SERIAL
    assert choose(1, 100.0, 2, 0.0).executor == SERIAL
    long = choose(100, 1.0, 2, START_COST_S)
    assert (long.executor, long.batch) == (WORKERS, 1)
    many = choose(10_000, 0.01, 2, START_COST_S)
    assert (many.executor, many.batch) == (WORKERS, round(TASK_S / 0.01))
    few = choose(8, 0.01, 2, 0.0)                     # the workers run already
    assert (few.executor, few.batch) == (WORKERS, 2)
    assert "start" in choose(8, 0.23, 2, START_COST_S).reason


def test_a_sweep_of_short_cells_runs_serially_and_batched_on_dask_gives_its_rows(
        tmp_path: Path, scheduler: str) -> None:
    sweep_file = tmp_path / "s.toml"
    sweep_file.write_text(textwrap.dedent(SHORT), encoding="utf-8")
    sweep = read_sweep(sweep_file)
    auto = run_sweep(sweep, tmp_path / "auto")
    assert (auto.executor, auto.startup_s, auto.ok) == (SERIAL, 0.0, 8), auto.reason
    batched = run_sweep(sweep, tmp_path / "dask", scheduler=scheduler, cost=0.01)
    assert (batched.executor, batched.batch, batched.ok) == (WORKERS, 2, 8)
    a, b = load_sweep(tmp_path / "auto"), load_sweep(tmp_path / "dask")
    keep = [c for c in a.columns if not c.startswith(WALL)]
    pd.testing.assert_frame_equal(a[keep], b[keep])


class CountingEngine(Engine):
    """An engine that counts the runs submitted to its workers."""

    def __init__(self, scheduler: str):
        super().__init__(scheduler=scheduler)
        self.submitted = 0

    def submit(self, fn: Any, *args: Any, priority: int = 0) -> Any:
        self.submitted += 1
        return super().submit(fn, *args, priority=priority)


def test_two_targets_on_the_workers_give_the_serial_outputs(
        scheduler: str, monkeypatch: pytest.MonkeyPatch) -> None:
    """Figs. 3.4 and 3.5 (the same two runs of Example 3.1): the same JSON and the same
    trajectories as the serial path; the 2 distinct runs submitted once each.  The rule runs
    these two (0 s declared: their runs are Table 3.1's) here, and all the targets on the
    workers."""
    chosen = [thesis.lookup_target("fig-3.4"), thesis.lookup_target("fig-3.5")]
    assert plan_targets(chosen, Engine()).executor == SERIAL
    assert plan_targets(thesis.targets(), Engine()).executor == WORKERS
    monkeypatch.setattr(runs, "_RUNS", {})
    serial = list(thesis.run_targets(chosen, thesis.TargetOptions()))
    monkeypatch.setattr(runs, "_RUNS", {})
    labels: list[str] = []
    with CountingEngine(scheduler) as engine:
        parallel = list(thesis.run_targets(chosen, thesis.TargetOptions(
            progress=labels.append), engine))
        assert engine.submitted == 2
    assert [r.target for r in parallel] == ["fig-3.4", "fig-3.5"]
    assert len(labels) == 2 and all(label.startswith(("fig-3.4: ", "fig-3.5: "))
                                    for label in labels)
    for a, b in zip(serial, parallel, strict=True):
        assert json.dumps(comparable(a.to_dict()), sort_keys=True, default=str) == \
            json.dumps(comparable(b.to_dict()), sort_keys=True, default=str)
        assert a.settings["scenarios"] == b.settings["scenarios"]
        for label, run in a.runs.items():
            np.testing.assert_array_equal(run.x, b.runs[label].x)
            np.testing.assert_array_equal(run.report_times, b.runs[label].report_times)


def test_reproduce_all_defaults_to_the_engine_and_one_target_to_this_process(
        monkeypatch: pytest.MonkeyPatch) -> None:
    """``apmpc reproduce all`` runs on the sweep engine unless told otherwise (one worker per
    core; its rule still keeps short work here), a single target in this process; an explicit
    ``--workers`` wins."""
    from typer.testing import CliRunner

    import apmpc.cli.reproduce as command
    from apmpc.cli import app
    asked: list[int] = []
    serial = command._results

    def spy(chosen: Any, opts: Any, workers: int) -> Any:
        asked.append(workers)
        return serial(chosen, opts, 1)

    monkeypatch.setattr(command, "_results", spy)
    monkeypatch.setattr(thesis, "targets", lambda: [thesis.lookup_target("table-3.1")])
    runner = CliRunner()
    for args in (["reproduce", "all"], ["reproduce", "table-3.1"],
                 ["reproduce", "all", "--workers", "1"], ["reproduce", "table-3.1",
                                                          "--workers", "2"]):
        res = runner.invoke(app, args)
        assert res.exit_code == 0, res.output
    assert asked == [0, 1, 1, 2]
