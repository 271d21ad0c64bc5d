"""Issue 17, a newcomer's first hour: --version, `--json -`, the shipped examples from any
directory, the contractive-set's help and cache report, plain words in the tables, progress
with elapsed time, --plots for targets without a figure, the model's names in figures, the
nonlinear plant's dimensions and numpy-written dynamics, and the simulation module's name."""

from __future__ import annotations

import importlib.metadata
import importlib.util
import json
import textwrap
import warnings
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np
import pytest
from rich.console import Console
from typer.testing import CliRunner

import apmpc
from apmpc import InputError, thesis
from apmpc.cli import _fmt, _metrics_table, app
from apmpc.scenario.loading import load_scenario

runner = CliRunner()

SET_SCENARIO = """
name = "small-set"

[plant]
kind = "linear"
A = [[0, 1], [0.5, 0]]
B = [[0], [1]]
state_names = ["position", "speed"]

[constraints]
u_min = [-2.0]
u_max = [2.0]
x_min = [-3.0, -3.0]
x_max = [3.0, 3.0]

[controller]
strategy = "contractive-set"
delta = 0.2
lambda = 0.95
"""

NAMED_SCENARIO = """
name = "named"

[plant]
kind = "linear"
A = [[0, 1], [-1, -0.2]]
B = [[0], [1]]
state_names = ["position", "speed"]
input_names = ["force"]

[constraints]
u_min = [-5.0]
u_max = [5.0]

[cost]
Q = [[1, 0], [0, 1]]
R = [[0.1]]

[controller]
strategy = "periodic"
horizon = 2.0
delta = 0.2

[simulation]
x0 = [1.0, 0.0]
duration = 2.0
"""


def write(tmp_path: Path, text: str, name: str = "scenario.toml") -> Path:
    path = tmp_path / name
    path.write_text(textwrap.dedent(text), encoding="utf-8")
    return path


def test_version_option() -> None:
    res = runner.invoke(app, ["--version"])
    assert res.exit_code == 0, res.output
    assert res.stdout.strip() == importlib.metadata.version("apmpc")


