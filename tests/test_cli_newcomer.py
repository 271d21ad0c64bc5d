"""Issue 17, a newcomer's first hour: --version, `--json -`, the shipped examples from any
directory, the contractive-set's help and cache report, plain words in the tables, progress
with elapsed time, --plots for targets without a figure, the model's names in figures, the
nonlinear plant's dimensions and numpy-written dynamics, and the simulation module's name."""

from __future__ import annotations

import importlib.metadata
import importlib.util
import json
import re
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
from apmpc.cli import app
from apmpc.cli.output import fmt_value
from apmpc.cli.results import metrics_table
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
    assert "at most 200" in first.stderr and "ETA at most " in first.stderr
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
    console.print(metrics_table(metrics, "m"))
    text = console.export_text()
    assert "None" not in text
    assert "not reached" in text and "none" in text
    assert fmt_value({}) == "none"
    assert fmt_value({"bad-mac": 3}) == "bad-mac 3"
    assert fmt_value(np.float64(8.10551)) == "8.106"


def test_plot_run_uses_the_model_names(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from apmpc import plotting
    figures: list[Any] = []
    monkeypatch.setattr(plotting, "_save", lambda fig, path: figures.append(fig))
    result = load_scenario(write(tmp_path, NAMED_SCENARIO)).run()
    plotting.plot_run(result, str(tmp_path / "run.png"))
    labels = [ax.get_ylabel() for ax in figures[0].axes if ax.get_gid() == "data"]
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


# ---------------------------------------------------------------- issue 17, the rest


def _fake_runs(monkeypatch: pytest.MonkeyPatch) -> None:
    """Two targets of two runs each that report their simulated time, like the real ones."""
    import time as _time

    def make(name: str) -> Any:
        def run(opts: thesis.TargetOptions) -> thesis.TargetResult:
            for label in ("first run", "second run"):
                assert opts.progress is not None and opts.run_progress is not None
                opts.progress(label)
                for k in range(1, 6):
                    _time.sleep(0.06)
                    opts.run_progress(2.0 * k, 10.0)
            return thesis.TargetResult(name, "", "table", {"row": {"x": 1}}, {})
        return run

    thesis.targets()
    for name in ("fake-run-a", "fake-run-b"):
        monkeypatch.setitem(thesis._TARGETS, name, thesis.Target(name, f"{name}", make(name)))


def test_reproduce_progress_bar_has_elapsed_time_and_eta(monkeypatch: pytest.MonkeyPatch
                                                         ) -> None:
    """On a terminal, `reproduce` draws a bar for the running simulation (its simulated time
    against its duration) with the elapsed time and an ETA; for several targets, the count
    and an ETA of the whole reproduction.  Piped, the lines say the time left."""
    import io

    from apmpc.cli import output
    _fake_runs(monkeypatch)
    screen = io.StringIO()
    monkeypatch.setattr(output, "err", Console(file=screen, force_terminal=True, width=160,
                                               color_system=None))
    res = runner.invoke(app, ["reproduce", "fake-run-a"])
    assert res.exit_code == 0, res.output
    drawn = screen.getvalue()
    assert "━" in drawn                                  # a bar
    assert "t = 10.0 / 10 s" in drawn or "t = 8.0 / 10 s" in drawn
    # the columns are there, whatever the machine's speed (h:mm:ss)
    assert re.search(r"elapsed \d+:\d\d:\d\d", drawn) and re.search(r"ETA \d+:\d\d:\d\d",
                                                                          drawn)
    monkeypatch.setattr(output, "err", Console(file=io.StringIO(), force_terminal=True,
                                               width=160, color_system=None))
    screen = output.err.file
    monkeypatch.setattr(thesis, "targets", lambda: [thesis._TARGETS["fake-run-a"],
                                                    thesis._TARGETS["fake-run-b"]])
    res = runner.invoke(app, ["reproduce", "all"])
    assert res.exit_code == 0, res.output
    assert "target 2 of 2" in screen.getvalue()
    # piped: plain lines, "done in" with the time left after the first of two targets
    monkeypatch.setattr(output, "err", output.make_console(stderr=True))
    res = runner.invoke(app, ["reproduce", "all"])
    assert res.exit_code == 0, res.output
    assert "fake-run-a: done in" in res.stderr and "(1 of 2 targets; ETA 0:00:0" in res.stderr
    assert "fake-run-b: running second run" in res.stderr


_SECTIONS = {"plant", "constraints", "cost", "terminal", "controller", "simulation",
             "channel", "disturbance"}


def _row_tags_in_notes(res: thesis.TargetResult) -> set[str]:
    """The "[tag]" names of rows the notes speak of (not intervals like [0, 30], nor a
    scenario's [section] keys)."""
    import re
    tags = set()
    for note in res.notes:
        for tag in re.findall(r"\[([^\]]+)\]", note):
            if not tag[0].isdigit() and tag not in _SECTIONS:
                tags.add(tag)
    return tags


def _reproduce_json(name: str, tmp_path: Path) -> dict[str, Any]:
    """`apmpc reproduce NAME --json --runs`, its settings checked complete: more than the
    wall time, and the scenario of every run it wrote with --runs (each one a scenario table
    that rebuilds its run)."""
    from apmpc.scenario.loading import scenario_from_dict
    runs = tmp_path / "runs"
    res = runner.invoke(app, ["reproduce", name, "--json", str(tmp_path / "t.json"),
                              "--runs", str(runs)])
    assert res.exit_code == 0, res.output
    data = json.loads((tmp_path / "t.json").read_text())
    assert set(data["settings"]) - {"wall_time_s"}, data["settings"]
    scenarios = data["settings"].get("scenarios", {})
    for path in sorted(runs.glob("*.json")) if runs.exists() else []:
        scenario = json.loads(path.read_text())["settings"]["scenario"]
        assert scenario in scenarios.values(), f"{path.name}: its scenario is not in settings"
    for table in scenarios.values():
        assert {"plant", "controller"} <= set(table)
    if scenarios:
        scenario_from_dict(next(iter(scenarios.values())), source="<settings>")
    return data


def test_table_4_3_notes_name_its_rows_and_settings_are_complete(tmp_path: Path) -> None:
    """table-4.3's notes spoke of [global estimate], [printed (4.24)] and [sound constants]
    rows, which only Tables 4.1 and 4.2 have; its JSON settings held only wall_time_s (and
    not the settings of its [printed constants] runs)."""
    data = _reproduce_json("table-4.3", tmp_path)
    rows = " ".join(data["results"])
    target = thesis.TargetResult(**{k: data[k] for k in ("target", "title", "kind",
                                                         "results", "thesis", "notes")})
    for tag in _row_tags_in_notes(target):
        assert f"[{tag}" in rows, f"note names row [{tag}], not in {list(data['results'])}"
    assert "global estimate" not in " ".join(data["notes"])
    labels = " | ".join(data["settings"]["scenarios"])
    assert "N = 1" in labels and "N = 5" in labels and "printed L_phi" in labels
    assert len(data["settings"]["scenarios"]) >= len(data["results"])
    printed = [t for k, t in data["settings"]["scenarios"].items() if "printed L_phi" in k]
    assert printed[0]["controller"]["L_phi"] == pytest.approx(2.0 * np.sqrt(2.0))


@pytest.mark.parametrize("name", ["table-3.2", "fig-3.4", "fig-3.11"])
def test_every_reproduce_json_has_complete_settings(name: str, tmp_path: Path) -> None:
    """Figures and tables alike: the settings behind the numbers (fig-3.4's and fig-3.11's
    JSON had only wall_time_s), every run's scenario among them; the notes name existing
    rows and no longer explain a '-' the tables do not print ('not reached', 'n/a')."""
    data = _reproduce_json(name, tmp_path)
    assert not any("'-'" in note for note in data["notes"])
    if data["kind"] == "table":
        rows = " ".join(data["results"])
        target = thesis.TargetResult(**{k: data[k] for k in ("target", "title", "kind",
                                                             "results", "thesis", "notes")})
        for tag in _row_tags_in_notes(target):
            assert f"[{tag}" in rows, (name, tag)


def test_plant_table_and_summarize_in_plain_words(tmp_path: Path) -> None:
    """A loopback run: `apmpc plant`'s table printed "mean None, median None, max None" for
    the wall times the plant's log does not have, and `apmpc summarize` "dropped datagrams:
    plant {}" when nothing was dropped."""
    from test_network import ControllerThread, scenario_file

    from apmpc.net import new_key_file
    key = new_key_file(tmp_path / "key")
    scenario = scenario_file(tmp_path, "smd", duration=3.0)
    plog, clog = tmp_path / "plant.jsonl", tmp_path / "controller.jsonl"
    ctrl = ControllerThread(scenario, key, clog)
    try:
        res = runner.invoke(app, ["plant", str(scenario), "--controller",
                                  f"127.0.0.1:{ctrl.port}", "--key-file", str(key),
                                  "--time-scale", "6", "--log", str(plog)])
    finally:
        ctrl.stop()
    assert res.exit_code == 0, (res.output, res.exception)
    assert "None" not in res.stdout and "decision_time" in res.stdout
    # the controller's counts are not in the plant's log: said so, not "0 packets sent"
    # next to the packets received, nor 0 OCP solves
    assert "0 packets sent" not in res.stdout and "ocp_solves" in res.stdout
    assert res.stdout.count("in the controller's log") >= 4
    assert "ledger (the plant's side): " in res.stdout
    for args in ([str(plog)], [str(plog), "--controller-log", str(clog)]):
        res = runner.invoke(app, ["summarize", *args])
        assert res.exit_code == 0, res.output
        assert "{}" not in res.stdout and "None" not in res.stdout
        assert "dropped datagrams: plant none" in res.stdout
        # the title on one line, not wrapped to the two columns' width
        assert f"smd: periodic (from {plog})" in res.stdout.splitlines()[1]


def test_readme_activates_before_a_bare_apmpc() -> None:
    """The README wrote `.venv/bin/apmpc` in its set-up and a bare `apmpc` after it, with no
    activation step in between."""
    import re
    text = (Path(__file__).resolve().parents[1] / "README.md").read_text(encoding="utf-8")
    blocks = re.findall(r"```bash\n(.*?)```", text, flags=re.S)
    bare = [i for i, b in enumerate(blocks)
            if re.search(r"^(apmpc|python) ", b, flags=re.M)]
    activation = [i for i, b in enumerate(blocks) if "source .venv/bin/activate" in b]
    assert bare and activation and activation[0] < bare[0]


def test_piped_wide_tables_are_not_wrapped(monkeypatch: pytest.MonkeyPatch) -> None:
    """A table wider than a pipe's 120 columns (table-4.1 has 14) wrapped its headers and
    row names into several lines ("Algorithm\\n4.2 [printed\\nepsilon =\\n0.43, ..."): piped,
    it is split into blocks of columns, each at most 120 wide, and each header and row name
    stays on one line."""
    columns = [f"a long column name {k}" for k in range(10)]
    row = "Algorithm 4.2 [previous default, printed epsilon]"

    def wide(opts: thesis.TargetOptions) -> thesis.TargetResult:
        results = {row: dict.fromkeys(columns, 14.25), "Periodic (0.1)": {columns[0]: 1}}
        return thesis.TargetResult("fake-wide", "", "table", results,
                                   {"Periodic (0.1)": {columns[0]: 2}})

    thesis.targets()
    monkeypatch.setitem(thesis._TARGETS, "fake-wide", thesis.Target("fake-wide", "Wide", wide))
    res = runner.invoke(app, ["reproduce", "fake-wide"])
    assert res.exit_code == 0, res.output
    lines = res.stdout.splitlines()
    assert max(len(line) for line in lines) <= 120
    assert any(row in line and "14.25" in line for line in lines)
    for name in columns:
        assert any(name in line for line in lines), name


def test_setpoint_segments_read_one_line_each() -> None:
    """The segments metric of a setpoint run is one short line per segment, numbers to 4
    digits (not the raw list of dicts with 4.0000000000000036 that made the table 300 columns
    wide)."""
    segments = [{"t_start": 0.0, "t_end": 39.99, "x_s": [4.0000000000000036, 2.0],
                 "convergence_time": 18.88, "terminal_entry_time": 4.73},
                {"t_start": 40.0, "t_end": 80.0, "x_s": [6.000000000000006, 3.0],
                 "convergence_time": None, "terminal_entry_time": 42.47}]
    console = Console(record=True, width=200)
    console.print(metrics_table({"transmissions": 22, "segments": segments}, "m"))
    lines = console.export_text().splitlines()
    assert any("t 0 to 39.99: x_s [4, 2], converged 18.88, in Phi 4.73" in line
               for line in lines)
    assert any("t 40 to 80: x_s [6, 3], converged not reached, in Phi 42.47" in line
               for line in lines)
    assert max(len(line) for line in lines) < 100 and "0000000" not in "".join(lines)
