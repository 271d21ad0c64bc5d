"""Scenario files at their edges (issue "operational reliability"): a sensor that would sample
forever, a sensor slower than the run, an estimation error bound wider than the state
constraints, and overrides that remove keys -- each a clear answer, never a hang or a silent
loss of a guarantee."""

from __future__ import annotations

import pytest
from typer.testing import CliRunner

import apmpc
import apmpc.loop.channel
from apmpc.cli import app
from apmpc.errors import InputError

runner = CliRunner()


def _one_line_exit_2(args: list[str], *fragments: str) -> None:
    res = runner.invoke(app, args)
    assert res.exit_code == 2, res.output
    lines = res.output.strip().splitlines()
    assert len(lines) == 1 and "Traceback" not in res.output, lines
    for fragment in fragments:
        assert fragment in lines[0], lines[0]


def test_a_sensor_period_of_a_nanosecond_is_refused_by_the_size_budget() -> None:
    """[measurement] period = 1e-9 over 6 s is 6e9 sensor samples: refused at once (it used to
    run without output until killed)."""
    _one_line_exit_2(["run", "example:dc-motor-encoder", "--set", "measurement.period=1e-9",
                      "-q"], "[measurement] period", "exceeds the size budget",
                     "allow_large")


def test_a_sensor_slower_than_the_run_is_refused() -> None:
    _one_line_exit_2(["run", "example:dc-motor-encoder", "--set", "measurement.period=10",
                      "-q"], "[measurement] period", "longer than the run")


def test_an_error_bound_wider_than_the_state_constraints_is_warned() -> None:
    """An estimator whose bound (from a prior known only to within 30 rad) exceeds the
    half-width 2 of the angle's bounds: periodic MPC (which does not tighten X) runs, and the
    run says that the state constraints are not guaranteed; Algorithm 3.1, which keeps its
    estimate in X shrunk by the bound, refuses the empty set."""
    wide = {"estimator.initial_error": 30.0, "simulation.duration": 0.5}
    periodic = apmpc.load_scenario("example:dc-motor-encoder", overrides={
        **wide, "controller": {"strategy": "periodic", "horizon": 2.0, "delta": 0.05}})
    res = periodic.run()
    assert any("no estimate keeps the true state in X" in w and "angle" in w
               for w in res.warnings), res.warnings
    with pytest.raises(InputError):
        apmpc.load_scenario("example:dc-motor-encoder", overrides=wide)
    narrow = apmpc.load_scenario("example:dc-motor-encoder",
                                 overrides={"simulation.duration": 0.5})
    assert not any("keeps the true state" in w for w in narrow.run().warnings)


def test_a_trace_row_at_a_negative_time_is_refused_naming_its_row() -> None:
    with pytest.raises(InputError) as err:
        apmpc.loop.channel.Trace.from_rows([(-0.5, 0.01, 0), (0.0, 0.02, 0)])
    assert "row 1, column 'time': expected a time >= 0" in str(err.value)
    assert len(apmpc.loop.channel.Trace.from_rows([(0.0, 0.01, 0), (1.0, 0.02, 1)])) == 2