def test_run_json_dash_is_stdout(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    """`--json -` writes the JSON to stdout (nothing else there) and no file named "-"; the
    table goes to stderr."""
    monkeypatch.chdir(tmp_path)
    path = write(tmp_path, NAMED_SCENARIO)
    res = runner.invoke(app, ["run", str(path), "--json", "-"])
    assert res.exit_code == 0, res.output
    data = json.loads(res.stdout)
    assert data["metrics"]["transmissions"] == 11
    assert "transmissions" in res.stderr
    assert not (tmp_path / "-").exists()


def test_shipped_examples_run_from_any_directory(tmp_path: Path,
                                                 monkeypatch: pytest.MonkeyPatch) -> None:
    """`apmpc list` shows the exact command of every example (the same from any directory),
    and those commands run: example:STEM (the shipped files, whose dynamics modules are found
    next to them) and thesis:NAME."""
    monkeypatch.chdir(tmp_path)
    res = runner.invoke(app, ["list"])
    assert res.exit_code == 0, res.output
    for command in ("apmpc run example:cart-pendulum-lossy",
                    "apmpc run example:pendulum-adaptive-samples",
                    "apmpc run thesis:example-3.2", "apmpc reproduce table-3.1"):
        assert command in res.stdout
    assert "thesis example-3.2" not in res.stdout
    res = runner.invoke(app, ["run", "example:spring-mass-damper-periodic", "--quiet"])
    assert res.exit_code == 0, res.output
    res = runner.invoke(app, ["run", "thesis:example-3.1", "--quiet"])
    assert res.exit_code == 0, res.output
    assert load_scenario("example:pendulum-adaptive-samples").model.state_names == ["theta",
                                                                                   "omega"]
    res = runner.invoke(app, ["run", "example:no-such-thing"])
    assert res.exit_code == 2
    assert res.stderr.count("\n") == 1 and "example:cart-pendulum-lossy" in res.stderr
    res = runner.invoke(app, ["run", "thesis:example-9.9"])
    assert res.exit_code == 2 and "thesis:example-3.2" in res.stderr


def test_contractive_set_help_cache_progress_and_names(tmp_path: Path,
                                                       monkeypatch: pytest.MonkeyPatch) -> None:
    """The help names [controller] lambda; the iterations are shown with the elapsed time
    (plain lines when piped); a cached set says so with its recorded computing time; `--json
    -` is stdout; the figure's axes carry the scenario's state names."""
    from apmpc import plotting
    res = runner.invoke(app, ["contractive-set", "--help"])
    assert "[controller] lambda" in res.stdout
    monkeypatch.setenv("APMPC_CACHE_DIR", str(tmp_path / "cache"))
    path = write(tmp_path, SET_SCENARIO)
    first = runner.invoke(app, ["contractive-set", str(path), "--json", "-"])
    assert first.exit_code == 0, first.output
    assert "iteration 1 of (3.31)" in first.stderr and " s] " in first.stderr
    computed = json.loads(first.stdout)
    assert computed["from_cache"] is False
    figures: list[Any] = []
    monkeypatch.setattr(plotting, "_save", lambda fig, path: figures.append(fig))
    again = runner.invoke(app, ["contractive-set", str(path), "--json", "-", "--plot",
                                str(tmp_path / "S.png")])
    assert again.exit_code == 0, again.output
    cached = json.loads(again.stdout)
    assert cached["from_cache"] is True
    assert cached["computed_seconds"] == pytest.approx(computed["seconds"])
    assert "from the cache; computed in" in again.stderr
    ax = figures[0].axes[0]
    assert (ax.get_xlabel(), ax.get_ylabel()) == ("position", "speed")


def _fake_targets(monkeypatch: pytest.MonkeyPatch) -> None:
    """Two quick targets: a table (a time not reached, entries the thesis does not print,
    numpy numbers, long column names) and a figure whose series are numpy floats."""
    def table(opts: thesis.TargetOptions) -> thesis.TargetResult:
        assert opts.progress is not None
        opts.progress("a quick run")
        results = {"Algorithm": {"Convergence time": None,
                                 "Transmission instants": np.int64(12)},
                   "Algorithm [variant]": {"Convergence time": np.float64(3.25),
                                           "Transmission instants": 7,
                                           "Another long column": 1.0},
                   "Periodic": {"Convergence time": 2.0, "Transmission instants": 30}}
        printed = {"Algorithm": {"Convergence time": 35.8, "Transmission instants": 12}}
        return thesis.TargetResult("fake-table", "", "table", results, printed)

    def figure(opts: thesis.TargetOptions) -> thesis.TargetResult:
        series = {"t_k": [np.float64(0.0), np.float64(8.1055), np.float64(9.5)]}
        return thesis.TargetResult("fake-figure", "", "figure", {"run": series}, {})

    thesis.targets()                          # registers the real ones first
    monkeypatch.setitem(thesis._TARGETS, "fake-table",
                        thesis.Target("fake-table", "A fake table", table))
    monkeypatch.setitem(thesis._TARGETS, "fake-figure",
                        thesis.Target("fake-figure", "A fake figure", figure))


def test_reproduce_tables_progress_plots_and_json_dash(tmp_path: Path,
                                                       monkeypatch: pytest.MonkeyPatch) -> None:
    _fake_targets(monkeypatch)
    res = runner.invoke(app, ["reproduce", "fake-table", "--plots", str(tmp_path / "plots")])
    assert res.exit_code == 0, res.output
    # piped: wide columns, distinct marks, plain numbers
    for text in ("Convergence time", "Transmission instants", "Another long column",
                 "not reached", "n/a", "3.25", "35.8"):
        assert text in res.stdout, text
    assert "…" not in res.stdout
    # progress with the elapsed time, and the target without a figure said so
    assert "fake-table: running a quick run" in res.stderr and " s] " in res.stderr
    assert "done in" in res.stderr
    assert "fake-table: no figure for this target" in res.stderr
    res = runner.invoke(app, ["reproduce", "fake-figure", "--json", "-"])
    assert res.exit_code == 0, res.output
    assert json.loads(res.stdout)["results"]["run"]["t_k"][1] == pytest.approx(8.1055)
    assert "np.float64" not in res.stderr and "[0, 8.105, 9.5]" in res.stderr
    assert not Path("-").exists()


def test_metrics_in_plain_words() -> None:
    """Missing wall times and times never reached are words, never Python's None; an empty
    table of dropped datagrams is "none"."""
    metrics = {"transmissions": 1, "convergence_time": None, "mean_interval": None,
               "decision_time": {"mean": None, "median": None, "max": None}}
    console = Console(record=True, width=200)
    console.print(_metrics_table(metrics, "m"))
    text = console.export_text()
    assert "None" not in text
    assert "not reached" in text and "none" in text
    assert _fmt({}) == "none"
    assert _fmt({"bad-mac": 3}) == "bad-mac 3"
    assert _fmt(np.float64(8.10551)) == "8.106"


def test_plot_run_uses_the_model_names(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from apmpc import plotting
    figures: list[Any] = []
    monkeypatch.setattr(plotting, "_save", lambda fig, path: figures.append(fig))
    result = load_scenario(write(tmp_path, NAMED_SCENARIO)).run()
    plotting.plot_run(result, str(tmp_path / "run.png"))
    labels = [ax.get_ylabel() for ax in figures[0].axes]
    assert labels == ["position", "speed", "force"]


def _pendulum(x: Any, u: Any) -> Any:
    return ca.vertcat(x[1], ca.sin(x[0]) + u[0])


def _pendulum_two_inputs(x: Any, u: Any) -> Any:
    return ca.vertcat(x[1], ca.sin(x[0]) + u[0] + u[1])


def _numpy_pendulum(x: Any, u: Any) -> Any:
    return np.array([x[1], -np.sin(x[0]) - 0.1 * x[1] + u[0]])


@pytest.mark.parametrize(("f", "n", "m", "key", "fragment"), [
    (_pendulum, 1, 1, "state_dim", "f(x, u) reads x[1] but state_dim = 1"),
    (_pendulum, 3, 1, "state_dim", "f(x, u) returned 2 values but state_dim = 3"),
    (_pendulum_two_inputs, 2, 1, "input_dim", "f(x, u) reads u[1] but input_dim = 1"),
])
def test_wrong_dimensions_are_named(f: Any, n: int, m: int, key: str, fragment: str) -> None:
    with pytest.raises(InputError) as info:
        apmpc.NonlinearModel(f, n, m)
    assert info.value.key == key
    assert fragment in str(info.value) and "casadi" not in str(info.value).lower()


def test_wrong_dimension_in_a_scenario(tmp_path: Path) -> None:
    (tmp_path / "dyn.py").write_text("import casadi as ca\n\ndef f(x, u):\n"
                                     "    return ca.vertcat(x[1], ca.sin(x[0]) + u[0])\n")
    path = write(tmp_path, NAMED_SCENARIO.replace(
        'kind = "linear"\nA = [[0, 1], [-1, -0.2]]\nB = [[0], [1]]',
        'kind = "nonlinear"\ndynamics = "dyn.py:f"\nstate_dim = 1\ninput_dim = 1'))
    res = runner.invoke(app, ["run", str(path)])
    assert res.exit_code == 2
    assert res.stderr.count("\n") == 1
    assert "[plant] state_dim: f(x, u) reads x[1] but state_dim = 1" in res.stderr


def test_numpy_dynamics_without_warnings() -> None:
    """numpy functions on CasADi symbols give CasADi values (CasADi's legacy behaviour, which
    is what a numpy-written f needs): accepted, without CasADi's 20-line FutureWarning."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        model = apmpc.NonlinearModel(_numpy_pendulum, 2, 1)
    assert not [w for w in caught if issubclass(w.category, FutureWarning)]
    assert model.rhs([0.5, 0.2], [1.0]) == pytest.approx(
        [0.2, -np.sin(0.5) - 0.02 + 1.0])


def test_simulate_is_the_function_and_simulation_the_module() -> None:
    from apmpc.loop import simulation
    assert apmpc.simulate is simulation.simulate and callable(apmpc.simulate)
    assert apmpc.Result is simulation.Result
    assert importlib.util.find_spec("apmpc.simulate") is None
